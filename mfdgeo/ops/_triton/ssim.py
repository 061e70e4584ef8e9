"""Triton kernels of ssim: Monodepth2's SSIM loss map clamp((1 - SSIM) / 2, 0, 1)
with 3x3 means over a reflection-padded image (csrc/ssim.h, csrc/ssim_window.h).

Kernels (every grid is (planes, cdiv(H, BLOCK_H), cdiv(W, BLOCK_W)), a plane
being one (b, c) image of the contiguous [B, C, H, W] inputs):

- ``ssim_forward_kernel``: a program computes the loss of one BLOCK_H x
  BLOCK_W tile of one plane, gathering each pixel's reflected 3x3
  neighbourhood of x and y and its five moments E[x], E[y], E[x^2], E[y^2],
  E[xy].
- ``ssim_coefficients_kernel``: the same gather; a program stores, for its
  tile, the derivatives of grad_loss * loss with respect to the moments
  (four maps, E[x^2]'s and E[y^2]'s are equal, already times the means' 1/9;
  zero where the clamp cuts the gradient) into a [4, planes, H, W] buffer in
  the accumulation dtype.
- ``ssim_gradient_kernel``: a program gathers, for every pixel q of its tile,
  the coefficients of the window centres p whose reflected window holds q
  (with the reflection's multiplicities: the adjoint of the reflected 3-tap
  filter, columns then rows) and applies the chain rule of the moments'
  products, giving grad_x and grad_y.

Deterministic: every output element is written by one program, from a fixed
sequence of operations; there are no atomics. The arithmetic follows the C++
kernels operation by operation (the same sums in the same order; IEEE
division, ``div_rn`` in float32, whose ``/`` is div.full.f32 on the GPU; the
kernels launched with ``enable_fp_fusion=False``, so that the GPU compiler
contracts no multiply-add into an FMA, as the C++ build's -ffp-contract=off).
So ssim(x, x) is exactly 0 (x == y makes the numerator's products the
denominator's) and ssim(x, y) == ssim(y, x) exactly, on the GPU as in the
interpreter, and in the interpreter the results are the C++ kernels' bits.

The jitted helpers (window_moments, pixel_ssim, store_coefficients,
gather_gradients) are shared with photometric_error's kernels.
"""

from __future__ import annotations

import dataclasses

import torch
import triton
import triton.language as tl

from .._ssim import check_fake_pair
from . import TRITON_DTYPES, aot
from .common import accumulation_dtype, block_size, check_device, tl_dtype

OP = "ssim"
SSIM_C1: tl.constexpr = tl.constexpr(0.01 * 0.01)  # as csrc/ssim_window.h: kC1 = 0.01 * 0.01
SSIM_C2: tl.constexpr = tl.constexpr(0.03 * 0.03)
MAPS = 4  # coefficient maps: E[x], E[y], E[x^2] (= E[y^2]'s), E[xy]
# Launch options of every kernel: no FMA contraction (see the docstring).
LAUNCH_OPTIONS = {"enable_fp_fusion": False}


# --- jitted helpers ---------------------------------------------------------------


@triton.jit
def divide(a, b):
    """IEEE division (round to nearest), as the C++ kernels': Triton's float32
    ``/`` on the GPU is an approximation (div.full.f32)."""
    if a.dtype == tl.float64:
        quotient = a / b
    else:
        quotient = tl.div_rn(a, b)
    return quotient


@triton.jit
def ninth(ACC: tl.constexpr):
    """T(1) / T(9), the mean's weight."""
    return divide(tl.full([1, 1], 1.0, ACC), tl.full([1, 1], 9.0, ACC))


@triton.jit
def reflect(i, n):
    """Reflection padding's index: -1 -> 1, n -> n - 2 (n >= 2)."""
    i = tl.where(i < 0, -i, i)
    return tl.where(i >= n, 2 * (n - 1) - i, i)


