"""SSIM loss map: the public function and its C++ op's description."""

from __future__ import annotations

import torch

from . import _checks, _registration, reference
from ._backend import choose_backend

OP = "ssim"


def check_fake_pair(op, x_name, x, y_name, y, dtypes=_checks.KERNEL_DTYPES):
    """The kernels' check_image_pair, for the fakes of ssim and
    photometric_error and the Triton launchers (with their ``dtypes``)."""
    _registration.check_same_device(op, **{x_name: x, y_name: y})
    _registration.check_shape(op, x_name, x, (None, None, None, None))
    _registration.check_dtype(op, x_name, x, dtypes)
    _registration.check_shape(op, y_name, y, tuple(x.shape))
    _registration.check_dtype(op, y_name, y, (x.dtype,))
    torch._check_value(
        x.shape[2] >= 2 and x.shape[3] >= 2,
        lambda: f"{op}: argument '{x_name}' must have H >= 2 and W >= 2, got {list(x.shape)}",
    )


def _forward_fake(x, y):
    check_fake_pair(OP, "x", x, "y", y)
    return torch.empty_like(x, memory_format=torch.contiguous_format)


def _backward_fake(grad_loss, x, y):
    check_fake_pair(OP, "x", x, "y", y)
    check_fake_pair(OP, "x", x, "grad_loss", grad_loss)
    return tuple(torch.empty_like(x, memory_format=torch.contiguous_format) for _ in range(2))


# Two tensor inputs, both with gradients (KernelOp's fields in order).
KERNEL = _registration.declare(_registration.KernelOp(OP, 2, (0, 1), _forward_fake, _backward_fake))


def ssim(x, y, *, backend="auto"):
    """Monodepth2's SSIM loss map ``clamp((1 - SSIM(x, y)) / 2, 0, 1)``.

    Args:
        x, y: [B, C, H, W] images, H >= 2 and W >= 2.
        backend: ``"auto"``, ``"cpp"``, ``"triton"`` or ``"reference"``.

    Returns:
        [B, C, H, W]: 0 where the 3x3 neighbourhoods (reflection-padded)
        agree, up to 1. Differentiable with respect to both inputs.
    """
    x, y = _checks.image_pair(OP, "x", x, "y", y)
    chosen = choose_backend(OP, backend, x)
    if chosen == "reference":
        return reference.ssim_validated(x, y)
    if chosen == "triton":
        return _registration.triton_function(KERNEL).apply(x, y)
    return torch.ops.mfdgeo.ssim_forward(x, y)
