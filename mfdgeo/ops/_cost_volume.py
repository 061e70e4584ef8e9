"""Plane-sweep cost volume: the public function, its C++ op's description
and ManyDepth's post-processing."""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from . import _checks, _registration, _triton, reference
from ._backend import auto_means, choose_backend, cpp_unsupported_reason
from ._checks import COST_VOLUME_RULES as RULES
from ._cost_volume_chunked import cost_volume_chunked
from ._projection import projection_matrices

OP = "cost_volume"


# The op takes channels-last features: target [B, H, W, C], sources
# [B, S, H, W, C] (csrc/cost_volume.h).
def check_fake(target, sources, projection, depth_bins, dtypes=_checks.KERNEL_DTYPES):
    """The C++ ops' checks, for their fakes and the Triton launchers (with
    their ``dtypes``); returns B, H, W, D."""
    _registration.check_same_device(
        OP, target=target, sources=sources, projection=projection, depth_bins=depth_bins
    )
    _registration.check_shape(OP, "target", target, (None, None, None, None))
    B, H, W, C = target.shape
    _registration.check_dtype(OP, "target", target, dtypes)
    _registration.check_shape(OP, "sources", sources, (B, None, H, W, C))
    _registration.check_dtype(OP, "sources", sources, (target.dtype,))
    _registration.check_shape(OP, "projection", projection, (B, sources.shape[1], 4, 4))
    _registration.check_dtype(OP, "projection", projection, (torch.float64,))
    _registration.check_shape(OP, "depth_bins", depth_bins, (B, None))
    _registration.check_dtype(OP, "depth_bins", depth_bins, (torch.float64,))
    torch._check_value(C >= 1, lambda: f"{OP}: argument 'target' must have at least one channel")
    return B, H, W, depth_bins.shape[1]


def check_border_fake(border):
    torch._check_value(
        0 <= border <= _checks.MAX_BORDER,
        lambda: f"{OP}: argument 'border' must be in [0, {_checks.MAX_BORDER}], got {border}",
    )


def _forward_fake(target, sources, projection, depth_bins, border, manydepth=False):
    B, H, W, D = check_fake(target, sources, projection, depth_bins)
    check_border_fake(border)
    cost = target.new_empty((B, D, H, W))
    return cost, torch.empty((B, D, H, W), dtype=torch.int32, device=target.device)


def check_backward_fake(
    grad_cost, target, sources, projection, depth_bins, count, border, dtypes=_checks.KERNEL_DTYPES
):
    """The C++ backward ops' checks, for their fakes and the Triton launchers
    (with their ``dtypes``); returns B, H, W, D."""
    B, H, W, D = check_fake(target, sources, projection, depth_bins, dtypes)
    check_border_fake(border)
    _registration.check_same_device(OP, target=target, grad_cost=grad_cost, count=count)
    _registration.check_shape(OP, "grad_cost", grad_cost, (B, D, H, W))
    _registration.check_dtype(OP, "grad_cost", grad_cost, (target.dtype,))
    _registration.check_shape(OP, "count", count, (B, D, H, W))
    _registration.check_dtype(OP, "count", count, (torch.int32,))
    return B, H, W, D


def _backward_fake(
    grad_cost, target, sources, projection, depth_bins, count, border, manydepth=False
):
    check_backward_fake(grad_cost, target, sources, projection, depth_bins, count, border)
    return torch.empty_like(target), torch.empty_like(sources)


_registration.declare(
    _registration.KernelOp(
        OP,
        tensor_inputs=4,
        grad_inputs=(0, 1),
        saved_outputs=(1,),
        forward_fake=_forward_fake,
        backward_fake=_backward_fake,
    )
)


