"""Depth-based backprojection warp: the public function and its C++ op's description."""

from __future__ import annotations

import torch

from . import _checks, _registration, reference
from ._backend import choose_backend
from ._projection import projection_matrices

OP = "backproject_warp"


# The op takes source [B, C, H, W] and depth [B, H, W] (csrc/backproject_warp.h).
def check_fake(source, depth, projection, padding, dtypes=_checks.KERNEL_DTYPES):
    """The C++ op's checks, for its fakes and the Triton launchers (with their ``dtypes``)."""
    _registration.check_same_device(OP, source=source, depth=depth, projection=projection)
    _registration.check_shape(OP, "source", source, (None, None, None, None))
    B, _, H, W = source.shape
    _registration.check_dtype(OP, "source", source, dtypes)
    _registration.check_shape(OP, "depth", depth, (B, H, W))
    _registration.check_dtype(OP, "depth", depth, (source.dtype,))
    _registration.check_shape(OP, "projection", projection, (B, 4, 4))
    _registration.check_dtype(OP, "projection", projection, (torch.float64,))
    torch._check_value(
        padding in _checks.PADDINGS,
        lambda: f"{OP}: argument 'padding' must be one of {_checks.PADDINGS}, got {padding!r}",
    )


def _forward_fake(source, depth, projection, padding):
    check_fake(source, depth, projection, padding)
    valid = torch.empty(depth.shape, dtype=torch.bool, device=depth.device)
    return torch.empty_like(source, memory_format=torch.contiguous_format), valid


def check_backward_fake(
    grad_warped, source, depth, projection, padding, dtypes=_checks.KERNEL_DTYPES
):
    """The C++ backward op's checks, for its fake and the Triton launcher."""
    check_fake(source, depth, projection, padding, dtypes)
    _registration.check_same_device(OP, source=source, grad_warped=grad_warped)
    _registration.check_shape(OP, "grad_warped", grad_warped, tuple(source.shape))
    _registration.check_dtype(OP, "grad_warped", grad_warped, (source.dtype,))


def _backward_fake(grad_warped, source, depth, projection, padding):
    check_backward_fake(grad_warped, source, depth, projection, padding)
    return tuple(
        torch.empty_like(t, memory_format=torch.contiguous_format)
        for t in (source, depth, projection)
    )


KERNEL = _registration.declare(
    _registration.KernelOp(
        OP,
        tensor_inputs=3,
        grad_inputs=(0, 1, 2),
        forward_fake=_forward_fake,
        backward_fake=_backward_fake,
    )
)


def backproject_warp(source, depth, K, T, *, K_source=None, padding="border", backend="auto"):
    """Warps ``source`` into the target view with the target's ``depth``.

    Args:
        source: [B, C, H, W] source-view image or features.
        depth: [B, 1, H, W] depth of every target pixel, in [-1e6, 1e6] (a
            non-finite depth marks a pixel without a position: it reads
            nothing, is invalid and passes no gradient).
        K: [B, 3, 3] or [B, 4, 4] target intrinsics (or [3, 3] / [4, 4]
            shared), finite, entries in [-1e6, 1e6] and focal lengths
            K[0, 0], K[1, 1] of magnitude >= 1e-6.
        T: [B, 4, 4] target-to-source transform, finite, entries in [-1e6, 1e6].
        K_source: source intrinsics like ``K``; default ``K``.
        padding: ``"border"`` (Monodepth2's default) or ``"zeros"``, as
            ``grid_sample``'s ``padding_mode``.
        backend: ``"auto"``, ``"cpp"``, ``"triton"`` or ``"reference"``.

    Returns:
        warped [B, C, H, W]: ``source`` sampled bilinearly at the projection of
        every target pixel (points behind the camera included);
        valid [B, 1, H, W] bool: the point is in front of the source camera and
        projects inside the image.

    Differentiable with respect to ``source``, ``depth``, ``T`` (and ``K``).
    """
    args = _checks.backproject_warp_args(source, depth, K, T, K_source, padding)
    source, depth, K, K_source, T, padding = args
    chosen = choose_backend(OP, backend, source)
    if chosen == "reference":
        return reference.backproject_warp_validated(*args)
    projection = projection_matrices(OP, K, K_source[:, None], T[:, None])[:, 0].contiguous()
    inputs = (source.contiguous(), depth[:, 0].contiguous(), projection, padding)
    if chosen == "triton":
        warped, valid = _registration.triton_function(KERNEL).apply(*inputs)
    else:
        warped, valid = torch.ops.mfdgeo.backproject_warp_forward(*inputs)
    return warped, valid[:, None]
