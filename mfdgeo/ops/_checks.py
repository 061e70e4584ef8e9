"""Argument checks of every op: a leaf that the op modules and the references
import, never the reverse.

Every failure is a ``ValueError`` that names the op, the argument, the
expected shape and the shape it got. The ``*_args`` functions check one op's
arguments and return them in full form; the op modules call them once, and
their fallback to the reference runs on what they return.
Data-dependent checks (values, not shapes) are skipped while torch.compile
traces and for meta tensors, which have no values.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch

KERNEL_DTYPES = (torch.float32, torch.float64)
# The kernels index with int64 sums of sizes and the border: bound it well inside.
MAX_BORDER = 2**31 - 1

# Bounds on the geometry. The kernels project in float64, the reference (and
# the chunked cost volume) in the features' dtype, float32 for float32
# features: past float32's range the two disagree on which matches are valid
# (a depth of 1e38, or a float64 1e300 cast to float32, is inf in the
# reference and a point near the vanishing point in the kernel; so is a
# translation of 1e38 once K_source multiplies it; a float64 focal length of
# 1e39 is inf in float32, one of 1e-40 has an inf inverse there). Each bound is
# orders of magnitude outside any camera or scene (depths of 0.1 .. 100 m,
# focal lengths of 1 .. 1e4 px, translations of metres) and keeps every term
# of a pinhole projection (K^-1 entries <= 1e12, points <= 1e18,
# K_source X' <= 1e31) inside float32's range.
MAX_DEPTH = 1e6  # depth_bins and backproject_warp's finite depths, in magnitude
MAX_ENTRY = 1e6  # every entry of K, K_source and T, in magnitude
MIN_FOCAL = 1e-6  # K[0, 0] and K[1, 1] of K and K_source, in magnitude


def shape_str(shape: Sequence[int | str]) -> str:
    return "[" + ", ".join(str(s) for s in shape) + "]"


def fail_shape(op: str, name: str, expected: str, tensor: torch.Tensor) -> None:
    raise ValueError(
        f"{op}: argument '{name}' must have shape {expected}, got {shape_str(tensor.shape)}"
    )


def has_values(tensor: torch.Tensor) -> bool:
    """Whether data-dependent checks can and should look at ``tensor``."""
    return not torch.compiler.is_compiling() and tensor.device.type != "meta"


def require_tensor(op: str, name: str, value) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise ValueError(
            f"{op}: argument '{name}' must be a torch.Tensor, got {type(value).__name__}"
        )
    if value.layout != torch.strided:
        raise ValueError(
            f"{op}: argument '{name}' must be a dense (strided) tensor, got layout {value.layout}"
        )
    if not value.is_floating_point():
        raise ValueError(
            f"{op}: argument '{name}' must be a floating-point tensor, got {value.dtype}"
        )
    return value


def require_like(op: str, name: str, value: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    """`value` must share dtype and device with `ref` (the features)."""
    if value.dtype != ref.dtype:
        raise ValueError(
            f"{op}: argument '{name}' must have the dtype of '{ref_name}' ({ref.dtype}), "
            f"got {value.dtype}"
        )
    require_device(op, name, value, ref_name, ref)


def require_device(
    op: str, name: str, value: torch.Tensor, ref_name: str, ref: torch.Tensor
) -> None:
    if value.device != ref.device:
        raise ValueError(
            f"{op}: argument '{name}' must be on the device of '{ref_name}' ({ref.device}), "
            f"got {value.device}"
        )


def first_bad(values: torch.Tensor, good: torch.Tensor) -> tuple[int, float]:
    """(batch index, value) of the first False of `good` [B, ...]."""
    position = (~good).flatten(1).any(dim=1).nonzero()[0, 0]
    return int(position), values[position][~good[position]][0].item()


def require_finite_matrices(op: str, name: str, matrices: torch.Tensor) -> None:
    """[B, ...] matrices without NaN or inf, with entries of magnitude at most
    MAX_ENTRY: a non-finite K or T would give an empty volume or an
    all-invalid warp that looks like a legitimate answer, and a huge one
    overflows float32 in the reference only."""
    if not has_values(matrices) or matrices.numel() == 0:
        return
    matrices = matrices.detach()
    finite = torch.isfinite(matrices)
    if not bool(finite.all()):
        index, _ = first_bad(matrices, finite)
        raise ValueError(
            f"{op}: argument '{name}' must be finite, got NaN or inf at batch index {index}"
        )
    bounded = matrices.abs() <= MAX_ENTRY
    if not bool(bounded.all()):
        index, bad = first_bad(matrices, bounded)
        raise ValueError(
            f"{op}: argument '{name}' must have entries in [-{MAX_ENTRY:g}, {MAX_ENTRY:g}], "
            f"got {bad:g} at batch index {index}"
        )


def require_camera(op: str, name: str, K: torch.Tensor) -> None:
    """[B, ..., 3, 3] intrinsics: finite, bounded (require_finite_matrices) and
    with focal lengths of magnitude at least MIN_FOCAL: a tiny one makes K^-1
    huge (1e30 for 1e-30), and projecting then cancels terms of that size
    down to pixel coordinates, which the kernels' folded float64 matrix and
    the reference's float32 steps round to different answers."""
    require_finite_matrices(op, name, K)
    if not has_values(K) or K.numel() == 0:
        return
    focal = K.detach().diagonal(dim1=-2, dim2=-1)[..., :2]
    large = focal.abs() >= MIN_FOCAL
    if not bool(large.all()):
        index, bad = first_bad(focal, large)
        raise ValueError(
            f"{op}: argument '{name}' must have focal lengths {name}[0, 0] and {name}[1, 1] "
            f"of magnitude >= {MIN_FOCAL:g}, got {bad:g} at batch index {index}"
        )


