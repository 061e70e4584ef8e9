"""Triton kernels of photometric_error: alpha * mean_c ssim(target, reconstructed)
+ (1 - alpha) * mean_c |target - reconstructed| (csrc/photometric_error.h), on
the SSIM window math of :mod:`.ssim` (its jitted helpers, shared, not copied).

Kernels (tiles of BLOCK_H x BLOCK_W pixels, as in :mod:`.ssim`):

- ``photometric_forward_kernel``, grid (B, cdiv(H, BLOCK_H), cdiv(W, BLOCK_W)):
  a program computes the error of one tile of one batch element, looping
  over the C channels in order; each channel's SSIM loss is a gather of the
  reflected 3x3 neighbourhood (ssim.window_moments), weighted by alpha / C,
  plus (1 - alpha) / C times the channel's |target - reconstructed|.
- ``photometric_coefficients_kernel``, grid (B * C, tiles): ssim's coefficient
  maps (ssim.store_coefficients) of plane (b, c), with the incoming gradient
  alpha / C * grad_error[b] (the channel mean folded in).
- ``photometric_gradient_kernel``, grid (B * C, tiles): ssim's window-adjoint
  gather (ssim.gather_gradients) plus the L1 term's gradient
  +-(1 - alpha) / C * grad_error[b] (sign(target - reconstructed), 0 at 0).

Deterministic: every output element is written by one program from a fixed
sequence of operations (the forward sums the channels in order); no atomics.
The arithmetic follows the C++ kernels operation by operation, without FMA
contraction (ssim.LAUNCH_OPTIONS), so photometric_error(x, x) is exactly 0.
"""

from __future__ import annotations

import dataclasses

import torch
import triton
import triton.language as tl

from .._photometric_error import _check_alpha_fake, check_backward_fake
from . import TRITON_DTYPES, aot
from .common import accumulation_dtype, check_device, tl_dtype
from .ssim import (
    LAUNCH_OPTIONS,
    MAPS,
    check_pair,
    gather_gradients,
    grid,
    pixel_ssim,
    store_coefficients,
    tile,
    tiles,
    window_moments,
)

OP = "photometric_error"


