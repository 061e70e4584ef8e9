"""Plane-sweep cost volume: C++ op registration and the public function."""

from __future__ import annotations

import torch

from . import _checks, _loader
from ._backend import choose_backend
from ._geometry import projection_matrices

OP = "cost_volume"
RULES = ("mfdgeo", "manydepth")


def normalize_args(target, sources, K, T, depth_bins, K_source, border, rules="mfdgeo"):
    """Checks the arguments of :func:`cost_volume` and returns them in full form:
    target [B, C, H, W], sources [B, S, C, H, W], K [B, 3, 3], K_source
    [B, S, 3, 3], T [B, S, 4, 4], depth_bins [B, D], border, rules."""
    target = _checks.require_tensor(OP, "target", target)
    if target.dim() != 4:
        _checks.fail_shape(OP, "target", "[B, C, H, W]", target)
    B, C, H, W = target.shape
    if C < 1:
        _checks.fail_shape(OP, "target", "[B, C, H, W] with C >= 1", target)
    given = _checks.require_tensor(OP, "sources", sources)
    unstacked = given.dim() == 4
    sources = given[:, None] if unstacked else given
    if sources.dim() != 5 or sources.shape[0] != B or tuple(sources.shape[2:]) != (C, H, W):
        expected = f"[{B}, S, {C}, {H}, {W}] (or [{B}, {C}, {H}, {W}] for S = 1)"
        _checks.fail_shape(OP, "sources", expected, given)
    _checks.require_like(OP, "sources", sources, "target", target)
    S = sources.shape[1]
    if S < 1:
        _checks.fail_shape(OP, "sources", f"[{B}, S, {C}, {H}, {W}] with S >= 1", sources)
    K = _checks.intrinsics(OP, "K", K, B, target)
    K_source = _checks.source_intrinsics(OP, K_source, K, S, target)
    T = _checks.poses(OP, "T", T, B, S, target, allow_unstacked=unstacked or S == 1)
    given = _checks.require_tensor(OP, "depth_bins", depth_bins)
    _checks.require_device(OP, "depth_bins", given, "target", target)
    depth_bins = given.expand(B, -1) if given.dim() == 1 else given
    if depth_bins.dim() != 2 or depth_bins.shape[0] != B or depth_bins.shape[1] < 1:
        _checks.fail_shape(OP, "depth_bins", f"[D] or [{B}, D] with D >= 1", given)
    _checks.require_positive(OP, "depth_bins", depth_bins)
    if isinstance(border, bool) or not isinstance(border, int) or border < 0:
        raise ValueError(f"{OP}: argument 'border' must be an int >= 0, got {border!r}")
    if rules not in RULES:
        raise ValueError(f"{OP}: argument 'rules' must be one of {RULES}, got {rules!r}")
    return target, sources, K, K_source, T, depth_bins, border, rules


if _loader.HAVE_EXTENSION:
    # The op takes channels-last features: target [B, H, W, C], sources
    # [B, S, H, W, C] (csrc/cost_volume.h).
    @torch.library.register_fake("mfdgeo::cost_volume_forward")
    def _forward_fake(target, sources, projection, depth_bins, border, manydepth=False):
        B, H, W, _ = target.shape
        shape = (B, depth_bins.shape[1], H, W)
        cost = torch.empty(shape, dtype=target.dtype, device=target.device)
        return cost, torch.empty(shape, dtype=torch.int32, device=target.device)

    @torch.library.register_fake("mfdgeo::cost_volume_backward")
    def _backward_fake(
        grad_cost, target, sources, projection, depth_bins, count, border, manydepth=False
    ):
        return (
            torch.empty(target.shape, dtype=target.dtype, device=target.device),
            torch.empty(sources.shape, dtype=sources.dtype, device=sources.device),
        )

    def _setup_context(ctx, inputs, output):
        target, sources, projection, depth_bins, border, manydepth = inputs
        ctx.save_for_backward(target, sources, projection, depth_bins, output[1])
        ctx.border, ctx.manydepth = border, manydepth

    def _backward(ctx, grad_cost, _grad_count):
        target, sources, projection, depth_bins, count = ctx.saved_tensors
        grad_target, grad_sources = torch.ops.mfdgeo.cost_volume_backward(
            grad_cost, target, sources, projection, depth_bins, count, ctx.border, ctx.manydepth
        )
        needs = ctx.needs_input_grad
        return (
            grad_target if needs[0] else None,
            grad_sources if needs[1] else None,
            None,
            None,
            None,
            None,
        )

    torch.library.register_autograd(
        "mfdgeo::cost_volume_forward", _backward, setup_context=_setup_context
    )