def intrinsics(op: str, name: str, K, batch: int, ref: torch.Tensor) -> torch.Tensor:
    """[B, 3, 3] from a 3x3 or 4x4 matrix, batched ([B, ...]) or shared by the batch."""
    K = require_tensor(op, name, K)
    require_device(op, name, K, "target", ref)
    if K.dim() == 2 and K.shape[0] == K.shape[1] and K.shape[0] in (3, 4):
        K = K.expand(batch, *K.shape)
    if K.dim() != 3 or K.shape[0] != batch or K.shape[1] != K.shape[2] or K.shape[1] not in (3, 4):
        fail_shape(op, name, f"[{batch}, 3, 3] or [{batch}, 4, 4] (or [3, 3] / [4, 4])", K)
    K = K[:, :3, :3]
    require_camera(op, name, K)
    return K


def source_intrinsics(op: str, K_source, K: torch.Tensor, views: int, ref) -> torch.Tensor:
    """[B, S, 3, 3]: one matrix per source view, shared ones broadcast; K when None."""
    batch = K.shape[0]
    if K_source is None:
        return K[:, None].expand(batch, views, 3, 3)
    K_source = require_tensor(op, "K_source", K_source)
    require_device(op, "K_source", K_source, "target", ref)
    if K_source.dim() == 4:
        if (
            K_source.shape[:2] != (batch, views)
            or K_source.shape[2] != K_source.shape[3]
            or K_source.shape[2] not in (3, 4)
        ):
            fail_shape(
                op, "K_source", f"[{batch}, {views}, 3, 3] or [{batch}, {views}, 4, 4]", K_source
            )
        K_source = K_source[:, :, :3, :3]
        require_camera(op, "K_source", K_source)
        return K_source
    return intrinsics(op, "K_source", K_source, batch, ref)[:, None].expand(batch, views, 3, 3)


def poses(
    op: str, name: str, T, batch: int, views: int, ref, allow_unstacked: bool
) -> torch.Tensor:
    """[B, S, 4, 4]; a [B, 4, 4] tensor is accepted when S == 1 and `allow_unstacked`."""
    T = require_tensor(op, name, T)
    require_device(op, name, T, "target", ref)
    if allow_unstacked and T.dim() == 3 and views == 1:
        T = T[:, None]
    if T.dim() != 4 or tuple(T.shape) != (batch, views, 4, 4):
        fail_shape(op, name, f"[{batch}, {views}, 4, 4]", T)
    require_finite_matrices(op, name, T)
    return T


def require_depths(op: str, name: str, values: torch.Tensor) -> None:
    """Finite depths in (0, MAX_DEPTH]."""
    if has_values(values) and values.numel():
        values = values.detach()
        # isfinite too: in float16, MAX_DEPTH itself rounds to inf.
        good = torch.isfinite(values) & (values > 0) & (values <= MAX_DEPTH)
        if not bool(good.all()):
            bad = values[~good][0].item()
            raise ValueError(
                f"{op}: argument '{name}' must be positive and at most {MAX_DEPTH:g}, "
                f"got a value {bad}"
            )


def require_bounded_where_finite(op: str, name: str, values: torch.Tensor) -> None:
    """Finite values of magnitude at most MAX_DEPTH; non-finite ones pass (they
    mark pixels without a position)."""
    if has_values(values) and values.numel():
        values = values.detach()
        huge = (values.abs() > MAX_DEPTH) & torch.isfinite(values)
        if bool(huge.any()):
            bad = values[huge][0].item()
            raise ValueError(
                f"{op}: argument '{name}' must lie in [-{MAX_DEPTH:g}, {MAX_DEPTH:g}] where "
                f"finite, got a value {bad}"
            )


def border_width(op: str, border) -> int:
    if isinstance(border, bool) or not isinstance(border, numbers.Integral):
        raise ValueError(f"{op}: argument 'border' must be an int >= 0, got {border!r}")
    if not 0 <= border <= MAX_BORDER:
        raise ValueError(
            f"{op}: argument 'border' must be an int in [0, {MAX_BORDER}], got {border!r}"
        )
    return int(border)


def choice(op: str, name: str, value, allowed: tuple) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{op}: argument '{name}' must be one of {allowed}, got {value!r}")
    return value


