"""Backend selection shared by every op."""

from __future__ import annotations

import contextlib
import threading

import torch

from . import _loader, _triton
from ._checks import KERNEL_DTYPES

BACKENDS = ("auto", "cpp", "reference", "triton")
_auto = threading.local()  # what "auto" means in this thread (use_backend)


@contextlib.contextmanager
def use_backend(backend: str):
    """Within the block, ops called with ``backend="auto"`` (the default: the
    networks, losses and trainer) use ``backend`` instead: ``"reference"``
    runs a whole training step as plain torch, ManyDepth's formulation
    (benchmarks/train_step.py), ``"triton"`` runs it on the Triton kernels
    (on CPU tensors in Triton's interpreter). Calls naming a backend are
    unaffected."""
    if backend not in BACKENDS:
        raise ValueError(
            f"use_backend: argument 'backend' must be one of {BACKENDS}, got {backend!r}"
        )
    previous = getattr(_auto, "backend", "auto")
    _auto.backend = backend
    try:
        yield
    finally:
        _auto.backend = previous


def auto_means() -> str:
    return getattr(_auto, "backend", "auto")


def cpp_unsupported_reason(tensor: torch.Tensor) -> str | None:
    if tensor.device.type != "cpu":
        return f"the C++ kernels run on CPU tensors, got device {tensor.device}"
    if tensor.dtype not in KERNEL_DTYPES:
        return f"the C++ kernels take float32 or float64, got {tensor.dtype}"
    if not _loader.have_extension():
        return _loader.info().reason
    return None


def choose_backend(op: str, backend: str, features: torch.Tensor) -> str:
    """ "cpp", "triton" or "reference" for inputs like `features` (the op's
    main tensor): "auto" takes the C++ kernels for CPU tensors and the Triton
    kernels for CUDA tensors, where they can run, else the reference."""
    if backend not in BACKENDS:
        raise ValueError(f"{op}: argument 'backend' must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        backend = auto_means()
    if backend == "triton":
        reason = _triton.unsupported_reason(features)
        if reason:
            raise ValueError(f"{op}: backend='triton' is not available: {reason}")
        return backend
    if backend == "auto" and _triton.usable_for(features):
        return "triton"
    reason = cpp_unsupported_reason(features)
    if backend == "auto":
        return "reference" if reason else "cpp"
    if backend == "cpp" and reason:
        raise ValueError(f"{op}: backend='cpp' is not available: {reason}")
    return backend
