"""Triton kernels of cost_volume: the launchers take and return what the C++
ops ``mfdgeo::cost_volume_forward``, ``_backward`` and
``_geometry_backward`` do (csrc/cost_volume.h: channels-last features, the
folded float64 projection, the float64 bins, border, ManyDepth's rules).

Forward: one program per (b, bin, row) and block of ``BLOCK_U`` target
columns; it projects its pixels once per source view (float64, as the C++
kernel), gathers the four taps of ``BLOCK_C`` channels at a time and keeps
the per-pixel sum and count in registers. Nothing but cost and count is
written.

Backward: one program per (b, row) and block of columns, looping over the
bins and views, so that each target pixel's gradient is summed by one
program (no atomics). The gradient of the sources is a scatter: it is added
into int64 fixed-point accumulators (common.atomic_add_fixed), whose sum is
the same whatever order the programs run in. The geometry's gradient (the
projection's rows 0-2 and the bins) is reduced over each program's pixels
and written into the program's own slot of a float64 buffer, which torch sums
in a fixed order. The backward is therefore deterministic.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .. import _cost_volume as spec
from . import TRITON_DTYPES
from .aot import AotKernel
from .common import (
    accumulation_dtype,
    atomic_add_fixed,
    block_size,
    check_device,
    fixed_point_scale,
    from_fixed_point,
    tl_dtype,
)

OP = "cost_volume"


@triton.jit
def _match(projection, depth, u, v, lo, x_hi, y_hi, x_max, y_max, W, MANYDEPTH: tl.constexpr):
    """The matching rule of cost_volume.h for target pixels (u, v) of one row
    at one depth (float64 projection): validity, the cell's corner (clamped to
    (W - 2, H - 2) so that its four taps lie in the image), the taps' weights
    fx, fy, and what the geometry's gradient needs (p_x, p_y, 1 / (p_z + eps)
    and the rays d p_k / d depth)."""
    uu = u.to(tl.float64)
    vv = v.to(tl.float64)
    slope0 = tl.load(projection + 0)
    slope1 = tl.load(projection + 4)
    slope2 = tl.load(projection + 8)
    slope3 = tl.load(projection + 12)
    ray_offset0 = tl.load(projection + 1) * vv + tl.load(projection + 2)
    ray_offset1 = tl.load(projection + 5) * vv + tl.load(projection + 6)
    ray_offset2 = tl.load(projection + 9) * vv + tl.load(projection + 10)
    ray_offset3 = tl.load(projection + 13) * vv + tl.load(projection + 14)
    px = (depth * ray_offset0 + tl.load(projection + 3)) + (depth * slope0) * uu
    py = (depth * ray_offset1 + tl.load(projection + 7)) + (depth * slope1) * uu
    pz = (depth * ray_offset2 + tl.load(projection + 11)) + (depth * slope2) * uu
    z = (depth * ray_offset3 + tl.load(projection + 15)) + (depth * slope3) * uu
    inv = 1.0 / (pz + 1e-7)  # csrc/projection.h's kProjectionEps
    x = px * inv
    y = py * inv
    # NaN compares false, so NaN positions are invalid.
    valid = (x >= lo) & (x <= x_hi) & (y >= lo) & (y <= y_hi)
    if MANYDEPTH:  # no behind-camera test; a view whose projection is all zeros is skipped
        entries = tl.load(projection + tl.arange(0, 16))
        valid = valid & (tl.sum((entries != 0.0).to(tl.int32), axis=0) > 0)
    else:
        valid = valid & (z > 0.0)
    xs = tl.where(valid, x, 0.0)
    ys = tl.where(valid, y, 0.0)
    x0 = tl.minimum(xs.to(tl.int64), x_max)
    y0 = tl.minimum(ys.to(tl.int64), y_max)
    fx = xs - x0.to(tl.float64)
    fy = ys - y0.to(tl.float64)
    rays0 = ray_offset0 + slope0 * uu
    rays1 = ray_offset1 + slope1 * uu
    rays2 = ray_offset2 + slope2 * uu
    return valid, y0 * W + x0, fx, fy, px, py, inv, rays0, rays1, rays2


@triton.jit
def _weights(fx, fy, ACC: tl.constexpr):
    """The bilinear weights of taps (x0, y0), (x1, y0), (x0, y1), (x1, y1), as
    [BLOCK_U, 1] columns in the accumulation dtype (the C++ kernel's scalar_t)."""
    wa = ((1.0 - fx) * (1.0 - fy)).to(ACC)[:, None]
    wb = (fx * (1.0 - fy)).to(ACC)[:, None]
    wc = ((1.0 - fx) * fy).to(ACC)[:, None]
    wd = (fx * fy).to(ACC)[:, None]
    return wa, wb, wc, wd


@triton.jit
def _load_taps(tap, mask, step_x, step_y, ACC: tl.constexpr):
    """The four taps of a [BLOCK_U, BLOCK_C] tile of samples (``tap``: the
    cells' corners), in the accumulation dtype."""
    a = tl.load(tap, mask=mask, other=0.0).to(ACC)
    b = tl.load(tap + step_x, mask=mask, other=0.0).to(ACC)
    c = tl.load(tap + step_y, mask=mask, other=0.0).to(ACC)
    d = tl.load(tap + step_x + step_y, mask=mask, other=0.0).to(ACC)
    return a, b, c, d


@triton.jit
def _divisor(n, MANYDEPTH: tl.constexpr, ACC: tl.constexpr):
    """cost = sum / divisor(count): ManyDepth's count + 1e-7, else max(count, 1)."""
    if MANYDEPTH:
        divisor = n.to(ACC) + 1e-7
    else:
        divisor = tl.maximum(n, 1).to(ACC)
    return divisor


@triton.jit
def _forward_kernel(
    target,  # [B, H, W, C]
    sources,  # [B, S, H, W, C]
    projection,  # [B, S, 4, 4] float64
    bins,  # [B, D] float64
    cost,  # [B, D, H, W]
    count,  # [B, D, H, W] int32
    S,
    C,
    H,
    W,
    D,
    border,
    x_lo,  # float64 window of the matching rules: [x_lo, x_hi] x [x_lo, y_hi]
    x_hi,
    y_hi,
    x_max,  # the cell corner's largest column and row: max(W - 2, 0), max(H - 2, 0)
    y_max,
    step_x,  # elements from a tap to the next column's (0 for W = 1) and row's
    step_y,
    MANYDEPTH: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK_U: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    row = tl.program_id(0).to(tl.int64)  # (b, d, v)
    v = row % H
    d = (row // H) % D
    b = row // (H * D)
    u = border + tl.program_id(1).to(tl.int64) * BLOCK_U + tl.arange(0, BLOCK_U)
    in_columns = u < W - border
    inside = in_columns & (v >= border) & (v <= H - 1 - border)
    depth = tl.load(bins + b * D + d)
    channels = tl.arange(0, BLOCK_C)
    target_pixel = ((b * H + v) * W + u) * C
    total = tl.zeros([BLOCK_U], dtype=ACC)
    counted = tl.zeros([BLOCK_U], dtype=tl.int32)
    for s in range(S):
        view = b * S + s
        valid, corner, fx, fy, _, _, _, _, _, _ = _match(
            projection + view * 16, depth, u, v, x_lo, x_hi, y_hi, x_max, y_max, W, MANYDEPTH
        )
        valid = valid & inside
        wa, wb, wc, wd = _weights(fx, fy, ACC)
        image = sources + view * H * W * C
        error = tl.zeros([BLOCK_U], dtype=ACC)
        for c0 in range(0, C, BLOCK_C):
            c = c0 + channels
            mask = valid[:, None] & (c < C)[None, :]
            t = tl.load(target + target_pixel[:, None] + c[None, :], mask=mask, other=0.0)
            tap = image + corner[:, None] * C + c[None, :]
            a, bb, cc, dd = _load_taps(tap, mask, step_x, step_y, ACC)
            blend = wa * a + wb * bb + wc * cc + wd * dd
            error += tl.sum(tl.abs(t.to(ACC) - blend), axis=1)
        error = error / C
        if MANYDEPTH:  # a view counts only where its error is non-zero
            valid = valid & (error > 0.0)
        total += tl.where(valid, error, 0.0)
        counted += valid.to(tl.int32)
    out = row * W + u
    cost_value = total / _divisor(counted, MANYDEPTH, ACC)
    tl.store(cost + out, cost_value.to(cost.dtype.element_ty), mask=in_columns)
    tl.store(count + out, counted, mask=in_columns)


@triton.jit
def _scatter_taps(accumulator, signed, wa, wb, wc, wd, step_x, step_y, scale, mask):
    """Adds -w_k * signed into the four taps' fixed-point accumulators."""
    atomic_add_fixed(accumulator, -wa * signed, scale, mask & (wa != 0.0))
    atomic_add_fixed(accumulator + step_x, -wb * signed, scale, mask & (wb != 0.0))
    atomic_add_fixed(accumulator + step_y, -wc * signed, scale, mask & (wc != 0.0))
    atomic_add_fixed(accumulator + step_x + step_y, -wd * signed, scale, mask & (wd != 0.0))


@triton.jit
def _add_geometry_gradient(
    projection_slot, bin_slot, dabs, a, b, c, d, fx, fy, C, g, px, py, inv, ray0, ray1, ray2,
    depth, u, v,
):  # fmt: skip
    """Adds one (bin, view, block of channels)'s part of the gradient with
    respect to the projection's 16 entries (row 3 gets 0: the source depth
    only selects valid samples) and the bin into the program's own slots.
    ``dabs`` = d|t - I| / dI per channel (0 where masked), ``g`` the incoming
    gradient over the divisor per pixel, both float64."""
    a = a.to(tl.float64)
    b = b.to(tl.float64)
    c = c.to(tl.float64)
    d = d.to(tl.float64)
    gx = fx[:, None]
    gy = fy[:, None]
    # d mean_c |t - I(x, y)| / dx and / dy, from the weights' derivatives.
    dx = tl.sum(dabs * ((1.0 - gy) * (b - a) + gy * (d - c)), axis=1) / C
    dy = tl.sum(dabs * ((1.0 - gx) * (c - a) + gx * (d - b)), axis=1) / C
    # x = p_x / (p_z + eps), y = p_y / (p_z + eps).
    g_px = g * dx * inv
    g_py = g * dy * inv
    g_pz = -(g_px * px + g_py * py) * inv
    columns = tl.arange(0, 16)  # the projection's entries, row-major
    row = columns[None, :] // 4
    col = columns[None, :] % 4
    grad_row = tl.where(
        row == 0,
        g_px[:, None],
        tl.where(row == 1, g_py[:, None], tl.where(row == 2, g_pz[:, None], 0.0)),
    )
    uu = u.to(tl.float64)[:, None]
    point = tl.where(
        col == 0,
        depth * uu,
        tl.where(col == 1, depth * v.to(tl.float64), tl.where(col == 2, depth, 1.0)),
    )
    slot = projection_slot + columns
    tl.store(slot, tl.load(slot) + tl.sum(grad_row * point, axis=0))
    # p_k = depth * ray_k(u) + translation_k.
    tl.store(bin_slot, tl.load(bin_slot) + tl.sum(g_px * ray0 + g_py * ray1 + g_pz * ray2, axis=0))


@triton.jit
def _backward_kernel(
    grad_cost,  # [B, D, H, W]
    target,
    sources,
    projection,
    bins,
    count,
    scale,  # [1] float64: the fixed-point scale of grad_sources
    grad_target,  # [B, H, W, C]
    grad_sources,  # [B, S, H, W, C] int64 fixed point
    partial_projection,  # [B * H * blocks, S, 16] float64
    partial_bins,  # [B * H * blocks, D] float64
    S,
    C,
    H,
    W,
    D,
    border,
    x_lo,
    x_hi,
    y_hi,
    x_max,
    y_max,
    step_x,
    step_y,
    MANYDEPTH: tl.constexpr,
    FEATURES: tl.constexpr,  # the gradients of target and sources
    GEOMETRY: tl.constexpr,  # the gradients of the projection and the bins
    ACC: tl.constexpr,
    BLOCK_U: tl.constexpr,
    BLOCK_C: tl.constexpr,
):
    row = tl.program_id(0).to(tl.int64)  # (b, v)
    v = row % H
    b = row // H
    program = row * tl.num_programs(1) + tl.program_id(1)
    u = border + tl.program_id(1).to(tl.int64) * BLOCK_U + tl.arange(0, BLOCK_U)
    inside = (u < W - border) & (v >= border) & (v <= H - 1 - border)
    channels = tl.arange(0, BLOCK_C)
    target_pixel = ((b * H + v) * W + u) * C
    fixed_scale = tl.load(scale)
    for c0 in range(0, C, BLOCK_C):
        c = c0 + channels
        tile = inside[:, None] & (c < C)[None, :]
        t = tl.load(target + target_pixel[:, None] + c[None, :], mask=tile, other=0.0).to(ACC)
        grad_t = tl.zeros([BLOCK_U, BLOCK_C], dtype=ACC)
        for d in range(D):
            out = ((b * D + d) * H + v) * W + u
            g = tl.load(grad_cost + out, mask=inside, other=0.0).to(ACC)
            g = g / _divisor(tl.load(count + out, mask=inside, other=0), MANYDEPTH, ACC)
            depth = tl.load(bins + b * D + d)
            for s in range(S):
                view = b * S + s
                valid, corner, fx, fy, px, py, inv, ray0, ray1, ray2 = _match(
                    projection + view * 16,
                    depth,
                    u,
                    v,
                    x_lo,
                    x_hi,
                    y_hi,
                    x_max,
                    y_max,
                    W,
                    MANYDEPTH,
                )
                valid = valid & inside & (g != 0.0)
                mask = valid[:, None] & (c < C)[None, :]
                wa, wb, wc, wd = _weights(fx, fy, ACC)
                tap = corner[:, None] * C + c[None, :]
                a, bb, cc, dd = _load_taps(
                    sources + view * H * W * C + tap, mask, step_x, step_y, ACC
                )
                diff = t - (wa * a + wb * bb + wc * cc + wd * dd)
                sign = tl.where(diff > 0.0, 1.0, tl.where(diff < 0.0, -1.0, 0.0)).to(ACC)
                if FEATURES:
                    signed = tl.where(mask, sign * (g / C)[:, None], 0.0)
                    grad_t += signed
                    accumulator = grad_sources + view * H * W * C + tap
                    _scatter_taps(
                        accumulator, signed, wa, wb, wc, wd, step_x, step_y, fixed_scale, mask
                    )
                if GEOMETRY:
                    _add_geometry_gradient(
                        partial_projection + (program * S + s) * 16,
                        partial_bins + program * D + d,
                        tl.where(mask, -sign, 0.0).to(tl.float64),  # d|t - I| / dI
                        a, bb, cc, dd, fx, fy, C,
                        tl.where(valid, g.to(tl.float64), 0.0),
                        px, py, inv, ray0, ray1, ray2, depth, u, v,
                    )  # fmt: skip
        if FEATURES:
            store = grad_target + target_pixel[:, None] + c[None, :]
            tl.store(store, grad_t.to(grad_target.dtype.element_ty), mask=tile)


def _dims(target, sources, depth_bins, border, manydepth):
    """The sizes, then the window of the matching rules: ManyDepth's reaches
    one pixel further."""
    B, H, W, C = target.shape
    D = depth_bins.shape[1]
    reach = 0 if manydepth else 1
    x_hi = float(min(W - reach - border, W - 1))
    y_hi = float(min(H - reach - border, H - 1))
    return B, sources.shape[1], C, H, W, D, x_hi, y_hi


def _window(border, C, H, W, x_hi, y_hi):
    """The kernels' trailing scalars: border, the window, the corner's clamp
    and the tap steps (csrc/cost_volume.cpp's WindowSamples)."""
    step_x = C if W > 1 else 0
    step_y = W * C if H > 1 else 0
    return border, float(border), x_hi, y_hi, max(W - 2, 0), max(H - 2, 0), step_x, step_y


def _blocks(W, C, border):
    columns = max(W - 2 * border, 1)
    return block_size(columns, 16, 32), block_size(C, 16, 32)


def forward(target, sources, projection, depth_bins, border, manydepth=False):
    """(cost [B, D, H, W], count int32) of csrc/cost_volume.h."""
    spec.check_fake(target, sources, projection, depth_bins, TRITON_DTYPES)
    spec.check_border_fake(border)
    check_device(OP, target=target, sources=sources, projection=projection, depth_bins=depth_bins)
    B, S, C, H, W, D, x_hi, y_hi = _dims(target, sources, depth_bins, border, manydepth)
    cost = target.new_zeros((B, D, H, W))
    count = torch.zeros((B, D, H, W), dtype=torch.int32, device=target.device)
    columns = W - 2 * border
    if cost.numel() == 0 or columns <= 0 or H - 2 * border <= 0:
        return cost, count
    block_u, block_c = _blocks(W, C, border)
    grid = (B * D * H, triton.cdiv(columns, block_u))
    _forward_kernel[grid](
        target.contiguous(),
        sources.contiguous(),
        projection.contiguous(),
        depth_bins.contiguous(),
        cost,
        count,
        S,
        C,
        H,
        W,
        D,
        *_window(border, C, H, W, x_hi, y_hi),
        MANYDEPTH=bool(manydepth),
        ACC=tl_dtype(accumulation_dtype(target.dtype)),
        BLOCK_U=block_u,
        BLOCK_C=block_c,
    )
    return cost, count


def gradients(
    grad_cost,
    target,
    sources,
    projection,
    depth_bins,
    count,
    border,
    manydepth=False,
    features=True,
    geometry=True,
):
    """(grad_target, grad_sources, grad_projection, grad_bins), each None
    unless asked for (``features``: the first two, ``geometry``: the last two),
    from one pass over the volume."""
    spec.check_backward_fake(
        grad_cost, target, sources, projection, depth_bins, count, border, TRITON_DTYPES
    )
    check_device(
        OP, target=target, sources=sources, projection=projection, depth_bins=depth_bins,
        grad_cost=grad_cost, count=count,
    )  # fmt: skip
    B, S, C, H, W, D, x_hi, y_hi = _dims(target, sources, depth_bins, border, manydepth)
    device = target.device
    grad_target = torch.zeros_like(target, memory_format=torch.contiguous_format)
    accumulated = torch.zeros(sources.shape, dtype=torch.int64, device=device)
    block_u, block_c = _blocks(W, C, border)
    columns = W - 2 * border
    blocks = triton.cdiv(max(columns, 1), block_u)
    partial_projection = torch.zeros((B * H * blocks, S, 16), dtype=torch.float64, device=device)
    partial_bins = torch.zeros((B * H * blocks, D), dtype=torch.float64, device=device)
    grad_cost = grad_cost.contiguous()
    # Every contribution to one element of the sources' gradient is at most
    # |grad_cost| / divisor / C times a weight; the weights sum to 1.
    scale = fixed_point_scale(grad_cost.abs().sum(dtype=torch.float64))
    if grad_cost.numel() and sources.numel() and columns > 0 and H - 2 * border > 0 and D:
        _backward_kernel[(B * H, blocks)](
            grad_cost,
            target.contiguous(),
            sources.contiguous(),
            projection.contiguous(),
            depth_bins.contiguous(),
            count.contiguous(),
            scale,
            grad_target,
            accumulated,
            partial_projection,
            partial_bins,
            S,
            C,
            H,
            W,
            D,
            *_window(border, C, H, W, x_hi, y_hi),
            MANYDEPTH=bool(manydepth),
            FEATURES=bool(features),
            GEOMETRY=bool(geometry),
            ACC=tl_dtype(accumulation_dtype(target.dtype)),
            BLOCK_U=block_u,
            BLOCK_C=block_c,
        )
    grads = [None] * 4
    if features:
        grads[0] = grad_target
        grads[1] = from_fixed_point(accumulated, scale, target.dtype)
    if geometry:
        grads[2] = partial_projection.view(B, H * blocks, S, 4, 4).sum(dim=1)
        grads[3] = partial_bins.view(B, H * blocks, D).sum(dim=1)
    return tuple(grads)


def backward(grad_cost, target, sources, projection, depth_bins, count, border, manydepth=False):
    """(grad_target, grad_sources) of mfdgeo::cost_volume_backward."""
    args = (grad_cost, target, sources, projection, depth_bins, count, border, manydepth)
    return gradients(*args, features=True, geometry=False)[:2]


def geometry_backward(
    grad_cost, target, sources, projection, depth_bins, count, border, manydepth=False
):
    """(grad_projection [B, S, 4, 4], grad_bins [B, D]) float64 of
    mfdgeo::cost_volume_geometry_backward."""
    args = (grad_cost, target, sources, projection, depth_bins, count, border, manydepth)
    return gradients(*args, features=False, geometry=True)[2:]


CUDA_KERNELS = {
    "cost_volume_forward": forward,
    "cost_volume_backward": backward,
    "cost_volume_geometry_backward": geometry_backward,
}


def _aot_kernels() -> list[AotKernel]:
    """Both kernels in float32 and bfloat16, each rule and gradient branch once."""
    scalars = {n: "i64" for n in ("S", "C", "H", "W", "D", "border")}
    scalars.update(x_lo="fp64", x_hi="fp64", y_hi="fp64")
    scalars.update({n: "i64" for n in ("x_max", "y_max", "step_x", "step_y")})
    blocks = {"BLOCK_U": 32, "BLOCK_C": 32}

    def forward_kernel(name, manydepth):
        signature = {"target": f"*{name}", "sources": f"*{name}", "projection": "*fp64"}
        signature.update(bins="*fp64", cost=f"*{name}", count="*i32", **scalars)
        constants = {"MANYDEPTH": manydepth, "ACC": tl.float32, **blocks}
        return AotKernel(f"cost_volume_forward[{name}]", _forward_kernel, signature, constants)

    def backward_kernel(name, manydepth, features, geometry):
        signature = {"grad_cost": f"*{name}", "target": f"*{name}", "sources": f"*{name}"}
        signature.update(projection="*fp64", bins="*fp64", count="*i32", scale="*fp64")
        signature.update(grad_target=f"*{name}", grad_sources="*i64")
        signature.update(partial_projection="*fp64", partial_bins="*fp64", **scalars)
        constants = {"MANYDEPTH": manydepth, "ACC": tl.float32, **blocks}
        constants.update(FEATURES=features, GEOMETRY=geometry)
        return AotKernel(f"cost_volume_backward[{name}]", _backward_kernel, signature, constants)

    return [
        forward_kernel("fp32", manydepth=False),
        forward_kernel("bf16", manydepth=True),
        backward_kernel("fp32", manydepth=False, features=True, geometry=True),
        backward_kernel("bf16", manydepth=True, features=True, geometry=False),
    ]


AOT_KERNELS = _aot_kernels()