def cost_volume(
    target, sources, K, T, depth_bins, *, K_source=None, border=2, rules="mfdgeo", backend="auto"
):
    """Plane-sweep L1 cost volume of ``target`` against warped ``sources``.

    Args:
        target: [B, C, H, W] target-view features.
        sources: [B, S, C, H, W] source-view features ([B, C, H, W] for S = 1).
        K: [B, 3, 3] or [B, 4, 4] intrinsics at this resolution (or [3, 3] /
            [4, 4] shared by the batch).
        T: [B, S, 4, 4] target-to-source transforms ([B, 4, 4] for S = 1).
        depth_bins: [D] or [B, D] positive depth hypotheses.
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
            float32/float64), ``"cpp"`` or ``"reference"``.

    Returns:
        cost [B, D, H, W]: mean over channels of |target - bilinear(source)|,
        averaged over the source views with a valid match (0 where none);
        count [B, D, H, W] int32: number of valid source views.

    Differentiable with respect to ``target`` and ``sources``; ``K``, ``T`` and
    ``depth_bins`` are treated as constants.
    """
    target, sources, K, K_source, T, depth_bins, border, rules = normalize_args(
        target, sources, K, T, depth_bins, K_source, border, rules
    )
    if choose_backend(OP, backend, target) == "reference":
        from . import reference

        return reference.cost_volume(
            target, sources, K, T, depth_bins, K_source=K_source, border=border, rules=rules
        )
    projection = projection_matrices(OP, K.detach(), K_source.detach(), T.detach())
    bins = depth_bins.detach().to(torch.float64)
    # Channels-last copies (free for channels_last inputs); autograd saves them
    # for the backward and permutes the channels-last gradients back.
    target_hwc = target.permute(0, 2, 3, 1).contiguous()
    sources_hwc = sources.permute(0, 1, 3, 4, 2).contiguous()
    return torch.ops.mfdgeo.cost_volume_forward(
        target_hwc, sources_hwc, projection, bins, border, rules == "manydepth"
    )


def postprocess_cost_volume(cost, count, depth_bins, *, rules="mfdgeo"):
    """ManyDepth's post-processing of a cost volume.

    Args:
        cost: [B, D, H, W] from :func:`cost_volume`.
        count: [B, D, H, W] from :func:`cost_volume`.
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
    if not isinstance(count, torch.Tensor) or tuple(count.shape) != tuple(cost.shape):
        got = _checks.shape_str(count.shape) if isinstance(count, torch.Tensor) else type(count)
        raise ValueError(
            f"{op}: argument 'count' must have shape {_checks.shape_str(cost.shape)}, got {got}"
        )
    B, D = cost.shape[:2]
    depth_bins = _checks.require_tensor(op, "depth_bins", depth_bins)
    if depth_bins.dim() == 1:
        depth_bins = depth_bins.expand(B, -1)
    if tuple(depth_bins.shape) != (B, D):
        _checks.fail_shape(op, "depth_bins", f"[{D}] or [{B}, {D}]", depth_bins)
    if rules not in RULES:
        raise ValueError(f"{op}: argument 'rules' must be one of {RULES}, got {rules!r}")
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
