"""Photometric (reprojection) error: the public function and its C++ op's description."""

from __future__ import annotations

import math

import torch

from . import _checks, _registration, reference
from ._backend import choose_backend
from ._ssim import check_fake_pair

OP = "photometric_error"


def _check_alpha_fake(alpha):
    torch._check_value(
        not math.isnan(alpha) and 0.0 <= alpha <= 1.0,
        lambda: f"{OP}: argument 'alpha' must be a number in [0, 1], got {alpha!r}",
    )


def _forward_fake(target, reconstructed, alpha):
    check_fake_pair(OP, "target", target, "reconstructed", reconstructed)
    _check_alpha_fake(alpha)
    B, _, H, W = target.shape
    return target.new_empty((B, 1, H, W))


def check_backward_fake(grad_error, target, reconstructed, alpha, dtypes=_checks.KERNEL_DTYPES):
    """The C++ backward op's checks, for its fake and the Triton launcher."""
    check_fake_pair(OP, "target", target, "reconstructed", reconstructed, dtypes)
    _check_alpha_fake(alpha)
    B, _, H, W = target.shape
    _registration.check_same_device(OP, target=target, grad_error=grad_error)
    _registration.check_shape(OP, "grad_error", grad_error, (B, 1, H, W))
    _registration.check_dtype(OP, "grad_error", grad_error, (target.dtype,))


def _backward_fake(grad_error, target, reconstructed, alpha):
    check_backward_fake(grad_error, target, reconstructed, alpha)
    return tuple(torch.empty_like(target, memory_format=torch.contiguous_format) for _ in range(2))


# Two tensor inputs, both with gradients (KernelOp's fields in order).
KERNEL = _registration.declare(_registration.KernelOp(OP, 2, (0, 1), _forward_fake, _backward_fake))


def photometric_error(target, reconstructed, alpha=0.85, *, backend="auto"):
    """The reprojection error of Monodepth2 / ManyDepth, fused in one pass:
    ``alpha * mean_c ssim + (1 - alpha) * mean_c |target - reconstructed|``.

    Args:
        target, reconstructed: [B, C, H, W] images, C >= 1, H >= 2 and W >= 2.
        alpha: weight of the SSIM term, in [0, 1].
        backend: ``"auto"``, ``"cpp"``, ``"triton"`` or ``"reference"``.

    Returns:
        [B, 1, H, W]. Differentiable with respect to both images.
    """
    args = _checks.photometric_error_args(target, reconstructed, alpha)
    chosen = choose_backend(OP, backend, args[0])
    if chosen == "reference":
        return reference.photometric_error_validated(*args)
    if chosen == "triton":
        return _registration.triton_function(KERNEL).apply(*args)
    return torch.ops.mfdgeo.photometric_error_forward(*args)
