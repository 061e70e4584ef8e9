"""SSIM loss map and the photometric (reprojection) error: C++ op registration
and the public functions."""

from __future__ import annotations

import numbers

import torch

from . import _checks, _loader
from ._backend import choose_backend


def normalize_pair(op: str, x_name: str, x, y_name: str, y):
    """Checks two images of one [B, C, H, W] shape, dtype and device, H, W >= 2."""
    x = _checks.require_tensor(op, x_name, x)
    if x.dim() != 4:
        _checks.fail_shape(op, x_name, "[B, C, H, W]", x)
    y = _checks.require_tensor(op, y_name, y)
    if y.shape != x.shape:
        _checks.fail_shape(op, y_name, _checks.shape_str(x.shape), y)
    _checks.require_like(op, y_name, y, x_name, x)
    if x.shape[2] < 2 or x.shape[3] < 2:
        _checks.fail_shape(
            op, x_name, "[B, C, H, W] with H >= 2 and W >= 2 (reflection padding)", x
        )
    return x, y


def check_alpha(op: str, alpha) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real) or not 0.0 <= alpha <= 1.0:
        raise ValueError(f"{op}: argument 'alpha' must be a number in [0, 1], got {alpha!r}")
    return float(alpha)


if _loader.HAVE_EXTENSION:

    @torch.library.register_fake("mfdgeo::ssim_forward")
    def _ssim_fake(x, y):
        return torch.empty(x.shape, dtype=x.dtype, device=x.device)

    @torch.library.register_fake("mfdgeo::ssim_backward")
    def _ssim_backward_fake(grad_loss, x, y):
        return (
            torch.empty(x.shape, dtype=x.dtype, device=x.device),
            torch.empty(x.shape, dtype=x.dtype, device=x.device),
        )

    def _ssim_setup(ctx, inputs, output):
        ctx.save_for_backward(*inputs)

    def _ssim_backward(ctx, grad_loss):
        x, y = ctx.saved_tensors
        grad_x, grad_y = torch.ops.mfdgeo.ssim_backward(grad_loss, x, y)
        return grad_x if ctx.needs_input_grad[0] else None, grad_y if ctx.needs_input_grad[
            1
        ] else None

    torch.library.register_autograd(
        "mfdgeo::ssim_forward", _ssim_backward, setup_context=_ssim_setup
    )

    @torch.library.register_fake("mfdgeo::photometric_error_forward")
    def _photometric_fake(target, reconstructed, alpha):
        B, _, H, W = target.shape
        return torch.empty((B, 1, H, W), dtype=target.dtype, device=target.device)

    @torch.library.register_fake("mfdgeo::photometric_error_backward")
    def _photometric_backward_fake(grad_error, target, reconstructed, alpha):
        return (
            torch.empty(target.shape, dtype=target.dtype, device=target.device),
            torch.empty(target.shape, dtype=target.dtype, device=target.device),
        )

    def _photometric_setup(ctx, inputs, output):
        target, reconstructed, alpha = inputs
        ctx.save_for_backward(target, reconstructed)
        ctx.alpha = alpha

    def _photometric_backward(ctx, grad_error):
        target, reconstructed = ctx.saved_tensors
        grad_target, grad_reconstructed = torch.ops.mfdgeo.photometric_error_backward(
            grad_error, target, reconstructed, ctx.alpha
        )
        needs = ctx.needs_input_grad
        return (
            grad_target if needs[0] else None,
            grad_reconstructed if needs[1] else None,
            None,
        )

    torch.library.register_autograd(
        "mfdgeo::photometric_error_forward", _photometric_backward, setup_context=_photometric_setup
    )


def ssim(x, y, *, backend="auto"):
    """Monodepth2's SSIM loss map ``clamp((1 - SSIM(x, y)) / 2, 0, 1)``.

    Args:
        x, y: [B, C, H, W] images, H >= 2 and W >= 2.
        backend: ``"auto"``, ``"cpp"`` or ``"reference"``.

    Returns:
        [B, C, H, W]: 0 where the 3x3 neighbourhoods (reflection-padded)
        agree, up to 1. Differentiable with respect to both inputs.
    """
    x, y = normalize_pair("ssim", "x", x, "y", y)
    if choose_backend("ssim", backend, x) == "reference":
        from . import reference

        return reference.ssim(x, y)
    return torch.ops.mfdgeo.ssim_forward(x, y)


def photometric_error(target, reconstructed, alpha=0.85, *, backend="auto"):
    """The reprojection error of Monodepth2 / ManyDepth, fused in one pass:
    ``alpha * mean_c ssim + (1 - alpha) * mean_c |target - reconstructed|``.

    Args:
        target, reconstructed: [B, C, H, W] images, H >= 2 and W >= 2.
        alpha: weight of the SSIM term, in [0, 1].
        backend: ``"auto"``, ``"cpp"`` or ``"reference"``.

    Returns:
        [B, 1, H, W]. Differentiable with respect to both images.
    """
    op = "photometric_error"
    target, reconstructed = normalize_pair(op, "target", target, "reconstructed", reconstructed)
    alpha = check_alpha(op, alpha)
    if choose_backend(op, backend, target) == "reference":
        from . import reference

        return reference.photometric_error(target, reconstructed, alpha)
    return torch.ops.mfdgeo.photometric_error_forward(target, reconstructed, alpha)
