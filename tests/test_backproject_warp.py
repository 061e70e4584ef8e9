"""backproject_warp: C++ kernel against the reference and against Monodepth2's
formulation, gradients, properties, registration, input checks."""

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import intrinsics, random_poses, rotation
from hypothesis import given
from hypothesis import strategies as st

import mfdgeo.ops as ops
from mfdgeo.ops._projection import projection_matrices

pytestmark = pytest.mark.requires_cpp


def make_case(
    B=2, C=3, H=9, W=13, dtype=torch.float64, seed=0, k_source=False, noncontiguous=False,
    max_angle=0.1, max_translation=0.5, depth_range=(1.0, 20.0),
):  # fmt: skip
    g = torch.Generator().manual_seed(seed)
    if noncontiguous:
        source = torch.randn(B, H, W, 2 * C, generator=g, dtype=dtype)[..., ::2].permute(0, 3, 1, 2)
    else:
        source = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    lo, hi = depth_range
    depth = lo + (hi - lo) * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    K = intrinsics(H, W, dtype).expand(B, 3, 3).clone()
    T = random_poses(B, 1, g, max_angle=max_angle, max_translation=max_translation)[:, 0].to(dtype)
    kwargs = {}
    if k_source:
        K_source = intrinsics(H, W, dtype, scale=0.9).expand(B, 3, 3).clone()
        K_source[:, 1, 2] -= 0.6
        kwargs["K_source"] = K_source
    return source, depth, K, T, kwargs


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


@pytest.mark.parametrize("name", ["float32_basic", "float32_large_motion"])
def test_float32_matches_float64_reference(name):
    case = CASES[name.removeprefix("float32_")]
    source, depth, K, T, kwargs = make_case(**case, dtype=torch.float32)
    warped, valid = ops.backproject_warp(source, depth, K, T, backend="cpp", **kwargs)
    assert warped.dtype == torch.float32
    ref, ref_valid = ops.backproject_warp(
        source.double(), depth.double(), K.double(), T.double(), backend="reference"
    )
    assert torch.equal(valid, ref_valid)
    torch.testing.assert_close(warped.double(), ref, rtol=1e-5, atol=1e-5)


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


@pytest.mark.parametrize("padding", ["border", "zeros"])
@pytest.mark.parametrize("backend", ["cpp", "reference"])
def test_gradcheck(backend, padding):
    source, depth, K, T, kwargs = make_case(B=2, C=2, H=5, W=6, seed=3, max_translation=1.0)
    inputs = tuple(x.clone().requires_grad_() for x in (source, depth, T))

    def fn(s, d, t):
        return ops.backproject_warp(s, d, K, t, padding=padding, backend=backend)[0]

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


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


def test_backward_is_bitwise_deterministic():
    source, depth, K, T, _ = make_case(
        B=2, C=3, H=40, W=56, dtype=torch.float32, max_translation=1.0
    )
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = []
        for _ in range(2):
            leaves = [x.clone().requires_grad_() for x in (source, depth, T)]
            warped, _ = ops.backproject_warp(leaves[0], leaves[1], K, leaves[2], backend="cpp")
            warped.square().sum().backward()
            runs.append([x.grad for x in leaves])
    finally:
        torch.set_num_threads(previous)
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a, b)


def raw_args(requires_grad=False, padding="border"):
    source, depth, K, T, _ = make_case(B=2, C=2, H=5, W=6)
    projection = projection_matrices("test", K, K[:, None], T[:, None])[:, 0].contiguous()
    return (
        source.contiguous().requires_grad_(requires_grad),
        depth[:, 0].contiguous().requires_grad_(requires_grad),
        projection.requires_grad_(requires_grad),
        padding,
    )


@pytest.mark.parametrize("padding", ["border", "zeros"])
def test_opcheck(padding):
    for requires_grad in (False, True):
        torch.library.opcheck(
            torch.ops.mfdgeo.backproject_warp_forward.default, raw_args(requires_grad, padding)
        )
    source, depth, projection, padding = raw_args(False, padding)
    warped, _ = torch.ops.mfdgeo.backproject_warp_forward(source, depth, projection, padding)
    torch.library.opcheck(
        torch.ops.mfdgeo.backproject_warp_backward.default,
        (torch.randn_like(warped), source, depth, projection, padding),
    )


