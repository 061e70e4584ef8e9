"""Op parity at float32's edge (issue 20). The kernels project in float64; the
reference and the chunked cost volume in the features' dtype. Geometry past
float32's range (a bin or depth of 1e38 or a float64 1e300, a translation of
1e38, a focal length of 1e-30, or a float64 one of 1e-40 or 1e39) made them
disagree on which matches are valid. The shared input checks (mfdgeo/ops/_checks.py) now refuse such
geometry on every backend, naming the argument and the bound; inputs at the
bounds give every backend the same answer. And postprocess_cost_volume
refuses a volume without bins."""

from __future__ import annotations

import re

import pytest
import torch
from helpers import intrinsics, random_poses, requires_cpp

import mfdgeo.ops as ops
from mfdgeo.ops._checks import MAX_DEPTH, MAX_ENTRY, MIN_FOCAL

F32, F64 = torch.float32, torch.float64
B, S, C, H, W = 2, 2, 3, 7, 9
# float64: a focal length of 1e-6 leaves the coordinates some 1e-11 px apart.
TOLERANCE = {F32: dict(rtol=1e-5, atol=1e-5), F64: dict(rtol=1e-9, atol=1e-10)}
DTYPES = pytest.mark.parametrize("dtype", [F32, F64], ids=["float32", "float64"])


def backends(*names):
    return [pytest.param(n, marks=requires_cpp) if n == "cpp" else n for n in names]


def cases(table):
    """pytest params of a table whose rows start with their id."""
    return [pytest.param(*row[1:], id=row[0]) for row in table]


def away(value: float, toward: float, dtype=F32) -> float:
    """The `dtype` value next to `value` in the direction of `toward`."""
    value = torch.tensor(value, dtype=dtype)
    return torch.nextafter(value, torch.tensor(toward, dtype=dtype)).item()


def camera(fx=None, fy=None, cx=None, dtype=F32) -> torch.Tensor:
    """[3, 3] KITTI-like intrinsics of an H x W image with the given entries."""
    K = intrinsics(H, W, dtype=dtype)
    for (i, j), value in (((0, 0), fx), ((1, 1), fy), ((0, 2), cx)):
        if value is not None:
            K[i, j] = value
    return K


def poses(dtype=F32, translation=None) -> torch.Tensor:
    """[B, S, 4, 4] random poses; `translation` replaces sample 1's last view's."""
    T = random_poses(B, S, torch.Generator().manual_seed(0))
    if translation is not None:
        T[1, -1, :3, 3] = torch.tensor(translation, dtype=T.dtype)
    return T.to(dtype)


def shifts(ts, scale, dtype=F32) -> torch.Tensor:
    """[B, len(ts), 4, 4]: no rotation, view s translated by ts[s] * scale."""
    T = torch.eye(4, dtype=F64).repeat(B, len(ts), 1, 1)
    T[:, :, :3, 3] = torch.tensor(ts, dtype=F64) * scale
    return T.to(dtype)


def volume_inputs(dtype=F32) -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        "target": torch.rand(B, C, H, W, generator=g, dtype=F64).to(dtype),
        "sources": torch.rand(B, S, C, H, W, generator=g, dtype=F64).to(dtype),
        "K": camera(dtype=dtype),
        "T": poses(dtype),
        "depth_bins": torch.tensor([0.5, 2.0, 7.0], dtype=dtype),
        "K_source": None,
    }


def warp_inputs(dtype=F32) -> dict:
    g = torch.Generator().manual_seed(2)
    return {
        "source": torch.rand(B, C, H, W, generator=g, dtype=F64).to(dtype),
        "depth": (1 + 9 * torch.rand(B, 1, H, W, generator=g, dtype=F64)).to(dtype),
        "K": camera(dtype=dtype),
        "T": poses(dtype)[:, -1],
        "K_source": None,
    }


def cost_volume(inputs, backend):
    return ops.cost_volume(**inputs, border=1, backend=backend)


def warp(inputs, backend, padding="border"):
    return ops.backproject_warp(**inputs, padding=padding, backend=backend)


