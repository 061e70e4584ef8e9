"""Finds the C++ kernels: the built ``mfdgeo._C``, else a JIT build of
``csrc/`` (source checkouts), else none, and then the reference is used.

Nothing happens at import: the first op call that needs the kernels (or
:func:`mfdgeo.ops.backend_info`) loads them, and only then, if no built module
is there, compiles ``csrc/``. Once loaded, the declared ops get their fakes and
autograd formulas (``_registration``).

Environment switches: ``MFDGEO_NO_EXTENSION=1`` forces the reference
backend, ``MFDGEO_IGNORE_BUILT=1`` skips ``mfdgeo._C`` (to test the JIT
build), ``MFDGEO_NO_JIT=1`` skips the JIT build, ``MFDGEO_VERBOSE_BUILD=1``
shows the JIT compiler's output. The JIT build is cached by torch in
``TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import warnings
from dataclasses import dataclass

import torch

from . import _registration
from ._build_flags import CSRC, compile_flags, header_files, link_flags, source_files


@dataclass(frozen=True)
class BackendInfo:
    """Which implementation ``backend="auto"`` uses, and why."""

    backend: str  # "cpp" or "reference"
    source: str  # "built" (mfdgeo._C), "jit" (compiled from csrc/ on first use), "none"
    reason: str
    build_info: str = ""  # compile-time facts reported by the extension

    def __str__(self) -> str:
        extra = f" [{self.build_info}]" if self.build_info else ""
        return f"mfdgeo ops backend: {self.backend} ({self.source}): {self.reason}{extra}"


def _flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def _jit_build():
    import hashlib

    from torch.utils import cpp_extension

    # torch's cache hashes the .cpp files only; naming the build after every
    # source and header (and the flags) rebuilds it when any of them changes.
    digest = hashlib.sha256(" ".join(compile_flags()).encode())
    for path in source_files() + header_files():
        with open(path, "rb") as handle:
            digest.update(handle.read())
    return cpp_extension.load(
        name=f"mfdgeo_C_{digest.hexdigest()[:16]}",
        sources=source_files(),
        extra_include_paths=[str(CSRC)],
        extra_cflags=compile_flags(),
        extra_ldflags=link_flags(),
        verbose=_flag("MFDGEO_VERBOSE_BUILD"),
    )


def _build_info() -> str:
    return torch.ops.mfdgeo.build_info()


def _release(version: str) -> str:
    """The release (major.minor.patch) of a version such as 2.13.0+cpu,
    2.13.0a0+git1234 or 2.13.0.dev20261201."""
    match = re.match(r"\d+\.\d+\.\d+", version)
    return match.group(0) if match else version


def torch_version_mismatch(build_info: str) -> str | None:
    """Why the loaded kernels cannot be used with the running torch, if so:
    an extension only works with the torch it was compiled against."""
    built = dict(item.split("=", 1) for item in build_info.split() if "=" in item).get("torch")
    running = _release(torch.__version__)
    if built is None or built == running:
        return None
    return (
        f"mfdgeo._C was compiled against torch {built} but torch {running} is running; "
        "rebuild it (pip install --no-build-isolation -e .)"
    )


def _load() -> tuple[object | None, BackendInfo]:
    if _flag("MFDGEO_NO_EXTENSION"):
        return None, BackendInfo("reference", "none", "MFDGEO_NO_EXTENSION is set")
    try:
        if _flag("MFDGEO_IGNORE_BUILT"):
            raise ImportError("MFDGEO_IGNORE_BUILT is set")
        from mfdgeo import _C as module

        info = _build_info()
        mismatch = torch_version_mismatch(info)
        if mismatch:
            return None, BackendInfo("reference", "none", mismatch, info)
        return module, BackendInfo("cpp", "built", "mfdgeo._C is installed", info)
    except ImportError as error:
        built_error = error
    if not CSRC.is_dir() or not source_files():
        reason = f"mfdgeo._C could not be imported ({built_error}) and no csrc/ to build from"
        return None, BackendInfo("reference", "none", reason)
    if _flag("MFDGEO_NO_JIT"):
        reason = f"mfdgeo._C could not be imported ({built_error}); MFDGEO_NO_JIT is set"
        return None, BackendInfo("reference", "none", reason)
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        reason = f"mfdgeo._C is not built and no C++ compiler ({compiler!r}) was found"
        return None, BackendInfo("reference", "none", reason)
    try:
        module = _jit_build()
    except Exception as error:  # a failed build must not break `import mfdgeo.ops`
        reason = f"mfdgeo._C is not built and the JIT build of csrc/ failed: {error}"
        return None, BackendInfo("reference", "none", reason)
    return module, BackendInfo(
        "cpp", "jit", "compiled csrc/ with torch.utils.cpp_extension.load", _build_info()
    )


_state: BackendInfo | None = None


def info() -> BackendInfo:
    """Loads the kernels on the first call (a JIT build if need be) and says
    which backend ``backend="auto"`` uses for CPU tensors, and why."""
    global _state
    if _state is None:
        module, state = _load()
        if module is not None:
            _registration.register_declared()
        else:
            warnings.warn(
                f"{state}; ops run the pure-torch reference", RuntimeWarning, stacklevel=3
            )
        _state = state
    return _state


def _have_extension() -> bool:
    """Whether the C++ kernels are loaded (loading them on the first call)."""
    return info().backend == "cpp"


def __getattr__(name: str):
    """``have_extension``: :func:`_have_extension`, and once torch.compile is
    in use a constant for it (``torch.compiler.assume_constant_result``,
    which torch.compile calls once while tracing). Marking it at import
    would import torch._dynamo, 1-2 s of every start-up (predict, evaluate)
    for programs that never compile. torch.compile's tracer reads a module
    attribute that is not in the module's dict through this hook, so it gets
    the marked function."""
    if name != "have_extension":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if "torch._dynamo" not in sys.modules:
        return _have_extension
    marked = torch.compiler.assume_constant_result(_have_extension)
    globals()["have_extension"] = marked
    return marked


__all__ = ["BackendInfo", "have_extension", "info", "torch_version_mismatch"]  # noqa: F822 (__getattr__)