# --- one function per op ---------------------------------------------------

COST_VOLUME_RULES = ("mfdgeo", "manydepth")


def cost_volume_args(target, sources, K, T, depth_bins, K_source, border, rules):
    """Checks the arguments of ``cost_volume``; returns target [B, C, H, W],
    sources [B, S, C, H, W], K [B, 3, 3], K_source [B, S, 3, 3], T
    [B, S, 4, 4], depth_bins [B, D], border, rules."""
    op = "cost_volume"
    target = require_tensor(op, "target", target)
    if target.dim() != 4:
        fail_shape(op, "target", "[B, C, H, W]", target)
    B, C, H, W = target.shape
    if C < 1:
        fail_shape(op, "target", "[B, C, H, W] with C >= 1", target)
    given = require_tensor(op, "sources", sources)
    unstacked = given.dim() == 4
    sources = given[:, None] if unstacked else given
    if sources.dim() != 5 or sources.shape[0] != B or tuple(sources.shape[2:]) != (C, H, W):
        expected = f"[{B}, S, {C}, {H}, {W}] (or [{B}, {C}, {H}, {W}] for S = 1)"
        fail_shape(op, "sources", expected, given)
    require_like(op, "sources", sources, "target", target)
    S = sources.shape[1]
    if S < 1:
        fail_shape(op, "sources", f"[{B}, S, {C}, {H}, {W}] with S >= 1", sources)
    K = intrinsics(op, "K", K, B, target)
    K_source = source_intrinsics(op, K_source, K, S, target)
    T = poses(op, "T", T, B, S, target, allow_unstacked=unstacked or S == 1)
    given = require_tensor(op, "depth_bins", depth_bins)
    require_device(op, "depth_bins", given, "target", target)
    depth_bins = given.expand(B, -1) if given.dim() == 1 else given
    if depth_bins.dim() != 2 or depth_bins.shape[0] != B or depth_bins.shape[1] < 1:
        fail_shape(op, "depth_bins", f"[D] or [{B}, D] with D >= 1", given)
    require_depths(op, "depth_bins", depth_bins)
    border = border_width(op, border)
    rules = choice(op, "rules", rules, COST_VOLUME_RULES)
    return target, sources, K, K_source, T, depth_bins, border, rules


PADDINGS = ("zeros", "border")


def backproject_warp_args(source, depth, K, T, K_source, padding):
    """Checks the arguments of ``backproject_warp``; returns source
    [B, C, H, W], depth [B, 1, H, W], K [B, 3, 3], K_source [B, 3, 3],
    T [B, 4, 4], padding."""
    op = "backproject_warp"
    source = require_tensor(op, "source", source)
    if source.dim() != 4:
        fail_shape(op, "source", "[B, C, H, W]", source)
    B, C, H, W = source.shape
    depth = require_tensor(op, "depth", depth)
    if tuple(depth.shape) != (B, 1, H, W):
        fail_shape(op, "depth", f"[{B}, 1, {H}, {W}]", depth)
    require_like(op, "depth", depth, "source", source)
    require_bounded_where_finite(op, "depth", depth)
    K = intrinsics(op, "K", K, B, source)
    K_source = K if K_source is None else intrinsics(op, "K_source", K_source, B, source)
    T = require_tensor(op, "T", T)
    require_device(op, "T", T, "source", source)
    if tuple(T.shape) != (B, 4, 4):
        fail_shape(op, "T", f"[{B}, 4, 4]", T)
    require_finite_matrices(op, "T", T)
    padding = choice(op, "padding", padding, PADDINGS)
    return source, depth, K, K_source, T, padding


def image_pair(op: str, x_name: str, x, y_name: str, y, min_channels: int = 0):
    """Two images of one [B, C, H, W] shape, dtype and device, H, W >= 2 (the
    reflection padding) and C >= ``min_channels``."""
    x = require_tensor(op, x_name, x)
    if x.dim() != 4:
        fail_shape(op, x_name, "[B, C, H, W]", x)
    y = require_tensor(op, y_name, y)
    if y.shape != x.shape:
        fail_shape(op, y_name, shape_str(x.shape), y)
    require_like(op, y_name, y, x_name, x)
    if x.shape[2] < 2 or x.shape[3] < 2:
        fail_shape(op, x_name, "[B, C, H, W] with H >= 2 and W >= 2 (reflection padding)", x)
    if x.shape[1] < min_channels:
        fail_shape(op, x_name, f"[B, C, H, W] with C >= {min_channels}", x)
    return x, y


def alpha_weight(op: str, alpha) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real) or not 0.0 <= alpha <= 1.0:
        raise ValueError(f"{op}: argument 'alpha' must be a number in [0, 1], got {alpha!r}")
    return float(alpha)


def photometric_error_args(target, reconstructed, alpha):
    """The mean over channels needs C >= 1."""
    op = "photometric_error"
    target, reconstructed = image_pair(
        op, "target", target, "reconstructed", reconstructed, min_channels=1
    )
    return target, reconstructed, alpha_weight(op, alpha)