def bins(*values, dtype=F32):
    return torch.tensor([1.0, *values], dtype=dtype)


def depth_with(value, dtype=F32):
    depth = warp_inputs(dtype)["depth"]
    depth[1, 0, 3, 4] = value
    return depth


# --- past the bounds: the same ValueError from every backend -------------------------

BINS = f"must be positive and at most {MAX_DEPTH:g}, got a value"
DEPTH = f"must lie in [-{MAX_DEPTH:g}, {MAX_DEPTH:g}] where finite, got a value"
ENTRIES = f"must have entries in [-{MAX_ENTRY:g}, {MAX_ENTRY:g}], got"


def focal(name):
    return f"must have focal lengths {name}[0, 0] and {name}[1, 1] of magnitude >= {MIN_FOCAL:g}"


JUST_BELOW_MIN_FOCAL = away(MIN_FOCAL, 0.0)
JUST_ABOVE_MAX = away(MAX_DEPTH, 2 * MAX_DEPTH)  # 1000000.0625 in float32

# (id, changes of the float32 inputs, argument, message after "argument '<argument>' ").
# Before the checks the backends disagreed on every row but the "just" ones
# (one float32 step past a bound), "K-zero" (refused as singular) and the
# K_source ones (checked as K is). A float64 1e39 focal length is inf in float32.
VOLUME_PAST = [
    ("bins-1e38", lambda: {"depth_bins": bins(1e38)}, "depth_bins", f"{BINS} 9.99999968"),
    ("bins-float64-1e300", lambda: {"depth_bins": bins(1e300, dtype=F64)}, "depth_bins",
     f"{BINS} 1e+300"),
    ("bins-just-above", lambda: {"depth_bins": bins(JUST_ABOVE_MAX)}, "depth_bins",
     f"{BINS} 1000000.0625"),
    ("K-focal-1e-30", lambda: {"K": camera(fx=1e-30)}, "K",
     f"{focal('K')}, got 1e-30 at batch index 0"),
    ("K-float64-focal-1e-40", lambda: {"K": camera(fx=1e-40, fy=1e-40, dtype=F64)}, "K",
     f"{focal('K')}, got 1e-40 at batch index 0"),
    ("K-focal-just-below", lambda: {"K": camera(fy=JUST_BELOW_MIN_FOCAL)}, "K",
     f"{focal('K')}, got {JUST_BELOW_MIN_FOCAL:g} at batch index 0"),
    ("K-zero", lambda: {"K": torch.zeros(3, 3)}, "K", f"{focal('K')}, got 0 at batch index 0"),
    ("K-float64-focal-1e39",
     lambda: {"K": camera(fx=1e39, fy=1e39, dtype=F64), "T": shifts([[0, 0, 0]] * S, 1.0)}, "K",
     f"{ENTRIES} 1e+39 at batch index 0"),
    ("K-cx-just-above", lambda: {"K": camera(cx=-JUST_ABOVE_MAX)}, "K",
     f"{ENTRIES} -1e+06 at batch index 0"),
    ("K_source-focal-1e-30", lambda: {"K_source": camera(fx=1e-30)}, "K_source",
     f"{focal('K_source')}, got 1e-30 at batch index 0"),
    ("K_source-per-view-focal-1e-30",
     lambda: {"K_source": torch.stack([camera(), camera(fy=1e-30)]).repeat(B, 1, 1, 1)},
     "K_source", f"{focal('K_source')}, got 1e-30 at batch index 0"),
    ("T-translation-1e38", lambda: {"T": poses(translation=(0.0, 0.0, 1e38))}, "T",
     f"{ENTRIES} 1e+38 at batch index 1"),
    ("T-float64-translation-1e300", lambda: {"T": poses(F64, translation=(0.0, 0.0, 1e300))},
     "T", f"{ENTRIES} 1e+300 at batch index 1"),
    ("T-translation-just-above", lambda: {"T": poses(translation=(0.0, JUST_ABOVE_MAX, 0.0))},
     "T", f"{ENTRIES} 1e+06 at batch index 1"),
]  # fmt: skip


