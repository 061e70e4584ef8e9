"""Depth-based backprojection warp: C++ op registration and the public function."""

from __future__ import annotations

import torch

from . import _checks, _loader
from ._backend import choose_backend
from ._geometry import projection_matrices

OP = "backproject_warp"
PADDINGS = ("zeros", "border")


def normalize_args(source, depth, K, T, K_source, padding):
    """Checks the arguments of :func:`backproject_warp`; returns source [B, C, H, W],
    depth [B, 1, H, W], K [B, 3, 3], K_source [B, 3, 3], T [B, 4, 4], padding."""
    source = _checks.require_tensor(OP, "source", source)
    if source.dim() != 4:
        _checks.fail_shape(OP, "source", "[B, C, H, W]", source)
    B, C, H, W = source.shape
    depth = _checks.require_tensor(OP, "depth", depth)
    if tuple(depth.shape) != (B, 1, H, W):
        _checks.fail_shape(OP, "depth", f"[{B}, 1, {H}, {W}]", depth)
    _checks.require_like(OP, "depth", depth, "source", source)
    K = _checks.intrinsics(OP, "K", K, B, source)
    K_source = K if K_source is None else _checks.intrinsics(OP, "K_source", K_source, B, source)
    T = _checks.require_tensor(OP, "T", T)
    _checks.require_device(OP, "T", T, "source", source)
    if tuple(T.shape) != (B, 4, 4):
        _checks.fail_shape(OP, "T", f"[{B}, 4, 4]", T)
    if padding not in PADDINGS:
        raise ValueError(f"{OP}: argument 'padding' must be one of {PADDINGS}, got {padding!r}")
    return source, depth, K, K_source, T, padding


if _loader.HAVE_EXTENSION:
    # The op takes source [B, C, H, W] and depth [B, H, W] (csrc/backproject_warp.h).
    @torch.library.register_fake("mfdgeo::backproject_warp_forward")
    def _forward_fake(source, depth, projection, padding):
        return torch.empty_like(source, memory_format=torch.contiguous_format), torch.empty(
            depth.shape, dtype=torch.bool, device=depth.device
        )

    @torch.library.register_fake("mfdgeo::backproject_warp_backward")
    def _backward_fake(grad_warped, source, depth, projection, padding):
        return (
            torch.empty_like(source, memory_format=torch.contiguous_format),
            torch.empty_like(depth, memory_format=torch.contiguous_format),
            torch.empty_like(projection, memory_format=torch.contiguous_format),
        )

    def _setup_context(ctx, inputs, output):
        source, depth, projection, padding = inputs
        ctx.save_for_backward(source, depth, projection)
        ctx.padding = padding

    def _backward(ctx, grad_warped, _grad_valid):
        source, depth, projection = ctx.saved_tensors
        grads = torch.ops.mfdgeo.backproject_warp_backward(
            grad_warped, source, depth, projection, ctx.padding
        )
        return tuple(
            g if need else None for g, need in zip(grads, ctx.needs_input_grad, strict=False)
        ) + (None,)

    torch.library.register_autograd(
        "mfdgeo::backproject_warp_forward", _backward, setup_context=_setup_context
    )


def backproject_warp(source, depth, K, T, *, K_source=None, padding="border", backend="auto"):
    """Warps ``source`` into the target view with the target's ``depth``.

    Args:
        source: [B, C, H, W] source-view image or features.
        depth: [B, 1, H, W] depth of every target pixel.
        K: [B, 3, 3] or [B, 4, 4] target intrinsics (or [3, 3] / [4, 4] shared).
        T: [B, 4, 4] target-to-source transform.
        K_source: source intrinsics like ``K``; default ``K``.
        padding: ``"border"`` (Monodepth2's default) or ``"zeros"``, as
            ``grid_sample``'s ``padding_mode``.
        backend: ``"auto"``, ``"cpp"`` or ``"reference"``.

    Returns:
        warped [B, C, H, W]: ``source`` sampled bilinearly at the projection of
        every target pixel (points behind the camera included);
        valid [B, 1, H, W] bool: the point is in front of the source camera and
        projects inside the image.

    Differentiable with respect to ``source``, ``depth``, ``T`` (and ``K``).
    """
    source, depth, K, K_source, T, padding = normalize_args(source, depth, K, T, K_source, padding)
    if choose_backend(OP, backend, source) == "reference":
        from . import reference

        return reference.backproject_warp(source, depth, K, T, K_source=K_source, padding=padding)
    projection = projection_matrices(OP, K, K_source[:, None], T[:, None])[:, 0].contiguous()
    warped, valid = torch.ops.mfdgeo.backproject_warp_forward(
        source.contiguous(), depth[:, 0].contiguous(), projection, padding
    )
    return warped, valid[:, None]