@triton.jit
def _row_sums(x_ptr, y_ptr, row_offset, left, cols, right, edge, mask, ACC: tl.constexpr):
    """The reflected 3-tap row sums of x, y, x^2, y^2, xy at one row
    (csrc/ssim_window.h reflected_sum3: at the two edges, where both taps
    are the same pixel, centre + 2 * neighbour)."""
    xl = tl.load(x_ptr + row_offset + left, mask=mask, other=0.0).to(ACC)
    xc = tl.load(x_ptr + row_offset + cols, mask=mask, other=0.0).to(ACC)
    xr = tl.load(x_ptr + row_offset + right, mask=mask, other=0.0).to(ACC)
    yl = tl.load(y_ptr + row_offset + left, mask=mask, other=0.0).to(ACC)
    yc = tl.load(y_ptr + row_offset + cols, mask=mask, other=0.0).to(ACC)
    yr = tl.load(y_ptr + row_offset + right, mask=mask, other=0.0).to(ACC)
    sx = tl.where(edge, xc + 2 * xl, xl + xc + xr)
    sy = tl.where(edge, yc + 2 * yl, yl + yc + yr)
    sxx = tl.where(edge, xc * xc + 2 * (xl * xl), xl * xl + xc * xc + xr * xr)
    syy = tl.where(edge, yc * yc + 2 * (yl * yl), yl * yl + yc * yc + yr * yr)
    sxy = tl.where(edge, xc * yc + 2 * (xl * yl), xl * yl + xc * yc + xr * yr)
    return sx, sy, sxx, syy, sxy


@triton.jit
def window_moments(x_ptr, y_ptr, rows, cols, H, W, mask, ACC: tl.constexpr):
    """E[x], E[y], E[x^2], E[y^2], E[xy] over the reflected 3x3 window of
    each pixel (rows [BH, 1], cols [1, BW] of the plane at x_ptr, y_ptr):
    the row sums of rows reflect(v - 1), v, reflect(v + 1), summed in that
    order, times 1/9 (csrc/ssim_window.h window_means)."""
    left = reflect(cols - 1, W)
    right = reflect(cols + 1, W)
    edge = (cols == 0) | (cols == W - 1)
    up = reflect(rows - 1, H).to(tl.int64) * W
    mid = rows.to(tl.int64) * W
    down = reflect(rows + 1, H).to(tl.int64) * W
    ax, ay, axx, ayy, axy = _row_sums(x_ptr, y_ptr, up, left, cols, right, edge, mask, ACC)
    bx, by, bxx, byy, bxy = _row_sums(x_ptr, y_ptr, mid, left, cols, right, edge, mask, ACC)
    cx, cy, cxx, cyy, cxy = _row_sums(x_ptr, y_ptr, down, left, cols, right, edge, mask, ACC)
    weight = ninth(ACC)
    mx = (ax + bx + cx) * weight
    my = (ay + by + cy) * weight
    exx = (axx + bxx + cxx) * weight
    eyy = (ayy + byy + cyy) * weight
    exy = (axy + bxy + cxy) * weight
    return mx, my, exx, eyy, exy


@triton.jit
def pixel_ssim(mx, my, exx, eyy, exy):
    """csrc/ssim_window.h PixelSsim: (loss, passes_gradient, numerator,
    denominator, a1, a2, b1, b2). Symmetric in (x, y) operation by
    operation, and with x == y the numerator's products are the
    denominator's, so SSIM is exactly 1 there."""
    sx = exx - mx * mx
    sy = eyy - my * my
    sxy = exy - mx * my
    a1 = 2 * mx * my + SSIM_C1
    a2 = 2 * sxy + SSIM_C2
    b1 = mx * mx + my * my + SSIM_C1
    b2 = sx + sy + SSIM_C2
    numerator = a1 * a2
    denominator = b1 * b2
    raw = (1 - divide(numerator, denominator)) * 0.5
    passes = (raw >= 0) & (raw <= 1)  # torch.clamp's gradient passes at the bounds
    # where, not minimum/maximum: NaN propagates, as in std::min/std::max and torch.clamp
    loss = tl.where(raw < 0, 0.0, tl.where(raw > 1, 1.0, raw))
    return loss, passes, numerator, denominator, a1, a2, b1, b2