def cost_volume(
    target,
    sources,
    K,
    T,
    depth_bins,
    *,
    K_source=None,
    border=2,
    rules="mfdgeo",
    backend="auto",
    chunk_bins=None,
):
    """Plane-sweep L1 cost volume of ``target`` against warped ``sources``.

    Args:
        target: [B, C, H, W] target-view features.
        sources: [B, S, C, H, W] source-view features ([B, C, H, W] for S = 1).
        K: [B, 3, 3] or [B, 4, 4] intrinsics at this resolution (or [3, 3] /
            [4, 4] shared by the batch), finite, entries in [-1e6, 1e6] and
            focal lengths K[0, 0], K[1, 1] of magnitude >= 1e-6.
        T: [B, S, 4, 4] target-to-source transforms ([B, 4, 4] for S = 1),
            finite, entries in [-1e6, 1e6].
        depth_bins: [D] or [B, D] depth hypotheses in (0, 1e6].
        K_source: intrinsics of the source views, like ``K`` or [B, S, 3, 3];
            default ``K``.
        border: matches and target pixels within ``border`` pixels of the
            image edge are invalid.
        rules: ``"mfdgeo"`` (the rules above) or ``"manydepth"``, ManyDepth's
            ``match_features``: a match is valid for ``border <= x <= W - border``
            and ``border <= y <= H - border`` with no behind-camera test, a
            view counts only where its error is non-zero, the cost is
            ``sum / (count + 1e-7)``, and a view whose ``T`` is all zeros (no
            lookup frame) is skipped, so its bins are all missing.
        backend: ``"auto"`` (C++ when built and the inputs are CPU
            float32/float64, Triton for CUDA tensors where Triton is
            installed, else ``"chunked"``), ``"cpp"``, ``"triton"`` (on CPU
            tensors in Triton's interpreter, TRITON_INTERPRET=1), ``"reference"``
            (plain torch, every bin at once: it keeps all warped features for
            backward) or ``"chunked"`` (the reference over ``chunk_bins`` bins
            at a time, recomputed in backward: same values and gradients,
            a fraction of the memory; any device).
        chunk_bins: bins per chunk of the ``"chunked"`` path (default 8).

    Returns:
        cost [B, D, H, W]: mean over channels of |target - bilinear(source)|,
        averaged over the source views with a valid match (0 where none);
        count [B, D, H, W] int32: number of valid source views.

    Differentiable with respect to ``target`` and ``sources``, and with
    respect to ``K``, ``K_source``, ``T`` and ``depth_bins`` where they
    require a gradient (with grad mode on), on every backend: the C++
    kernel's ``cost_volume_geometry_backward`` (and the Triton kernel's
    backward) gives the gradient with respect to the folded projection and
    the bins, and torch carries it to K and T. Where none of them requires
    one, nothing about them is computed or stored. The geometry's gradient
    is that of bilinear sampling: piecewise smooth, undefined where a match
    lies on a pixel's edge or on the border of the valid window.
    """
    args = _checks.cost_volume_args(target, sources, K, T, depth_bins, K_source, border, rules)
    target, sources, K, K_source, T, depth_bins, border, rules = args
    # No kernel for these tensors (choose_backend takes Triton's where it can
    # run): the memory-lean reference.
    auto = backend == "auto" and auto_means() == "auto"
    if auto and cpp_unsupported_reason(target) and not _triton.usable_for(target):
        backend = "chunked"
    if backend == "chunked":
        return cost_volume_chunked(*args, chunk_bins=chunk_bins)
    chosen = choose_backend(OP, backend, target)
    if chosen == "reference":
        return reference.cost_volume_validated(*args)
    # Differentiable in K, K_source and T through torch, where they require it.
    projection = projection_matrices(OP, K, K_source, T)
    bins = depth_bins.to(torch.float64)
    manydepth = rules == "manydepth"
    if chosen == "triton":
        kernels = _triton.op_module(OP)
        return KernelCostVolume.apply(kernels, target, sources, projection, bins, border, manydepth)
    if torch.is_grad_enabled() and (projection.requires_grad or bins.requires_grad):
        return KernelCostVolume.apply(
            CPP_KERNELS, target, sources, projection, bins, border, manydepth
        )
    # Channels-last copies (free for channels_last inputs); autograd saves them
    # for the backward and permutes the channels-last gradients back.
    target_hwc = target.permute(0, 2, 3, 1).contiguous()
    sources_hwc = sources.permute(0, 1, 3, 4, 2).contiguous()
    return torch.ops.mfdgeo.cost_volume_forward(
        target_hwc, sources_hwc, projection, bins, border, rules == "manydepth"
    )


class _CppKernels:
    """The C++ ops under the names of the Triton module's launchers."""

    @staticmethod
    def forward(*args):
        return torch.ops.mfdgeo.cost_volume_forward(*args)

    @staticmethod
    def gradients(*args, features, geometry):
        grads = [None] * 4
        if features:
            grads[:2] = torch.ops.mfdgeo.cost_volume_backward(*args)
        if geometry:
            grads[2:] = torch.ops.mfdgeo.cost_volume_geometry_backward(*args)
        return tuple(grads)


CPP_KERNELS = _CppKernels()