def test_torch_compile_fullgraph():
    source, depth, K, T, _ = make_case(B=2, C=3, H=8, W=10)

    def loss(s, d, t):
        warped, valid = ops.backproject_warp(s, d, K, t, padding="zeros")
        return (warped.square() * valid).sum()

    compiled = torch.compile(loss, fullgraph=True, backend="aot_eager")
    results = []
    for fn in (loss, compiled):
        leaves = [x.clone().requires_grad_() for x in (source, depth, T)]
        value = fn(*leaves)
        value.backward()
        results.append([value] + [x.grad for x in leaves])
    for eager, traced in zip(*results, strict=True):
        torch.testing.assert_close(traced, eager, rtol=1e-12, atol=1e-12)


B, C, H, W = 2, 3, 6, 8


def good():
    return {
        "source": torch.randn(B, C, H, W),
        "depth": torch.rand(B, 1, H, W) + 1,
        "K": torch.tensor([[5.0, 0, 4], [0, 5, 3], [0, 0, 1]]),
        "T": torch.eye(4).expand(B, 4, 4),
    }


BAD = [
    ({"source": torch.randn(C, H, W)}, "source", "[B, C, H, W]", "[3, 6, 8]"),
    ({"source": torch.randint(0, 9, (B, C, H, W))}, "source", "floating", "torch.int64"),
    ({"depth": torch.rand(B, H, W)}, "depth", "[2, 1, 6, 8]", "[2, 6, 8]"),
    ({"depth": torch.rand(B, 1, H, W + 1)}, "depth", "[2, 1, 6, 8]", "[2, 1, 6, 9]"),
    ({"depth": torch.rand(B, 1, H, W, dtype=torch.float64)}, "depth", "dtype", "torch.float64"),
    ({"K": torch.randn(B, 2, 3)}, "K", "[2, 3, 3] or [2, 4, 4]", "[2, 2, 3]"),
    ({"K": torch.zeros(3, 3)}, "K", "singular", ""),
    ({"K_source": torch.eye(3).expand(B + 1, 3, 3)}, "K_source", "[2, 3, 3]", "[3, 3, 3]"),
    ({"T": torch.eye(4).expand(B, 1, 4, 4)}, "T", "[2, 4, 4]", "[2, 1, 4, 4]"),
    ({"T": torch.eye(4)}, "T", "[2, 4, 4]", "[4, 4]"),
    ({"padding": "reflection"}, "padding", "('zeros', 'border')", "'reflection'"),
    ({"backend": "gpu"}, "backend", "one of", "'gpu'"),
]


@pytest.mark.parametrize(
    "changes,name,expected,got", BAD, ids=[f"{b[1]}-{i}" for i, b in enumerate(BAD)]
)
def test_bad_input_raises_value_error_naming_the_argument(changes, name, expected, got):
    args = good()
    args.update(changes)
    positional = [args.pop(k) for k in ("source", "depth", "K", "T")]
    with pytest.raises(ValueError) as info:
        ops.backproject_warp(*positional, **args)
    message = str(info.value)
    assert f"'{name}'" in message and expected in message and got in message


@pytest.mark.parametrize(
    "index,value,name",
    [
        (1, torch.rand(B, H + 1, W), "depth"),
        (1, torch.rand(B, H, W, dtype=torch.float64), "depth"),
        (2, torch.eye(4).expand(B, 4, 4), "projection"),
        (2, torch.eye(4, dtype=torch.float64).expand(B + 1, 4, 4), "projection"),
        (3, "mirror", "padding"),
    ],
)
def test_direct_op_calls_are_checked_in_cpp(index, value, name):
    args = [
        torch.randn(B, C, H, W),
        torch.rand(B, H, W) + 1,
        torch.eye(4, dtype=torch.float64).expand(B, 4, 4).contiguous(),
        "border",
    ]
    args[index] = value
    with pytest.raises(ValueError, match=f"'{name}'"):
        torch.ops.mfdgeo.backproject_warp_forward(*args)