@triton.jit
def store_coefficients(
    x_ptr, y_ptr, maps_ptr, map_stride, g, rows, cols, H, W, mask, ACC: tl.constexpr
):
    """Stores d(g * loss) / d(moment) * 1/9 at each pixel of the tile
    (csrc/ssim_window.h backward_plane's maps) into the four maps at
    maps_ptr + k * map_stride; g is the loss's incoming gradient (ACC)."""
    mx, my, exx, eyy, exy = window_moments(x_ptr, y_ptr, rows, cols, H, W, mask, ACC)
    _, passes, numerator, denominator, a1, a2, b1, b2 = pixel_ssim(mx, my, exx, eyy, exy)
    g_ssim = tl.where(passes, -g * 0.5, 0.0)  # d loss / d SSIM
    g_num = divide(g_ssim, denominator)
    g_den = divide(-g_ssim * numerator, denominator * denominator)
    weight = ninth(ACC)
    # N = a1 a2: dN/dmx = 2 my (a2 - a1), dN/dE[xy] = 2 a1.
    # D = b1 b2: dD/dmx = 2 mx (b2 - b1), dD/dE[x^2] = dD/dE[y^2] = b1.
    d_mx = (g_num * 2 * my * (a2 - a1) + g_den * 2 * mx * (b2 - b1)) * weight
    d_my = (g_num * 2 * mx * (a2 - a1) + g_den * 2 * my * (b2 - b1)) * weight
    d_sq = g_den * b1 * weight
    d_xy = g_num * 2 * a1 * weight
    offsets = rows.to(tl.int64) * W + cols
    tl.store(maps_ptr + offsets, d_mx, mask=mask)
    tl.store(maps_ptr + map_stride + offsets, d_my, mask=mask)
    tl.store(maps_ptr + 2 * map_stride + offsets, d_sq, mask=mask)
    tl.store(maps_ptr + 3 * map_stride + offsets, d_xy, mask=mask)


@triton.jit
def _column_adjoint(pointers, W, masks, row_flags):
    """The adjoint of the reflected 3-tap column sum at ``pointers`` (one
    column's pixels of the tile): here + above + below, then row 0's reflected
    tap (row 1 gets it again) and row H-1's (row H-2 gets it again), in
    csrc/ssim_window.h's order. ``masks``: (here, above, below) loadable."""
    has_up, has_down, row_1, row_second_last = row_flags
    here = tl.load(pointers, mask=masks[0], other=0.0)
    above = tl.load(pointers - W, mask=masks[1], other=0.0)
    below = tl.load(pointers + W, mask=masks[2], other=0.0)
    out = tl.where(has_up, here + above, here)
    out = tl.where(has_down, out + below, out)
    out = tl.where(row_1, out + above, out)
    return tl.where(row_second_last, out + below, out)


@triton.jit
def _window_adjoint(pointers, W, masks, row_flags, col_flags):
    """sum_p [q is a tap of p's reflected window] map[p] at each pixel q of
    the tile (``pointers`` into the map): the column adjoint at columns q-1,
    q, q+1, then the row adjoint (csrc/ssim_window.h reflected_sum3_adjoint:
    zero-padded taps, then column 0's and column W-1's reflected taps folded
    back)."""
    has_left, has_right, col_1, col_second_last = col_flags
    before = _column_adjoint(pointers - 1, W, masks[0], row_flags)
    here = _column_adjoint(pointers, W, masks[1], row_flags)
    after = _column_adjoint(pointers + 1, W, masks[2], row_flags)
    out = here + tl.where(has_left, before, 0.0) + tl.where(has_right, after, 0.0)
    out = tl.where(col_1, out + before, out)
    return tl.where(col_second_last, out + after, out)


@triton.jit
def gather_gradients(x_ptr, y_ptr, maps_ptr, map_stride, rows, cols, H, W, mask, ACC: tl.constexpr):
    """d/dx and d/dy of sum_p g[p] loss[p] at each pixel of the tile, from
    the coefficient maps: the window adjoint of each map, then
    d E[x] / dx = 1, d E[x^2] / dx = 2 x, d E[xy] / dx = y (times the
    maps' 1/9, already in them)."""
    has_up = rows > 0
    has_down = rows + 1 < H
    row_flags = (has_up, has_down, rows == 1, rows == H - 2)
    has_left = cols > 0
    has_right = cols + 1 < W
    col_flags = (has_left, has_right, cols == 1, cols == W - 2)
    # which of the 3 x 3 zero-padded neighbours exist: per column, (here, above, below)
    left = mask & has_left
    right = mask & has_right
    masks = (
        (left, left & has_up, left & has_down),
        (mask, mask & has_up, mask & has_down),
        (right, right & has_up, right & has_down),
    )
    offsets = rows.to(tl.int64) * W + cols
    pointers = maps_ptr + offsets
    d_mx = _window_adjoint(pointers, W, masks, row_flags, col_flags)
    d_my = _window_adjoint(pointers + map_stride, W, masks, row_flags, col_flags)
    d_sq = _window_adjoint(pointers + 2 * map_stride, W, masks, row_flags, col_flags)
    d_xy = _window_adjoint(pointers + 3 * map_stride, W, masks, row_flags, col_flags)
    x = tl.load(x_ptr + offsets, mask=mask, other=0.0).to(ACC)
    y = tl.load(y_ptr + offsets, mask=mask, other=0.0).to(ACC)
    grad_x = d_mx + 2 * x * d_sq + y * d_xy
    grad_y = d_my + 2 * y * d_sq + x * d_xy
    return grad_x, grad_y