@triton.jit
def photometric_forward_kernel(
    target_ptr,
    reconstructed_ptr,
    weights_ptr,
    error_ptr,
    C,
    H,
    W,
    ACC: tl.constexpr,
    BLOCK_H: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    b, rows, cols, mask, error_base, offsets = tile(H, W, BLOCK_H, BLOCK_W)
    w_ssim = tl.load(weights_ptr)
    w_l1 = tl.load(weights_ptr + 1)
    error = tl.zeros([BLOCK_H, BLOCK_W], ACC)
    for c in range(C):
        base = (b * C + c) * H * W
        t_ptr = target_ptr + base
        r_ptr = reconstructed_ptr + base
        mx, my, exx, eyy, exy = window_moments(t_ptr, r_ptr, rows, cols, H, W, mask, ACC)
        loss, _, _, _, _, _, _, _ = pixel_ssim(mx, my, exx, eyy, exy)
        t = tl.load(t_ptr + offsets, mask=mask, other=0.0).to(ACC)
        r = tl.load(r_ptr + offsets, mask=mask, other=0.0).to(ACC)
        error += w_ssim * loss + w_l1 * tl.abs(t - r)
    tl.store(error_ptr + error_base + offsets, error.to(error_ptr.dtype.element_ty), mask=mask)


@triton.jit
def _grad_error(grad_ptr, plane, C, H, W, offsets, mask, ACC: tl.constexpr):
    """grad_error [B, 1, H, W] at the pixels of plane (b, c): the incoming
    gradient of every channel of item b (the SSIM term's weighted by alpha / C
    by the caller)."""
    return tl.load(grad_ptr + (plane // C) * H * W + offsets, mask=mask, other=0.0).to(ACC)


@triton.jit
def photometric_coefficients_kernel(
    grad_ptr,
    target_ptr,
    reconstructed_ptr,
    weights_ptr,
    maps_ptr,
    map_stride,
    C,
    H,
    W,
    ACC: tl.constexpr,
    BLOCK_H: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    plane, rows, cols, mask, base, offsets = tile(H, W, BLOCK_H, BLOCK_W)
    g = tl.load(weights_ptr) * _grad_error(grad_ptr, plane, C, H, W, offsets, mask, ACC)
    store_coefficients(
        target_ptr + base,
        reconstructed_ptr + base,
        maps_ptr + base,
        tl.cast(map_stride, tl.int64),
        g,
        rows,
        cols,
        H,
        W,
        mask,
        ACC,
    )


@triton.jit
def photometric_gradient_kernel(
    grad_ptr,
    target_ptr,
    reconstructed_ptr,
    weights_ptr,
    maps_ptr,
    grad_target_ptr,
    grad_reconstructed_ptr,
    map_stride,
    C,
    H,
    W,
    ACC: tl.constexpr,
    BLOCK_H: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    plane, rows, cols, mask, base, offsets = tile(H, W, BLOCK_H, BLOCK_W)
    g = _grad_error(grad_ptr, plane, C, H, W, offsets, mask, ACC)
    w_l1 = tl.load(weights_ptr + 1)
    t_ptr = target_ptr + base
    r_ptr = reconstructed_ptr + base
    diff = tl.load(t_ptr + offsets, mask=mask, other=0.0).to(ACC) - tl.load(
        r_ptr + offsets, mask=mask, other=0.0
    ).to(ACC)
    # d|d|/dd = sign(d), 0 at 0 (csrc/photometric_error.cpp)
    l1 = tl.where(diff > 0, w_l1 * g, tl.where(diff < 0, -w_l1 * g, 0.0))
    grad_t, grad_r = gather_gradients(
        t_ptr, r_ptr, maps_ptr + base, tl.cast(map_stride, tl.int64), rows, cols, H, W, mask, ACC
    )
    out = grad_target_ptr + base + offsets
    tl.store(out, (l1 + grad_t).to(grad_target_ptr.dtype.element_ty), mask=mask)
    out = grad_reconstructed_ptr + base + offsets
    tl.store(out, (-l1 + grad_r).to(grad_reconstructed_ptr.dtype.element_ty), mask=mask)


# --- launchers ---------------------------------------------------------------------


def _weights(alpha: float, C: int, dtype: torch.dtype, device) -> torch.Tensor:
    """[alpha / C, (1 - alpha) / C], computed in double and rounded to the
    accumulation dtype, as the C++ kernels' w_ssim, w_l1. Filled on the
    device (no host-to-device copy, which would synchronise)."""
    weights = torch.empty(2, dtype=dtype, device=device)
    weights[0] = alpha / C
    weights[1] = (1.0 - alpha) / C
    return weights


def _check(target, reconstructed, alpha) -> None:
    check_pair(OP, "target", target, "reconstructed", reconstructed)
    _check_alpha_fake(alpha)


def _check_channels(target) -> None:
    if target.shape[1] < 1:
        raise ValueError(
            f"{OP}: argument 'target' must have at least one channel, got shape "
            f"{list(target.shape)}"
        )


def forward(target: torch.Tensor, reconstructed: torch.Tensor, alpha: float) -> torch.Tensor:
    _check(target, reconstructed, alpha)
    B, C, H, W = target.shape
    error = torch.empty((B, 1, H, W), dtype=target.dtype, device=target.device)
    if error.numel() == 0:
        return error
    _check_channels(target)
    acc = accumulation_dtype(target.dtype)
    blocks = tiles(H, W)
    photometric_forward_kernel[grid(B, H, W, blocks)](
        target.contiguous(),
        reconstructed.contiguous(),
        _weights(alpha, C, acc, target.device),
        error,
        C,
        H,
        W,
        ACC=tl_dtype(acc),
        BLOCK_H=blocks[0],
        BLOCK_W=blocks[1],
        **LAUNCH_OPTIONS,
    )
    return error


def backward(grad_error, target, reconstructed, alpha):
    check_backward_fake(grad_error, target, reconstructed, alpha, TRITON_DTYPES)
    check_device(OP, target=target, reconstructed=reconstructed, grad_error=grad_error)
    B, C, H, W = target.shape
    grad_target = torch.zeros(target.shape, dtype=target.dtype, device=target.device)
    grad_reconstructed = torch.zeros(target.shape, dtype=target.dtype, device=target.device)
    if grad_target.numel() == 0:
        return grad_target, grad_reconstructed
    target, reconstructed = target.contiguous(), reconstructed.contiguous()
    grad_error = grad_error.contiguous()
    acc = accumulation_dtype(target.dtype)
    weights = _weights(alpha, C, acc, target.device)
    maps = torch.empty((MAPS, B * C, H, W), dtype=acc, device=target.device)
    blocks = tiles(H, W)
    shape = grid(B * C, H, W, blocks)
    constexprs = {"ACC": tl_dtype(acc), "BLOCK_H": blocks[0], "BLOCK_W": blocks[1]}
    photometric_coefficients_kernel[shape](
        grad_error, target, reconstructed, weights, maps, maps[0].numel(), C, H, W,
        **constexprs, **LAUNCH_OPTIONS,
    )  # fmt: skip
    photometric_gradient_kernel[shape](
        grad_error, target, reconstructed, weights, maps, grad_target, grad_reconstructed,
        maps[0].numel(), C, H, W, **constexprs, **LAUNCH_OPTIONS,
    )  # fmt: skip
    return grad_target, grad_reconstructed


CUDA_KERNELS = {"photometric_error_forward": forward, "photometric_error_backward": backward}


def _aot_kernels() -> list[aot.AotKernel]:
    kernels = []
    for name, image, acc, acc_ptr in (
        ("fp32", "*fp32", tl.float32, "*fp32"),
        ("bf16", "*bf16", tl.float32, "*fp32"),
        ("fp64", "*fp64", tl.float64, "*fp64"),
    ):
        constexprs = {"ACC": acc, "BLOCK_H": 8, "BLOCK_W": 64}
        ints = {"C": "i32", "H": "i32", "W": "i32"}
        kernels += [
            aot.AotKernel(
                f"photometric_forward_{name}",
                photometric_forward_kernel,
                {
                    "target_ptr": image,
                    "reconstructed_ptr": image,
                    "weights_ptr": acc_ptr,
                    "error_ptr": image,
                    **ints,
                },
                constexprs,
            ),
            aot.AotKernel(
                f"photometric_coefficients_{name}",
                photometric_coefficients_kernel,
                {
                    "grad_ptr": image,
                    "target_ptr": image,
                    "reconstructed_ptr": image,
                    "weights_ptr": acc_ptr,
                    "maps_ptr": acc_ptr,
                    "map_stride": "i64",
                    **ints,
                },
                constexprs,
            ),
            aot.AotKernel(
                f"photometric_gradient_{name}",
                photometric_gradient_kernel,
                {
                    "grad_ptr": image,
                    "target_ptr": image,
                    "reconstructed_ptr": image,
                    "weights_ptr": acc_ptr,
                    "maps_ptr": acc_ptr,
                    "grad_target_ptr": image,
                    "grad_reconstructed_ptr": image,
                    "map_stride": "i64",
                    **ints,
                },
                constexprs,
            ),
        ]
    return kernels


# Compiled as launched: without fused multiply-adds.
AOT_KERNELS = [dataclasses.replace(k, options=LAUNCH_OPTIONS) for k in _aot_kernels()]