@pytest.mark.parametrize("backend", backends("cpp", "reference", "chunked"))
@pytest.mark.parametrize("changes,name,message", cases(VOLUME_PAST))
def test_cost_volume_refuses_geometry_past_the_bounds(changes, name, message, backend):
    expected = f"cost_volume: argument '{name}' {message}"
    with pytest.raises(ValueError, match=re.escape(expected)):
        cost_volume({**volume_inputs(), **changes()}, backend)


# As VOLUME_PAST; "depth-just-below-minus-max" is one float32 step past the bound.
WARP_PAST = [
    ("depth-1e38", lambda: {"depth": depth_with(1e38)}, "depth", f"{DEPTH} 9.99999968"),
    ("depth-float64-1e308",
     lambda: {**warp_inputs(F64), "depth": torch.full((B, 1, H, W), 1e308, dtype=F64)},
     "depth", f"{DEPTH} 1e+308"),
    ("depth-just-below-minus-max", lambda: {"depth": depth_with(-JUST_ABOVE_MAX)}, "depth",
     f"{DEPTH} -1000000.0625"),
    ("K-focal-1e-30", lambda: {"K": camera(fy=1e-30)}, "K",
     f"{focal('K')}, got 1e-30 at batch index 0"),
    ("K-float64-focal-1e-40", lambda: {"K": camera(fx=1e-40, fy=1e-40, dtype=F64)}, "K",
     f"{focal('K')}, got 1e-40 at batch index 0"),
    ("K-float64-focal-1e39",
     lambda: {"K": camera(fx=1e39, fy=1e39, dtype=F64), "T": shifts([[0, 0, 0]], 1.0)[:, 0]},
     "K", f"{ENTRIES} 1e+39 at batch index 0"),
    ("K_source-focal-1e-30", lambda: {"K_source": camera(fx=1e-30)}, "K_source",
     f"{focal('K_source')}, got 1e-30 at batch index 0"),
    ("T-translation-1e38", lambda: {"T": poses(translation=(0.0, 0.0, 1e38))[:, -1]}, "T",
     f"{ENTRIES} 1e+38 at batch index 1"),
    ("T-float64-translation-1e300",
     lambda: {"T": poses(F64, translation=(0.0, 0.0, 1e300))[:, -1]}, "T",
     f"{ENTRIES} 1e+300 at batch index 1"),
]  # fmt: skip


@pytest.mark.parametrize("backend", backends("cpp", "reference"))
@pytest.mark.parametrize("changes,name,message", cases(WARP_PAST))
def test_backproject_warp_refuses_geometry_past_the_bounds(changes, name, message, backend):
    expected = f"backproject_warp: argument '{name}' {message}"
    with pytest.raises(ValueError, match=re.escape(expected)):
        warp({**warp_inputs(), **changes()}, backend)


# --- at the bounds: every backend gives the reference's answer ----------------------

# (id, changes of the inputs of a dtype). The rows rotate the cameras or shift
# them by a fraction of a pixel, so that no projection lands on the window's
# edge, where rounding decides validity. fx = fy = 1e6 sees 1e-6 a pixel: it
# gets translations of 0.3 px at the bins' depths.
VOLUME_AT = [
    ("bins-at-max", lambda dt: {"depth_bins": torch.tensor([0.5, 3.0, MAX_DEPTH], dtype=dt)}),
    ("K-focal-at-min", lambda dt: {"K": camera(fx=MIN_FOCAL, fy=MIN_FOCAL, dtype=dt)}),
    ("K-focal-at-max", lambda dt: {
        "K": camera(fx=MAX_ENTRY, fy=MAX_ENTRY, dtype=dt),
        "T": shifts([[0.3, 0.2, 0.0], [-0.25, 0.35, 0.0]], 2.0 / MAX_ENTRY, dt),
        "depth_bins": torch.tensor([1.7, 2.0, 2.3], dtype=dt),
    }),
    ("K_source-focal-at-min",
     lambda dt: {"K_source": camera(fx=MIN_FOCAL, fy=MIN_FOCAL, dtype=dt).expand(B, S, 3, 3)}),
    # 1e6 ahead of the source camera, 2e5 right and 1e5 up: near pixel (5, 2).
    ("T-translation-at-max", lambda dt: {
        "T": poses(dt, translation=(2e5, -1e5, MAX_ENTRY)),
        "depth_bins": torch.tensor([0.5, 3.0, MAX_DEPTH], dtype=dt),
    }),
]  # fmt: skip