@triton.jit
def tile(H, W, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr):
    """This program's tile: rows [BLOCK_H, 1], cols [1, BLOCK_W], mask, the
    int64 offset of its plane (grid axis 0) in a [planes, H, W] tensor and
    the tile's int64 offsets within a plane."""
    plane = tl.program_id(0).to(tl.int64)
    rows = tl.program_id(1) * BLOCK_H + tl.arange(0, BLOCK_H)[:, None]
    cols = tl.program_id(2) * BLOCK_W + tl.arange(0, BLOCK_W)[None, :]
    mask = (rows < H) & (cols < W)
    return plane, rows, cols, mask, plane * H * W, rows.to(tl.int64) * W + cols


# --- kernels -----------------------------------------------------------------------


@triton.jit
def ssim_forward_kernel(
    x_ptr,
    y_ptr,
    loss_ptr,
    H,
    W,
    ACC: tl.constexpr,
    BLOCK_H: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    _, rows, cols, mask, base, offsets = tile(H, W, BLOCK_H, BLOCK_W)
    mx, my, exx, eyy, exy = window_moments(x_ptr + base, y_ptr + base, rows, cols, H, W, mask, ACC)
    loss, _, _, _, _, _, _, _ = pixel_ssim(mx, my, exx, eyy, exy)
    tl.store(loss_ptr + base + offsets, loss.to(loss_ptr.dtype.element_ty), mask=mask)


@triton.jit
def ssim_coefficients_kernel(
    grad_ptr,
    x_ptr,
    y_ptr,
    maps_ptr,
    map_stride,
    H,
    W,
    ACC: tl.constexpr,
    BLOCK_H: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    _, rows, cols, mask, base, offsets = tile(H, W, BLOCK_H, BLOCK_W)
    g = tl.load(grad_ptr + base + offsets, mask=mask, other=0.0).to(ACC)
    # tl.cast, not .to(): Triton passes an integer argument of 1 as a constant.
    map_stride = tl.cast(map_stride, tl.int64)  # planes * H * W, the maps' stride
    store_coefficients(
        x_ptr + base, y_ptr + base, maps_ptr + base, map_stride, g, rows, cols, H, W, mask, ACC
    )


@triton.jit
def ssim_gradient_kernel(
    x_ptr,
    y_ptr,
    maps_ptr,
    grad_x_ptr,
    grad_y_ptr,
    map_stride,
    H,
    W,
    ACC: tl.constexpr,
    BLOCK_H: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    _, rows, cols, mask, base, offsets = tile(H, W, BLOCK_H, BLOCK_W)
    map_stride = tl.cast(map_stride, tl.int64)  # planes * H * W, the maps' stride
    grad_x, grad_y = gather_gradients(
        x_ptr + base, y_ptr + base, maps_ptr + base, map_stride, rows, cols, H, W, mask, ACC
    )
    out = base + offsets
    tl.store(grad_x_ptr + out, grad_x.to(grad_x_ptr.dtype.element_ty), mask=mask)
    tl.store(grad_y_ptr + out, grad_y.to(grad_y_ptr.dtype.element_ty), mask=mask)


# --- launchers ---------------------------------------------------------------------


def tiles(H: int, W: int) -> tuple[int, int]:
    """(BLOCK_H, BLOCK_W): up to 64 columns, up to 512 pixels a program."""
    block_w = block_size(W, 16, 64)
    return block_size(H, 1, 512 // block_w), block_w


def grid(planes: int, H: int, W: int, blocks: tuple[int, int]) -> tuple[int, int, int]:
    return (planes, triton.cdiv(H, blocks[0]), triton.cdiv(W, blocks[1]))


def check_pair(op: str, x_name: str, x, y_name: str, y) -> None:
    """csrc/checks.h check_image_pair for the Triton kernels' dtypes."""
    check_fake_pair(op, x_name, x, y_name, y, TRITON_DTYPES)
    check_device(op, **{x_name: x, y_name: y})


def forward(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    check_pair(OP, "x", x, "y", y)
    loss = torch.empty(x.shape, dtype=x.dtype, device=x.device)
    if loss.numel() == 0:
        return loss
    B, C, H, W = x.shape
    blocks = tiles(H, W)
    ssim_forward_kernel[grid(B * C, H, W, blocks)](
        x.contiguous(),
        y.contiguous(),
        loss,
        H,
        W,
        ACC=tl_dtype(accumulation_dtype(x.dtype)),
        BLOCK_H=blocks[0],
        BLOCK_W=blocks[1],
        **LAUNCH_OPTIONS,
    )
    return loss


def backward(grad_loss: torch.Tensor, x: torch.Tensor, y: torch.Tensor):
    check_pair(OP, "x", x, "y", y)
    check_pair(OP, "x", x, "grad_loss", grad_loss)
    grad_x = torch.zeros(x.shape, dtype=x.dtype, device=x.device)
    grad_y = torch.zeros(x.shape, dtype=x.dtype, device=x.device)
    if grad_x.numel() == 0:
        return grad_x, grad_y
    B, C, H, W = x.shape
    x, y = x.contiguous(), y.contiguous()
    acc = accumulation_dtype(x.dtype)
    maps = torch.empty((MAPS, B * C, H, W), dtype=acc, device=x.device)
    blocks = tiles(H, W)
    shape = grid(B * C, H, W, blocks)
    constexprs = {"ACC": tl_dtype(acc), "BLOCK_H": blocks[0], "BLOCK_W": blocks[1]}
    ssim_coefficients_kernel[shape](
        grad_loss.contiguous(), x, y, maps, maps[0].numel(), H, W, **constexprs, **LAUNCH_OPTIONS
    )
    ssim_gradient_kernel[shape](
        x, y, maps, grad_x, grad_y, maps[0].numel(), H, W, **constexprs, **LAUNCH_OPTIONS
    )
    return grad_x, grad_y


CUDA_KERNELS = {"ssim_forward": forward, "ssim_backward": backward}


def _aot_kernels() -> list[aot.AotKernel]:
    kernels = []
    for name, dtype, acc in (("fp32", "*fp32", tl.float32), ("bf16", "*bf16", tl.float32)):
        acc_ptr = "*fp32"
        blocks = (8, 64)  # a full-size image's tile (a tiny one's is the same code)
        constexprs = {"ACC": acc, "BLOCK_H": blocks[0], "BLOCK_W": blocks[1]}
        tag = f"{name}_{blocks[0]}x{blocks[1]}"
        kernels += [
            aot.AotKernel(
                f"ssim_forward_{tag}",
                ssim_forward_kernel,
                {"x_ptr": dtype, "y_ptr": dtype, "loss_ptr": dtype, "H": "i32", "W": "i32"},
                constexprs,
            ),
            aot.AotKernel(
                f"ssim_coefficients_{tag}",
                ssim_coefficients_kernel,
                {
                    "grad_ptr": dtype,
                    "x_ptr": dtype,
                    "y_ptr": dtype,
                    "maps_ptr": acc_ptr,
                    "map_stride": "i32",
                    "H": "i32",
                    "W": "i32",
                },
                constexprs,
            ),
            aot.AotKernel(
                f"ssim_gradient_{tag}",
                ssim_gradient_kernel,
                {
                    "x_ptr": dtype,
                    "y_ptr": dtype,
                    "maps_ptr": acc_ptr,
                    "grad_x_ptr": dtype,
                    "grad_y_ptr": dtype,
                    "map_stride": "i32",
                    "H": "i32",
                    "W": "i32",
                },
                constexprs,
            ),
        ]
    constexprs = {"ACC": tl.float64, "BLOCK_H": 8, "BLOCK_W": 64}
    kernels.append(
        aot.AotKernel(
            "ssim_gradient_fp64_8x64",
            ssim_gradient_kernel,
            {
                "x_ptr": "*fp64",
                "y_ptr": "*fp64",
                "maps_ptr": "*fp64",
                "grad_x_ptr": "*fp64",
                "grad_y_ptr": "*fp64",
                "map_stride": "i32",
                "H": "i32",
                "W": "i32",
            },
            constexprs,
        )
    )
    return kernels


# Compiled as launched: without fused multiply-adds.
AOT_KERNELS = [dataclasses.replace(k, options=LAUNCH_OPTIONS) for k in _aot_kernels()]