class KernelCostVolume(torch.autograd.Function):
    """(target, sources, projection, bins) -> (cost, count) on ``kernels``
    (the C++ ops, used when the geometry requires a gradient, or the Triton
    module), differentiable in all four; the backward computes only the
    gradients asked for (the features', the geometry's or both, one pass on
    Triton). Without a geometry gradient the C++ op's own registered autograd
    runs instead (``_registration``)."""

    @staticmethod
    def forward(ctx, kernels, target, sources, projection, bins, border, manydepth):
        # Channels-last copies (free for channels_last inputs), kept for the backward.
        target_hwc = target.permute(0, 2, 3, 1).contiguous()
        sources_hwc = sources.permute(0, 1, 3, 4, 2).contiguous()
        cost, count = kernels.forward(target_hwc, sources_hwc, projection, bins, border, manydepth)
        ctx.save_for_backward(target_hwc, sources_hwc, projection, bins, count)
        ctx.kernels, ctx.options = kernels, (border, manydepth)
        ctx.mark_non_differentiable(count)
        return cost, count

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_cost, _grad_count):
        saved = (grad_cost.contiguous(), *ctx.saved_tensors, *ctx.options)
        wants = ctx.needs_input_grad[1:5]
        grads = ctx.kernels.gradients(
            *saved, features=wants[0] or wants[1], geometry=wants[2] or wants[3]
        )
        grads = [grad if want else None for grad, want in zip(grads, wants, strict=True)]
        if grads[0] is not None:
            grads[0] = grads[0].permute(0, 3, 1, 2)
        if grads[1] is not None:
            grads[1] = grads[1].permute(0, 1, 4, 2, 3)
        return (None, *grads, None, None)


def postprocess_cost_volume(cost, count, depth_bins, *, rules="mfdgeo"):
    """ManyDepth's post-processing of a cost volume.

    Args:
        cost: [B, D, H, W] from :func:`cost_volume`, D >= 1.
        count: [B, D, H, W] integer tensor from :func:`cost_volume`, on the
            device of ``cost``.
        depth_bins: [D] or [B, D], the bins the volume was built with.
        rules: ``"manydepth"`` picks the lowest-cost bin as ManyDepth does,
            the first minimum of the *filled* volume, so that a missing bin
            before the valid minimum wins a tie with it (a pixel whose valid
            bins all cost the same); ``"mfdgeo"`` takes valid bins only.

    Returns:
        filled [B, D, H, W]: ``cost`` with every bin without a valid match set
        to the pixel's largest cost;
        confidence [B, 1, H, W] bool: every bin of the pixel had a valid match
        (ManyDepth multiplies the filled volume by it before the depth encoder);
        lowest_cost_depth [B, 1, H, W]: the depth of the pixel's lowest-cost
        valid bin (the first bin where none is valid).
    """
    op = "postprocess_cost_volume"
    cost = _checks.require_tensor(op, "cost", cost)
    if cost.dim() != 4:
        _checks.fail_shape(op, "cost", "[B, D, H, W]", cost)
    if cost.shape[1] < 1:  # no bin to take the largest cost or the lowest-cost depth from
        _checks.fail_shape(op, "cost", "[B, D, H, W] with D >= 1", cost)
    if not isinstance(count, torch.Tensor) or tuple(count.shape) != tuple(cost.shape):
        got = _checks.shape_str(count.shape) if isinstance(count, torch.Tensor) else type(count)
        raise ValueError(
            f"{op}: argument 'count' must have shape {_checks.shape_str(cost.shape)}, got {got}"
        )
    if count.is_floating_point() or count.is_complex() or count.dtype == torch.bool:
        raise ValueError(f"{op}: argument 'count' must be an integer tensor, got {count.dtype}")
    _checks.require_device(op, "count", count, "cost", cost)
    B, D = cost.shape[:2]
    depth_bins = _checks.require_tensor(op, "depth_bins", depth_bins)
    _checks.require_device(op, "depth_bins", depth_bins, "cost", cost)
    if depth_bins.dim() == 1:
        depth_bins = depth_bins.expand(B, -1)
    if tuple(depth_bins.shape) != (B, D):
        _checks.fail_shape(op, "depth_bins", f"[{D}] or [{B}, {D}]", depth_bins)
    rules = _checks.choice(op, "rules", rules, RULES)
    missing = count == 0
    # Costs are >= 0 and missing bins hold 0, so the plain max is the max over valid bins.
    filled = torch.where(missing, cost.amax(dim=1, keepdim=True), cost)
    confidence = (~missing).all(dim=1, keepdim=True)
    if rules == "manydepth":  # argmin returns the first minimum; all-missing pixels -> bin 0
        lowest = filled.detach().argmin(dim=1, keepdim=True)
    else:
        masked = torch.where(missing, torch.full_like(cost, float("inf")), cost.detach())
        lowest = masked.argmin(dim=1, keepdim=True)
        lowest = torch.where(missing.all(dim=1, keepdim=True), torch.zeros_like(lowest), lowest)
    bins = depth_bins.to(cost.dtype)[:, :, None, None].expand(-1, -1, *cost.shape[2:])
    return filled, confidence, torch.gather(bins, 1, lowest)
