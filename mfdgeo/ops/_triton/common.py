"""Helpers shared by the Triton kernels: launch checks, the accumulation
dtype, and the fixed-point scatter that makes every backward deterministic.

A backward that scatters (the cost volume's and the warp's gradient with
respect to the source image) adds many contributions into one element from
many programs. Float atomics would make the sum depend on their order.
Instead each contribution is scaled by a power of two and added as an int64
(integer addition is associative, so any order gives the same bits); the
power of two is chosen per call from a bound on the sum of all absolute
contributions, so no partial sum can overflow and each contribution keeps
about 62 - log2(bound / |contribution|) bits.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

FIXED_POINT_BITS = 62  # |sum| <= bound * 2^62 / 2^ceil(log2 bound) < 2^63


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def tl_dtype(dtype: torch.dtype):
    return {
        torch.float16: tl.float16,
        torch.bfloat16: tl.bfloat16,
        torch.float32: tl.float32,
        torch.float64: tl.float64,
    }[dtype]


def block_size(n: int, lo: int = 16, hi: int = 128) -> int:
    """A power of two covering ``n``, within [lo, hi]."""
    return max(lo, min(hi, triton.next_power_of_2(max(int(n), 1))))


def fixed_point_scale(bound: torch.Tensor) -> torch.Tensor:
    """[1] float64 scale 2^(62 - ceil(log2 bound)) for contributions whose
    absolute values sum to at most ``bound`` (a 0-dim tensor); 1 for a zero
    bound and 0 for a non-finite one (then :func:`from_fixed_point` gives NaN)."""
    bound = bound.to(torch.float64).reshape(1)
    exponent = FIXED_POINT_BITS - torch.ceil(torch.log2(bound.clamp(min=1e-300)))
    scale = torch.exp2(exponent.clamp(max=1000.0))
    scale = torch.where(bound > 0, scale, torch.ones_like(scale))
    return torch.where(torch.isfinite(bound), scale, torch.zeros_like(scale))


def from_fixed_point(accumulated: torch.Tensor, scale: torch.Tensor, dtype) -> torch.Tensor:
    """The float sums of :func:`atomic_add_fixed`'s int64 accumulators."""
    return (accumulated.to(torch.float64) / scale).to(dtype)


@triton.jit
def atomic_add_fixed(pointer, value, scale, mask):
    """Adds float ``value`` into int64 accumulators at ``pointer`` in fixed
    point (``scale`` from fixed_point_scale, loaded as a float64 scalar)."""
    tl.atomic_add(pointer, (value.to(tl.float64) * scale).to(tl.int64), mask=mask, sem="relaxed")


def check_device(op: str, **tensors: torch.Tensor) -> None:
    """Every tensor on the device of the first, which the kernels can run on."""
    from . import unsupported_reason

    (first_name, first), *rest = tensors.items()
    reason = unsupported_reason(first)
    if reason:
        raise ValueError(f"{op}: backend='triton' is not available: {reason}")
    for name, tensor in rest:
        if tensor.device != first.device:
            raise ValueError(
                f"{op}: argument '{name}' must be on the device of '{first_name}' "
                f"({first.device}), got {tensor.device}"
            )
