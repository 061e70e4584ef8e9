"""Triton kernels of every op: the CUDA implementation of mfdgeo's ops, and
``backend="triton"`` on any device Triton runs on.

On a CUDA tensor they compile for the GPU. On a CPU tensor they run in
Triton's interpreter, which needs ``TRITON_INTERPRET=1`` in the environment
before Triton is first imported: that is how the tests, and anyone without
a GPU, check them. Nothing here imports Triton until a kernel is needed.

Each op module (cost_volume, backproject_warp, ssim, photometric_error)
exposes launchers with the signatures and results of the C++ ops
``mfdgeo::<op>_forward`` / ``_backward`` (csrc/<op>.h), and the kernels'
ahead-of-time compile specs (``AOT_KERNELS``, used by :mod:`.aot`);
``_registration.triton_function`` wraps the launchers in autograd.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os

import torch

# Inputs the kernels take; every one accumulates in float32, float64 in float64.
TRITON_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
OP_MODULES = ("cost_volume", "backproject_warp", "ssim", "photometric_error")
INSTALL_HINT = "pip install 'mfdgeo[triton]'"


def interpreting() -> bool:
    """Whether Triton runs kernels in its interpreter (TRITON_INTERPRET=1)."""
    return os.environ.get("TRITON_INTERPRET", "").strip().lower() in ("1", "true", "yes", "on")


@functools.cache
def installed() -> bool:
    return importlib.util.find_spec("triton") is not None


def unsupported_reason(tensor: torch.Tensor) -> str | None:
    """Why the Triton kernels cannot take ``tensor`` (the op's main input), if so."""
    if not installed():
        return f"Triton is not installed ({INSTALL_HINT})"
    if tensor.dtype not in TRITON_DTYPES:
        names = ", ".join(str(d).removeprefix("torch.") for d in TRITON_DTYPES)
        return f"the Triton kernels take {names}, got {tensor.dtype}"
    if tensor.device.type == "cuda":
        return None
    if tensor.device.type == "cpu" and interpreting():
        return None
    return (
        f"the Triton kernels run on CUDA tensors, or on CPU tensors in Triton's interpreter "
        f"(TRITON_INTERPRET=1 set before Triton is imported); got device {tensor.device}"
    )


def usable_for(tensor: torch.Tensor) -> bool:
    """``backend="auto"`` takes the Triton kernels for CUDA tensors they support."""
    return tensor.device.type == "cuda" and unsupported_reason(tensor) is None


def op_module(op: str):
    """The Triton module of ``op`` (imports Triton on the first call)."""
    return importlib.import_module(f"{__name__}.{op}")
