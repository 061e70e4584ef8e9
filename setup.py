"""Builds the C++/OpenMP extension ``mfdgeo._C``.

Environment switches:
  DEBUG=1            -O0 -g instead of -O3 (for gdb / sanitizers)
  MFDGEO_PORTABLE=1  no -march=native (a wheel that runs on any x86-64)
"""

import os
import sys
from pathlib import Path

from setuptools import setup

sys.path.insert(0, str(Path(__file__).resolve().parent / "mfdgeo" / "ops"))
from _build_flags import compile_flags, link_flags, source_files  # noqa: E402
from torch.utils.cpp_extension import BuildExtension, CppExtension  # noqa: E402

root = Path(__file__).resolve().parent

setup(
    ext_modules=[
        CppExtension(
            name="mfdgeo._C",
            sources=[os.path.relpath(p, root) for p in source_files()],
            extra_compile_args=compile_flags(),
            extra_link_args=link_flags(),
        )
    ],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
)
