"""backproject_warp: the C++ kernel against the reference on many shapes and
against Monodepth2's formulation, gradients against the reference, geometric
properties, non-finite depth. The contracts every op keeps (opcheck,
torch.compile, gradcheck, determinism, float32, input checks) are in
test_op_contracts.py."""

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import BACKENDS, assert_close_to_scale, rotation
from helpers import warp_case as make_case
from hypothesis import given
from hypothesis import strategies as st

import mfdgeo.ops as ops

pytestmark = pytest.mark.requires_cpp


def monodepth2_warp(source, depth, K, T, padding, K_source=None):
    """Monodepth2's BackprojectDepth + Project3D + grid_sample, written with
    plain torch ops as in its layers.py (4x4 K, eps 1e-7, normalisation by
    W - 1 and H - 1, align_corners=True)."""
    B, _, H, W = source.shape
    dtype = source.dtype

    def as4x4(K3):
        K4 = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
        K4[:, :3, :3] = K3
        return K4

    inv_K = torch.linalg.inv(as4x4(K))
    meshgrid = torch.meshgrid(
        torch.arange(W, dtype=dtype), torch.arange(H, dtype=dtype), indexing="xy"
    )
    pix_coords = torch.stack([meshgrid[0].reshape(-1), meshgrid[1].reshape(-1)], 0)[None]
    pix_coords = torch.cat([pix_coords.repeat(B, 1, 1), torch.ones(B, 1, H * W, dtype=dtype)], 1)
    cam_points = torch.matmul(inv_K[:, :3, :3], pix_coords)
    cam_points = depth.view(B, 1, -1) * cam_points
    cam_points = torch.cat([cam_points, torch.ones(B, 1, H * W, dtype=dtype)], 1)
    P = torch.matmul(as4x4(K if K_source is None else K_source), T)[:, :3, :]
    cam = torch.matmul(P, cam_points)
    pix = cam[:, :2, :] / (cam[:, 2, :].unsqueeze(1) + 1e-7)
    pix = pix.view(B, 2, H, W).permute(0, 2, 3, 1)
    pix = torch.stack([pix[..., 0] / (W - 1), pix[..., 1] / (H - 1)], -1)
    pix = (pix - 0.5) * 2
    return F.grid_sample(source, pix, padding_mode=padding, align_corners=True)


CASES = {
    "basic": {},
    "k_source": {"k_source": True},
    "odd": {"C": 5, "H": 7, "W": 11},
    "one_column": {"H": 8, "W": 1, "max_angle": 0.0},
    "one_row": {"H": 1, "W": 10, "max_angle": 0.0},
    "noncontiguous": {"noncontiguous": True},
    "large_motion": {"max_angle": 0.8, "max_translation": 2.0, "depth_range": (1.0, 10.0)},
    "many_channels": {"B": 1, "C": 33, "H": 6, "W": 8},
    "empty_batch": {"B": 0},
}


@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("name", sorted(CASES))
def test_matches_reference_float64(name, padding):
    source, depth, K, T, kwargs = make_case(**CASES[name])
    warped, valid = ops.backproject_warp(
        source, depth, K, T, padding=padding, backend="cpp", **kwargs
    )
    ref, ref_valid = ops.backproject_warp(
        source, depth, K, T, padding=padding, backend="reference", **kwargs
    )
    assert warped.shape == source.shape and valid.shape == depth.shape and valid.dtype == torch.bool
    assert torch.equal(valid, ref_valid)
    torch.testing.assert_close(warped, ref, rtol=1e-10, atol=1e-12)
    if name == "large_motion":
        assert 0 < valid.float().mean() < 0.95  # a mix of valid and invalid points


@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("name", ["basic", "k_source", "odd", "large_motion", "noncontiguous"])
def test_matches_monodepth2_formulation(name, padding):
    source, depth, K, T, kwargs = make_case(**CASES[name])
    warped, _ = ops.backproject_warp(source, depth, K, T, padding=padding, **kwargs)
    expected = monodepth2_warp(source, depth, K, T, padding, kwargs.get("K_source"))
    torch.testing.assert_close(warped, expected, rtol=1e-9, atol=1e-9)


def test_points_behind_the_camera_are_sampled_and_marked_invalid():
    # A half turn about y maps (X, Y, Z) to (-X, Y, -Z): behind the camera, yet
    # projecting inside the image, where Monodepth2 samples them too.
    source, depth, K, _, _ = make_case(B=1)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, :3, :3] = rotation([0.0, 1.0, 0.0], math.pi)
    for backend in ("cpp", "reference"):
        warped, valid = ops.backproject_warp(source, depth, K, T, backend=backend)
        assert not valid.any()
        expected = monodepth2_warp(source, depth, K, T, "border")
        torch.testing.assert_close(warped, expected, rtol=1e-9, atol=1e-9)


def _grads(backend, source, depth, K, T, padding, kwargs, weight):
    leaves = [x.clone().requires_grad_() for x in (source, depth, K, T)]
    warped, _ = ops.backproject_warp(*leaves, padding=padding, backend=backend, **kwargs)
    return torch.autograd.grad((warped * weight).sum(), leaves)


@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize(
    "name", ["basic", "k_source", "large_motion", "noncontiguous", "one_column"]
)
def test_gradients_match_reference(name, padding):
    source, depth, K, T, kwargs = make_case(**CASES[name])
    weight = torch.randn(
        source.shape, generator=torch.Generator().manual_seed(5), dtype=source.dtype
    )
    cpp = _grads("cpp", source, depth, K, T, padding, kwargs, weight)
    ref = _grads("reference", source, depth, K, T, padding, kwargs, weight)
    for name_, a, b in zip(("source", "depth", "K", "T"), cpp, ref, strict=True):
        if name != "one_column" or name_ == "source":
            assert a.abs().sum() > 0, name_
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10, msg=name_)