@DTYPES
@pytest.mark.parametrize("backend", backends("cpp", "chunked"))
@pytest.mark.parametrize("changes", cases(VOLUME_AT))
def test_cost_volume_at_the_bounds_agrees_with_the_reference(changes, backend, dtype):
    inputs = {**volume_inputs(dtype), **changes(dtype)}
    expected_cost, expected_count = cost_volume(inputs, "reference")
    # Some matches are valid and some are not: the comparison tests validity.
    assert 0 < int(expected_count.sum()) < S * expected_count.numel()
    cost, count = cost_volume(inputs, backend)
    assert torch.equal(count, expected_count)
    torch.testing.assert_close(cost, expected_cost, **TOLERANCE[dtype])


def depth_at_max(dtype):
    """Depths of +1e6 and -1e6 (behind the camera) among ordinary ones, and a
    pixel without a position (a non-finite depth is not bounded)."""
    depth = warp_inputs(dtype)["depth"]
    depth[..., ::2] = MAX_DEPTH
    depth[..., 1::4] = -MAX_DEPTH
    depth[0, 0, 3, 3] = float("inf")
    return depth


WARP_AT = [
    ("depth-at-max", lambda dt: {"depth": depth_at_max(dt)}),
    ("K-focal-at-min", lambda dt: {"K": camera(fx=MIN_FOCAL, fy=MIN_FOCAL, dtype=dt)}),
    ("K-focal-at-max", lambda dt: {
        "K": camera(fx=MAX_ENTRY, fy=MAX_ENTRY, dtype=dt),
        "T": shifts([[0.3, 0.2, 0.0]], 5.0 / MAX_ENTRY, dt)[:, 0],
        "depth": torch.full((B, 1, H, W), 5.0, dtype=dt),
    }),
    # Everything projects near the principal point: the negative depths are invalid.
    ("K_source-focal-at-min", lambda dt: {
        "K_source": camera(fx=MIN_FOCAL, fy=MIN_FOCAL, dtype=dt),
        "depth": warp_inputs(dt)["depth"] * (-1.0) ** torch.arange(W, dtype=dt),
    }),
    ("T-translation-at-max",
     lambda dt: {"T": poses(dt, translation=(2e5, -1e5, MAX_ENTRY))[:, -1]}),
]  # fmt: skip


@requires_cpp
@DTYPES
@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("changes", cases(WARP_AT))
def test_backproject_warp_at_the_bounds_agrees_with_the_reference(changes, padding, dtype):
    inputs = {**warp_inputs(dtype), **changes(dtype)}
    expected_warped, expected_valid = warp(inputs, "reference", padding)
    assert 0 < int(expected_valid.sum()) < expected_valid.numel()
    warped, valid = warp(inputs, "cpp", padding)
    assert torch.equal(valid, expected_valid)
    torch.testing.assert_close(warped, expected_warped, **TOLERANCE[dtype])


# --- postprocess_cost_volume without bins -------------------------------------------


@pytest.mark.parametrize("batch", [2, 0])
@pytest.mark.parametrize("per_image_bins", [False, True], ids=["[D]", "[B, D]"])
def test_postprocess_refuses_a_volume_without_bins(batch, per_image_bins):
    cost = torch.zeros(batch, 0, 3, 4)
    count = torch.zeros(batch, 0, 3, 4, dtype=torch.int32)
    depth_bins = torch.zeros(batch, 0) if per_image_bins else torch.zeros(0)
    expected = (
        "postprocess_cost_volume: argument 'cost' must have shape [B, D, H, W] with D >= 1, "
        f"got [{batch}, 0, 3, 4]"
    )
    with pytest.raises(ValueError, match=re.escape(expected)):
        ops.postprocess_cost_volume(cost, count, depth_bins)
