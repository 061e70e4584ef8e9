"""Compiler flags shared by ``setup.py`` and the JIT build in ``_loader.py``.

Kept free of torch imports so that ``setup.py`` can read it before torch's
build helpers are loaded.
"""

import os
from pathlib import Path

CSRC = Path(__file__).resolve().parents[2] / "csrc"


def source_files():
    """The translation units of the extension, in a stable order."""
    return sorted(str(p) for p in CSRC.glob("*.cpp"))


def header_files():
    return sorted(str(p) for p in CSRC.glob("*.h"))


def _flag(name):
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def compile_flags():
    # -fopenmp at compile time, or at::parallel_for silently runs on one thread.
    # -fno-trapping-math lets loops with comparisons vectorise; -ffp-contract=off
    # keeps results independent of the compiler's fusing (csrc/arith.h).
    flags = ["-fopenmp", "-fno-trapping-math", "-ffp-contract=off"]
    if _flag("DEBUG"):
        flags += ["-O0", "-g"]
    else:
        flags += ["-O3"]
    if not _flag("MFDGEO_PORTABLE"):
        # The channel loops vectorise only for the instruction set the compiler is told.
        flags += ["-march=native", "-mprefer-vector-width=512"]
    return flags


def link_flags():
    return ["-fopenmp"]