@given(
    seed=st.integers(0, 2**16),
    depth=st.floats(0.05, 500.0),
    padding=st.sampled_from(["border", "zeros"]),
)
def test_identity_pose_reproduces_the_source(seed, depth, padding):
    source, _, K, _, _ = make_case(B=2, seed=seed)
    B, _, H, W = source.shape
    T = torch.eye(4, dtype=torch.float64).expand(B, 4, 4)
    depth_map = torch.full((B, 1, H, W), depth, dtype=torch.float64)
    for backend in ("cpp", "reference"):
        warped, valid = ops.backproject_warp(
            source, depth_map, K, T, padding=padding, backend=backend
        )
        # Row and column 0 land within rounding of the border (K K^-1 is not
        # exactly the identity), so only the interior is certainly valid.
        assert valid[..., 1:-1, 1:-1].all()
        # x = u d / (d + 1e-7): the 1e-7 of Project3D moves a sample by at most
        # 1e-7 / d * (W - 1) pixels, so the error is bounded by that times the
        # largest difference between neighbouring pixels.
        shift = 1e-7 / depth * max(W - 1, H - 1)
        step = max(source.diff(dim=-1).abs().max(), source.diff(dim=-2).abs().max())
        assert (warped - source).abs().max() <= 2 * shift * step + 1e-12


@given(seed=st.integers(0, 2**16), shift=st.floats(-3.0, 3.0), depth=st.floats(2.0, 40.0))
def test_x_translation_shifts_the_image_by_fx_tx_over_d(seed, shift, depth):
    source, _, K, _, _ = make_case(B=1, seed=seed, H=6, W=16)
    _, _, H, W = source.shape
    fx = K[0, 0, 0].item()
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = shift * depth / fx  # fx * tx / d == shift pixels
    depth_map = torch.full((1, 1, H, W), depth, dtype=torch.float64)
    # Independent expectation: linear interpolation along each row at u + shift.
    x = torch.arange(W, dtype=torch.float64) + shift
    x0 = x.floor().long()
    frac = x - x0
    expected = torch.zeros_like(source)
    for offset, weight in ((0, 1 - frac), (1, frac)):
        column = x0 + offset
        inside = (column >= 0) & (column < W)
        expected[..., inside] += weight[inside] * source[..., column[inside]]
    for backend in ("cpp", "reference"):
        warped, valid = ops.backproject_warp(
            source, depth_map, K, T, padding="zeros", backend=backend
        )
        torch.testing.assert_close(warped, expected, rtol=0, atol=1e-5)
        # Rows 0 and H-1 project to y within rounding of the border; columns
        # are valid exactly where u + shift lies inside (up to rounding too).
        rows = valid[0, 0, 1:-1]
        assert rows[:, (x > 1e-6) & (x < W - 1 - 1e-6)].all()
        assert not rows[:, (x < -1e-6) | (x > W - 1 + 1e-6)].any()


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan], ids=["inf", "-inf", "nan"])
@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_a_non_finite_depth_pixel_changes_nothing_else(backend, padding, value):
    """A pixel without a depth reads nothing, is invalid and passes no
    gradient; every other pixel, and the K and T gradients of its sample, are
    those of the same computation with that pixel left out of the loss (a
    non-finite depth used to make K.grad and T.grad NaN for the whole sample)."""
    source, depth, K, T, _ = make_case(B=2, C=3, H=7, W=9, seed=6, max_translation=1.0)
    b, v, u = 1, 5, 4
    poisoned = depth.clone()
    poisoned[b, 0, v, u] = value
    weight = torch.randn(
        source.shape, generator=torch.Generator().manual_seed(7), dtype=source.dtype
    )

    def run(d, mask):
        leaves = [x.clone().requires_grad_() for x in (source, d, K, T)]
        warped, valid = ops.backproject_warp(*leaves, padding=padding, backend=backend)
        grads = torch.autograd.grad((warped * weight * mask).sum(), leaves)
        return warped.detach(), valid, grads

    warped, valid, grads = run(poisoned, torch.ones_like(source))
    for name, grad in zip(("source", "depth", "K", "T"), grads, strict=True):
        assert torch.isfinite(grad).all(), name
    assert grads[1][b, 0, v, u] == 0
    assert (warped[b, :, v, u] == 0).all() and not valid[b, 0, v, u]

    mask = torch.ones_like(source)
    mask[b, :, v, u] = 0
    warped_ref, valid_ref, grads_ref = run(depth, mask)
    assert valid_ref[b, 0, v, u]  # with its finite depth the pixel is a valid match
    others = torch.ones_like(valid)
    others[b, 0, v, u] = False
    assert torch.equal(valid[others], valid_ref[others])
    assert torch.equal(warped[others.expand_as(warped)], warped_ref[others.expand_as(warped)])
    # The pixel's own depth gradient is 0 (checked above); compare the others.
    grads, grads_ref = list(grads), list(grads_ref)
    grads[1], grads_ref[1] = grads[1].clone(), grads_ref[1].clone()
    grads[1][b, 0, v, u] = grads_ref[1][b, 0, v, u] = 0
    for name, grad, expected in zip(("source", "depth", "K", "T"), grads, grads_ref, strict=True):
        assert expected[b].abs().sum() > 0, name  # the pixel's sample has gradients to compare
        assert_close_to_scale(grad, expected, 1e-12, name)
