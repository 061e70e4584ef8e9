"""Triton kernels of backproject_warp (the specification: csrc/backproject_warp.h).

Both kernels run on a grid (num_blocks, B): program (i, b) takes batch item
b and the block of BLOCK target pixels n = i * BLOCK + [0, BLOCK) of the
flattened H x W image. It projects each pixel at its depth once (float64,
as the C++ kernel: rays from projection rows, 1 / (p_z + 1e-7), valid =
z > 0 and inside the image), computes the four bilinear taps with the
padding rules of ``sample_row_padded`` (csrc/backproject_warp.cpp), then
loops over the channels.

* ``_forward_kernel`` writes warped[b, :, n] (the taps read through the
  channel loop) and valid[b, n].
* ``_backward_kernel`` scatters w_k * grad_warped into grad_source's four
  taps, sums grad_warped * source over the channels per tap, and from it
  (chain rule through x, y) writes grad_depth[b, n] and the block's partial
  sums of d loss / d projection[b, 0:3, :] into its own slot of a
  [B, num_blocks, 12] float64 buffer.

Deterministic: the forward and grad_depth have one writer per element. The
grad_source scatter (many pixels sample one source pixel) adds fixed-point
int64 values (common.atomic_add_fixed), and integer addition gives the same
bits in any order. The projection gradient has no atomics: each program
reduces its own block with tl.sum and torch sums the partial buffer over
the blocks, both in a fixed order. Row 3 of the projection (the source
depth z, which only selects ``valid``) has gradient 0, as in the C++ kernel.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .._backproject_warp import check_backward_fake, check_fake
from . import TRITON_DTYPES, aot, common

OP = "backproject_warp"
BLOCK_PIXELS = 128
NUM_WARPS = 4


@triton.jit
def _block_pixels(H, W, BLOCK: tl.constexpr):
    """Program (block, b)'s batch item b, the plane size H * W and its target
    pixels n (flattened) with their in-image mask."""
    block = tl.program_id(0).to(tl.int64)
    b = tl.program_id(1).to(tl.int64)
    plane = tl.cast(H, tl.int64) * W
    n = block * BLOCK + tl.arange(0, BLOCK)
    return block, b, plane, n, n < plane


@triton.jit
def _project(projection_ptr, depth_ptr, b, n, mask, H, W):
    """Target pixels n of batch item b at their depths, projected as in
    backproject_warp.cpp: (d, u, v, x, y, 1 / (p_z + eps), the rays
    d p_k / d depth, valid)."""
    P = projection_ptr + b * 16
    # tl.cast, not .to(): Triton passes an integer argument of 1 as a constant.
    plane = tl.cast(H, tl.int64) * W
    d = tl.load(depth_ptr + b * plane + n, mask=mask, other=0.0).to(tl.float64)
    u = (n % W).to(tl.float64)
    v = (n // W).to(tl.float64)
    # ray_k = P[k, 0] u + (P[k, 1] v + P[k, 2]); p_k = d ray_k + P[k, 3]
    r0 = (tl.load(P + 1) * v + tl.load(P + 2)) + tl.load(P + 0) * u
    r1 = (tl.load(P + 5) * v + tl.load(P + 6)) + tl.load(P + 4) * u
    r2 = (tl.load(P + 9) * v + tl.load(P + 10)) + tl.load(P + 8) * u
    r3 = (tl.load(P + 13) * v + tl.load(P + 14)) + tl.load(P + 12) * u
    inv = 1.0 / (d * r2 + tl.load(P + 11) + 1e-7)  # kProjectionEps
    x = (d * r0 + tl.load(P + 3)) * inv
    y = (d * r1 + tl.load(P + 7)) * inv
    z = d * r3 + tl.load(P + 15)
    x_max = tl.cast(W - 1, tl.float64)
    y_max = tl.cast(H - 1, tl.float64)
    valid = (z > 0.0) & (x >= 0.0) & (x <= x_max) & (y >= 0.0) & (y <= y_max)
    return d, u, v, x, y, inv, r0, r1, r2, valid


@triton.jit
def _taps(x, y, H, W, BORDER: tl.constexpr, ACC: tl.constexpr):
    """The four bilinear taps (x0,y0), (x1,y0), (x0,y1), (x1,y1) at x, y:
    sample_row_padded's rules. Returns their pixel offsets in the plane,
    whether each is inside the image (and x, y defined), their weights (in
    ACC, as the C++ kernel's scalar_t) and the weights' derivatives with
    respect to x and y. A tap outside has weight and derivatives 0 and the
    offset of the nearest image pixel."""
    x_max = tl.cast(W - 1, tl.float64)
    y_max = tl.cast(H - 1, tl.float64)
    defined = (x == x) & (y == y)
    # Zeros padding: points beyond one pixel outside read nothing; bounding
    # them keeps the int conversion defined. Border clamps into the image.
    if BORDER:
        lo_x = 0.0
        lo_y = 0.0
        hi_x = x_max
        hi_y = y_max
    else:
        lo_x = -2.0
        lo_y = -2.0
        hi_x = x_max + 2.0
        hi_y = y_max + 2.0
    # Strictly inside the clamping range a coordinate keeps its derivative
    # (border: a clamped one, the border itself included, has derivative 0);
    # NaN goes to lo and reads nothing (not `defined`).
    free_x = (x > lo_x) & (x < hi_x)
    free_y = (y > lo_y) & (y < hi_y)
    xc = tl.where(free_x, x, tl.where(x >= hi_x, hi_x, lo_x))
    yc = tl.where(free_y, y, tl.where(y >= hi_y, hi_y, lo_y))
    if BORDER:
        gx = tl.where(free_x, 1.0, 0.0).to(tl.float64)
        gy = tl.where(free_y, 1.0, 0.0).to(tl.float64)
    else:
        gx = tl.full(x.shape, 1.0, tl.float64)
        gy = tl.full(y.shape, 1.0, tl.float64)
    fx = tl.floor(xc)
    fy = tl.floor(yc)
    x0 = fx.to(tl.int32)
    y0 = fy.to(tl.int32)
    wx1 = xc - fx
    wy1 = yc - fy
    wx0 = 1.0 - wx1
    wy0 = 1.0 - wy1
    in_x0 = (x0 >= 0) & (x0 < W)
    in_x1 = (x0 + 1 >= 0) & (x0 + 1 < W)
    in_y0 = (y0 >= 0) & (y0 < H)
    in_y1 = (y0 + 1 >= 0) & (y0 + 1 < H)
    in0 = defined & in_x0 & in_y0
    in1 = defined & in_x1 & in_y0
    in2 = defined & in_x0 & in_y1
    in3 = defined & in_x1 & in_y1
    xa = tl.minimum(tl.maximum(x0, 0), W - 1).to(tl.int64)
    xb = tl.minimum(tl.maximum(x0 + 1, 0), W - 1).to(tl.int64)
    ya = tl.minimum(tl.maximum(y0, 0), H - 1).to(tl.int64) * W
    yb = tl.minimum(tl.maximum(y0 + 1, 0), H - 1).to(tl.int64) * W
    w0 = tl.where(in0, wx0 * wy0, 0.0).to(ACC)
    w1 = tl.where(in1, wx1 * wy0, 0.0).to(ACC)
    w2 = tl.where(in2, wx0 * wy1, 0.0).to(ACC)
    w3 = tl.where(in3, wx1 * wy1, 0.0).to(ACC)
    dx0 = tl.where(in0, -wy0 * gx, 0.0)
    dx1 = tl.where(in1, wy0 * gx, 0.0)
    dx2 = tl.where(in2, -wy1 * gx, 0.0)
    dx3 = tl.where(in3, wy1 * gx, 0.0)
    dy0 = tl.where(in0, -wx0 * gy, 0.0)
    dy1 = tl.where(in1, -wx1 * gy, 0.0)
    dy2 = tl.where(in2, wx0 * gy, 0.0)
    dy3 = tl.where(in3, wx1 * gy, 0.0)
    return (
        ya + xa, ya + xb, yb + xa, yb + xb, in0, in1, in2, in3,
        w0, w1, w2, w3, dx0, dx1, dx2, dx3, dy0, dy1, dy2, dy3,
    )  # fmt: skip


@triton.jit
def _forward_kernel(
    source_ptr,
    depth_ptr,
    projection_ptr,
    warped_ptr,
    valid_ptr,
    C,
    H,
    W,
    BORDER: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK: tl.constexpr,
):
    block, b, plane, n, mask = _block_pixels(H, W, BLOCK)
    _d, _u, _v, x, y, _inv, _r0, _r1, _r2, valid = _project(
        projection_ptr, depth_ptr, b, n, mask, H, W
    )
    (
        o0, o1, o2, o3, _in0, _in1, _in2, _in3,
        w0, w1, w2, w3, _dx0, _dx1, _dx2, _dx3, _dy0, _dy1, _dy2, _dy3,
    ) = _taps(x, y, H, W, BORDER, ACC)  # fmt: skip
    tl.store(valid_ptr + b * plane + n, valid.to(tl.int8), mask=mask)
    for c in range(0, C):
        base = (b * C + c) * plane
        image = source_ptr + base
        # All four taps, branch-free: an outside tap has weight 0 (as in C++).
        out = w0 * tl.load(image + o0, mask=mask, other=0.0).to(ACC)
        out += w1 * tl.load(image + o1, mask=mask, other=0.0).to(ACC)
        out += w2 * tl.load(image + o2, mask=mask, other=0.0).to(ACC)
        out += w3 * tl.load(image + o3, mask=mask, other=0.0).to(ACC)
        tl.store(warped_ptr + base + n, out.to(warped_ptr.dtype.element_ty), mask=mask)


@triton.jit
def _backward_kernel(
    grad_warped_ptr,
    source_ptr,
    depth_ptr,
    projection_ptr,
    scale_ptr,
    grad_source_ptr,  # int64 fixed-point accumulators
    grad_depth_ptr,
    partial_ptr,  # [B, num_blocks, 12] float64
    C,
    H,
    W,
    num_blocks,
    BORDER: tl.constexpr,
    ACC: tl.constexpr,
    BLOCK: tl.constexpr,
):
    block, b, plane, n, mask = _block_pixels(H, W, BLOCK)
    depth, u, v, x, y, inv_pz, r0, r1, r2, _valid = _project(
        projection_ptr, depth_ptr, b, n, mask, H, W
    )
    (
        o0, o1, o2, o3, in0, in1, in2, in3,
        w0, w1, w2, w3, dx0, dx1, dx2, dx3, dy0, dy1, dy2, dy3,
    ) = _taps(x, y, H, W, BORDER, ACC)  # fmt: skip
    scale = tl.load(scale_ptr)
    # Pass 1, over the channels: scatter into the source taps and sum
    # grad * source per tap (dot_k), which gives d loss / d (x, y).
    dot0 = tl.zeros([BLOCK], ACC)
    dot1 = tl.zeros([BLOCK], ACC)
    dot2 = tl.zeros([BLOCK], ACC)
    dot3 = tl.zeros([BLOCK], ACC)
    for c in range(0, C):
        base = (b * C + c) * plane
        image = source_ptr + base
        grad_image = grad_source_ptr + base
        g = tl.load(grad_warped_ptr + base + n, mask=mask, other=0.0).to(ACC)
        dot0 += g * tl.load(image + o0, mask=mask, other=0.0).to(ACC)
        dot1 += g * tl.load(image + o1, mask=mask, other=0.0).to(ACC)
        dot2 += g * tl.load(image + o2, mask=mask, other=0.0).to(ACC)
        dot3 += g * tl.load(image + o3, mask=mask, other=0.0).to(ACC)
        # Outside taps add 0 in C++: skip their atomics.
        common.atomic_add_fixed(grad_image + o0, w0 * g, scale, mask & in0)
        common.atomic_add_fixed(grad_image + o1, w1 * g, scale, mask & in1)
        common.atomic_add_fixed(grad_image + o2, w2 * g, scale, mask & in2)
        common.atomic_add_fixed(grad_image + o3, w3 * g, scale, mask & in3)
    d0 = dot0.to(tl.float64)
    d1 = dot1.to(tl.float64)
    d2 = dot2.to(tl.float64)
    d3 = dot3.to(tl.float64)
    grad_x = dx0 * d0 + dx1 * d1 + dx2 * d2 + dx3 * d3
    grad_y = dy0 * d0 + dy1 * d1 + dy2 * d2 + dy3 * d3
    # Pass 2: the chain rule to p, depth and the projection. x = p0 / (p2 + eps),
    # y = p1 / (p2 + eps). A clamped coordinate has grad 0 and may be infinite:
    # skip its term rather than form 0 * inf. A pixel of non-finite depth reads
    # nothing, but its 1 / (p2 + eps) and h = [d u, d v, d, 1] stand in as 0, so
    # that it adds exactly 0 (0 * inf would make the sample's gradient NaN).
    finite = mask & (depth - depth == 0.0)
    d = tl.where(finite, depth, 0.0)
    inv = tl.where(finite, inv_pz, 0.0)
    term_x = tl.where(grad_x != 0.0, grad_x * x, 0.0)
    term_y = tl.where(grad_y != 0.0, grad_y * y, 0.0)
    g0 = grad_x * inv
    g1 = grad_y * inv
    g2 = -(term_x + term_y) * inv
    grad_depth = g0 * r0 + g1 * r1 + g2 * r2
    # Through ACC: the interpreter turns some float64 -> bfloat16 casts into NaN.
    grad_depth = grad_depth.to(ACC).to(grad_depth_ptr.dtype.element_ty)
    tl.store(grad_depth_ptr + b * plane + n, grad_depth, mask=mask)
    h0 = d * u
    h1 = d * v
    out = partial_ptr + (b * num_blocks + block) * 12
    tl.store(out + 0, tl.sum(g0 * h0, axis=0))
    tl.store(out + 1, tl.sum(g0 * h1, axis=0))
    tl.store(out + 2, tl.sum(g0 * d, axis=0))
    tl.store(out + 3, tl.sum(g0, axis=0))
    tl.store(out + 4, tl.sum(g1 * h0, axis=0))
    tl.store(out + 5, tl.sum(g1 * h1, axis=0))
    tl.store(out + 6, tl.sum(g1 * d, axis=0))
    tl.store(out + 7, tl.sum(g1, axis=0))
    tl.store(out + 8, tl.sum(g2 * h0, axis=0))
    tl.store(out + 9, tl.sum(g2 * h1, axis=0))
    tl.store(out + 10, tl.sum(g2 * d, axis=0))
    tl.store(out + 11, tl.sum(g2, axis=0))


# --- launchers: the C++ ops' signatures and results --------------------------


def _check(source, depth, projection, padding) -> None:
    """The checks of the C++ op, with the Triton dtypes, on a device it runs on."""
    check_fake(source, depth, projection, padding, TRITON_DTYPES)
    common.check_device(OP, source=source, depth=depth, projection=projection)


def _grid(B: int, H: int, W: int) -> tuple[int, int]:
    # Blocks on axis 0 (up to 2^31 - 1 programs), the batch on axis 1.
    return (triton.cdiv(H * W, BLOCK_PIXELS), B)


def _nonempty(tensor: torch.Tensor) -> torch.Tensor:
    """A kernel argument for a tensor the kernel never reads when empty (C = 0)."""
    return tensor if tensor.numel() else torch.zeros(1, dtype=tensor.dtype, device=tensor.device)


def forward(source, depth, projection, padding):
    """backproject_warp_forward: (warped [B, C, H, W], valid [B, H, W] bool)."""
    _check(source, depth, projection, padding)
    B, C, H, W = source.shape
    warped = torch.empty_like(source, memory_format=torch.contiguous_format)
    valid = torch.empty((B, H, W), dtype=torch.bool, device=source.device)
    if valid.numel() == 0:
        return warped, valid
    source, depth, projection = source.contiguous(), depth.contiguous(), projection.contiguous()
    _forward_kernel[_grid(B, H, W)](
        _nonempty(source),
        depth,
        projection,
        _nonempty(warped),
        valid.view(torch.int8),
        C,
        H,
        W,
        BORDER=padding == "border",
        ACC=common.tl_dtype(common.accumulation_dtype(source.dtype)),
        BLOCK=BLOCK_PIXELS,
        num_warps=NUM_WARPS,
    )
    return warped, valid


def backward(grad_warped, source, depth, projection, padding):
    """backproject_warp_backward: (grad_source, grad_depth, grad_projection
    [B, 4, 4] float64, row 3 zero)."""
    check_backward_fake(grad_warped, source, depth, projection, padding, TRITON_DTYPES)
    common.check_device(
        OP, source=source, depth=depth, projection=projection, grad_warped=grad_warped
    )
    B, C, H, W = source.shape
    grad_depth = torch.empty((B, H, W), dtype=source.dtype, device=source.device)
    grad_projection = torch.zeros((B, 4, 4), dtype=torch.float64, device=source.device)
    if grad_depth.numel() == 0:
        return (
            torch.zeros_like(source, memory_format=torch.contiguous_format),
            grad_depth,
            grad_projection,
        )
    grad_warped, source = grad_warped.contiguous(), source.contiguous()
    depth, projection = depth.contiguous(), projection.contiguous()
    # Each grad_warped element reaches grad_source through weights summing to <= 1.
    scale = common.fixed_point_scale(grad_warped.abs().sum(dtype=torch.float64))
    accumulated = torch.zeros(source.shape, dtype=torch.int64, device=source.device)
    grid = _grid(B, H, W)
    partial = torch.empty((B, grid[0], 12), dtype=torch.float64, device=source.device)
    _backward_kernel[grid](
        _nonempty(grad_warped),
        _nonempty(source),
        depth,
        projection,
        scale,
        _nonempty(accumulated),
        grad_depth,
        partial,
        C,
        H,
        W,
        grid[0],
        BORDER=padding == "border",
        ACC=common.tl_dtype(common.accumulation_dtype(source.dtype)),
        BLOCK=BLOCK_PIXELS,
        num_warps=NUM_WARPS,
    )
    grad_source = common.from_fixed_point(accumulated, scale, source.dtype)
    grad_projection[:, :3, :] = partial.sum(dim=1).view(B, 3, 4)
    return grad_source, grad_depth, grad_projection


CUDA_KERNELS = {"backproject_warp_forward": forward, "backproject_warp_backward": backward}


def _aot_kernels() -> list[aot.AotKernel]:
    kernels = []
    for dtype, pointer in (("fp32", "*fp32"), ("bf16", "*bf16"), ("fp64", "*fp64")):
        acc = tl.float64 if dtype == "fp64" else tl.float32
        for border in (True, False):
            mode = "border" if border else "zeros"
            constexprs = {"BORDER": border, "ACC": acc, "BLOCK": BLOCK_PIXELS}
            forward_signature = {
                "source_ptr": pointer,
                "depth_ptr": pointer,
                "projection_ptr": "*fp64",
                "warped_ptr": pointer,
                "valid_ptr": "*i8",
                "C": "i32",
                "H": "i32",
                "W": "i32",
            }
            backward_signature = {
                "grad_warped_ptr": pointer,
                "source_ptr": pointer,
                "depth_ptr": pointer,
                "projection_ptr": "*fp64",
                "scale_ptr": "*fp64",
                "grad_source_ptr": "*i64",
                "grad_depth_ptr": pointer,
                "partial_ptr": "*fp64",
                "C": "i32",
                "H": "i32",
                "W": "i32",
                "num_blocks": "i32",
            }
            kernels.append(
                aot.AotKernel(
                    f"{OP}_forward_{dtype}_{mode}", _forward_kernel, forward_signature, constexprs
                )
            )
            kernels.append(
                aot.AotKernel(
                    f"{OP}_backward_{dtype}_{mode}",
                    _backward_kernel,
                    backward_signature,
                    constexprs,
                )
            )
    return kernels


AOT_KERNELS = _aot_kernels()
