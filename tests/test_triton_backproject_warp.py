"""backproject_warp on the Triton kernels (mfdgeo/ops/_triton/backproject_warp.py),
run on CPU tensors in Triton's interpreter: values, valid and every gradient
against the reference and the C++ kernel (float64, float32, bfloat16), both
paddings, non-contiguous and odd-sized inputs, points behind the camera and
non-finite depths, the raw op's contract (grad_projection's row 3, empty
inputs, input checks) and bitwise determinism of the backward."""

import math

import pytest
import torch
from helpers import on_triton_device, requires_cpp, rotation
from helpers import warp_case as make_case
from hypothesis import given, settings
from hypothesis import strategies as st

import mfdgeo.ops as ops
from mfdgeo.ops import _triton
from mfdgeo.ops._projection import projection_matrices

PADDINGS = ["border", "zeros"]

CASES = {
    "basic": {},
    "k_source": {"k_source": True},
    "odd": {"B": 1, "C": 5, "H": 7, "W": 11},
    # 13 x 17 = 221 pixels: two blocks of 128, the second partly masked.
    "two_blocks": {"B": 1, "C": 2, "H": 13, "W": 17},
    "one_row": {"B": 1, "H": 1, "W": 10, "max_angle": 0.0},
    "large_motion": {"max_angle": 0.8, "max_translation": 2.0, "depth_range": (1.0, 10.0)},
    "noncontiguous": {"noncontiguous": True},
}


def triton_op():
    return _triton.op_module("backproject_warp")


def raw_args(source, depth, K, T, padding, K_source=None):
    """The C++ op's arguments from the public ones."""
    K_source = K if K_source is None else K_source
    projection = projection_matrices("test", K, K_source[:, None], T[:, None])[:, 0]
    return source.contiguous(), depth[:, 0].contiguous(), projection.contiguous(), padding


def run(backend, source, depth, K, T, padding, kwargs, weight):
    """(warped, valid, grads of (weight * warped).sum() w.r.t. source, depth, K, T)."""
    leaves = [x.detach().clone().requires_grad_() for x in (source, depth, K, T)]
    inputs, kwargs = (
        (on_triton_device(leaves), on_triton_device(kwargs))
        if backend == "triton"
        else (leaves, kwargs)
    )
    warped, valid = ops.backproject_warp(*inputs, padding=padding, backend=backend, **kwargs)
    warped, valid = warped.cpu(), valid.cpu()
    grads = torch.autograd.grad((warped * weight).sum(), leaves)
    return warped.detach(), valid, grads


def weight_like(x, seed=5):
    return torch.randn(x.shape, generator=torch.Generator().manual_seed(seed), dtype=x.dtype)


def assert_close_to_scale(actual, expected, rel, msg):
    assert actual.shape == expected.shape and actual.dtype == expected.dtype, msg
    scale = expected.abs().max().item() if expected.numel() else 0.0
    error = (actual - expected).abs().max().item() if expected.numel() else 0.0
    assert error <= rel * scale, f"{msg}: max error {error:.3g} > {rel:g} * {scale:.3g}"


@requires_cpp
@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("name", sorted(CASES))
def test_float64_matches_cpp_and_reference(name, padding):
    source, depth, K, T, kwargs = make_case(**CASES[name])
    weight = weight_like(source)
    warped, valid, grads = run("triton", source, depth, K, T, padding, kwargs, weight)
    assert warped.dtype == source.dtype and valid.dtype == torch.bool
    assert valid.shape == depth.shape
    if name == "large_motion":
        assert 0 < valid.float().mean() < 0.95  # a mix of valid and invalid points
    for backend, rtol in (("cpp", 1e-12), ("reference", 1e-10)):
        ref_warped, ref_valid, ref_grads = run(
            backend, source, depth, K, T, padding, kwargs, weight
        )
        assert torch.equal(valid, ref_valid), backend
        torch.testing.assert_close(warped, ref_warped, rtol=rtol, atol=rtol, msg=backend)
        for arg, grad, ref in zip(("source", "depth", "K", "T"), grads, ref_grads, strict=True):
            if name != "one_row" or arg == "source":  # a row without rotation moves no K, T
                assert ref.abs().sum() > 0, arg
            assert_close_to_scale(grad, ref, rtol, f"{backend} grad {arg}")


@requires_cpp
@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("name", ["basic", "large_motion", "two_blocks"])
def test_float32_matches_cpp_and_reference(name, padding):
    source, depth, K, T, kwargs = make_case(dtype=torch.float32, **CASES[name])
    weight = weight_like(source)
    warped, valid, grads = run("triton", source, depth, K, T, padding, kwargs, weight)
    assert warped.dtype == torch.float32
    for arg, grad in zip(("source", "depth"), grads, strict=False):
        assert grad.dtype == torch.float32, arg
    for backend in ("cpp", "reference"):
        ref_warped, ref_valid, ref_grads = run(
            backend, source, depth, K, T, padding, kwargs, weight
        )
        # float32 coordinates (reference) may put a point exactly on the border.
        assert (valid != ref_valid).float().mean() <= 0.01, backend
        torch.testing.assert_close(warped, ref_warped, rtol=1e-5, atol=1e-5, msg=backend)
        for arg, grad, ref in zip(("source", "depth", "K", "T"), grads, ref_grads, strict=True):
            assert_close_to_scale(grad, ref, 1e-5, f"{backend} grad {arg}")


@pytest.mark.parametrize("padding", PADDINGS)
@pytest.mark.parametrize("name", ["basic", "large_motion"])
def test_bfloat16_matches_the_float32_reference_on_the_same_inputs(name, padding):
    source, depth, _, _, kwargs = make_case(dtype=torch.bfloat16, **CASES[name])
    _, _, K, T, _ = make_case(**CASES[name])  # float64 geometry
    weight = weight_like(source)
    warped, valid, grads = run("triton", source, depth, K, T, padding, kwargs, weight)
    assert warped.dtype == torch.bfloat16 and grads[0].dtype == grads[1].dtype == torch.bfloat16
    float32 = [x.float() for x in (source, depth)]
    ref_warped, ref_valid, ref_grads = run(
        "reference", *float32, K, T, padding, kwargs, weight.float()
    )
    assert (valid != ref_valid).float().mean() <= 0.01
    # bfloat16 keeps 8 bits: the outputs' rounding is 2^-9 of their magnitude.
    torch.testing.assert_close(warped.float(), ref_warped, rtol=1e-2, atol=1e-2)
    for arg, grad, ref in zip(("source", "depth"), grads, ref_grads, strict=False):
        torch.testing.assert_close(
            grad.float(), ref, rtol=1e-2, atol=1e-2 * ref.abs().max(), msg=arg
        )
    for arg, grad, ref in zip(("K", "T"), grads[2:], ref_grads[2:], strict=True):
        assert_close_to_scale(grad, ref, 1e-4, f"grad {arg}")


@requires_cpp
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # NumPy on NaN
@pytest.mark.parametrize("padding", PADDINGS)
def test_points_behind_the_camera_and_non_finite_depths(padding):
    # A half turn about y maps (X, Y, Z) to (-X, Y, -Z): behind the camera,
    # yet sampled; batch item 1 keeps its pose. Some depths are inf, -inf, NaN.
    source, depth, K, T, kwargs = make_case(B=2, H=7, W=9, seed=6, max_translation=1.0)
    T = T.clone()
    T[0] = torch.eye(4, dtype=T.dtype)
    T[0, :3, :3] = rotation([0.0, 1.0, 0.0], math.pi)
    depth = depth.clone()
    depth[1, 0, 5, 4], depth[1, 0, 0, 0], depth[0, 0, 3, 3] = math.inf, -math.inf, math.nan
    weight = weight_like(source)
    warped, valid, grads = run("triton", source, depth, K, T, padding, kwargs, weight)
    assert not valid[0].any() and valid[1].any()
    assert not valid[1, 0, 5, 4] and (warped[1, :, 5, 4] == 0).all()
    for grad in grads:
        assert torch.isfinite(grad).all()
    assert grads[1][1, 0, 5, 4] == 0 and grads[1][0, 0, 3, 3] == 0
    ref_warped, ref_valid, ref_grads = run("cpp", source, depth, K, T, padding, kwargs, weight)
    assert torch.equal(valid, ref_valid)
    torch.testing.assert_close(warped, ref_warped, rtol=1e-12, atol=1e-12)
    for arg, grad, ref in zip(("source", "depth", "K", "T"), grads, ref_grads, strict=True):
        assert ref.abs().sum() > 0, arg
        assert_close_to_scale(grad, ref, 1e-12, f"grad {arg}")


def column_major(x):
    """The values of ``x`` [..., H, W] in a non-contiguous (transposed) layout."""
    return x.transpose(-1, -2).contiguous().transpose(-1, -2)


@requires_cpp
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_raw_ops_match_the_cpp_ops_on_strided_inputs(dtype):
    source, depth, K, T, kwargs = make_case(
        dtype=dtype, k_source=True, max_angle=0.5, noncontiguous=True
    )
    _, depth, projection, padding = raw_args(source, depth, K, T, "zeros", kwargs["K_source"])
    args = (source, column_major(depth), projection, padding)
    grad = column_major(weight_like(source, seed=9))
    assert not any(x.is_contiguous() for x in (source, args[1], grad))
    tolerance = 1e-12 if dtype == torch.float64 else 1e-5
    warped, valid = (x.cpu() for x in triton_op().forward(*on_triton_device(args)))
    expected_warped, expected_valid = torch.ops.mfdgeo.backproject_warp_forward(*args)
    assert warped.is_contiguous() and torch.equal(valid, expected_valid)
    torch.testing.assert_close(warped, expected_warped, rtol=tolerance, atol=tolerance)
    results = [x.cpu() for x in triton_op().backward(*on_triton_device((grad, *args)))]
    expected = torch.ops.mfdgeo.backproject_warp_backward(grad, *args)
    for name, result, ref in zip(("source", "depth", "projection"), results, expected, strict=True):
        assert result.shape == ref.shape and result.dtype == ref.dtype, name
        assert result.is_contiguous(), name
        assert_close_to_scale(result, ref, tolerance, name)
    # Row 3 (the source depth z) only selects `valid`: no gradient, as in C++.
    assert (results[2][:, 3] == 0).all() and (expected[2][:, 3] == 0).all()
    assert (results[2][:, :3] != 0).all()


@requires_cpp
@pytest.mark.parametrize(
    "shape",
    [(0, 3, 6, 8), (2, 0, 5, 6), (2, 3, 0, 6), (2, 3, 5, 0)],
    ids=["B=0", "C=0", "H=0", "W=0"],
)
def test_empty_inputs_give_the_cpp_ops_results(shape):
    B, C, H, W = shape
    source = torch.randn(shape, dtype=torch.float64)
    depth = torch.rand(B, H, W, dtype=torch.float64) + 1
    K = torch.tensor([[5.0, 0, 2.5], [0, 5, 2], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    projection = projection_matrices(
        "test", K, K[:, None], torch.eye(4).expand(B, 1, 4, 4).double()
    )
    args = (source, depth, projection[:, 0].contiguous(), "border")
    outputs = tuple(x.cpu() for x in triton_op().forward(*on_triton_device(args)))
    expected = torch.ops.mfdgeo.backproject_warp_forward(*args)
    grad = torch.randn(shape, dtype=torch.float64)
    outputs += tuple(x.cpu() for x in triton_op().backward(*on_triton_device((grad, *args))))
    expected += torch.ops.mfdgeo.backproject_warp_backward(grad, *args)
    for output, ref in zip(outputs, expected, strict=True):
        assert output.shape == ref.shape and output.dtype == ref.dtype
    assert torch.equal(outputs[1], expected[1])  # valid, computed even without channels
    for output, ref in zip(outputs[2:], expected[2:], strict=True):
        torch.testing.assert_close(output, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_backward_is_bitwise_deterministic(dtype):
    # A zoom out: many target pixels share each source pixel's taps.
    source, depth, K, T, _ = make_case(dtype=dtype, H=13, W=17, max_angle=0.3)
    T = T.clone()
    T[:, 2, 3] = 8.0
    args = on_triton_device(raw_args(source, depth, K, T, "border"))
    grad = on_triton_device(weight_like(source, seed=3))
    first = triton_op().backward(grad, *args)
    second = triton_op().backward(grad, *args)
    for a, b in zip(first, second, strict=True):
        assert a.abs().sum() > 0
        assert torch.equal(a.view(torch.uint8), b.view(torch.uint8))


def test_bad_inputs_raise_value_errors_naming_the_argument():
    source, depth, K, T, _ = make_case(B=2, C=3, H=6, W=8)
    source, depth, projection, padding = on_triton_device(raw_args(source, depth, K, T, "border"))
    op = triton_op()
    with pytest.raises(ValueError, match="'depth'"):
        op.forward(source, depth[:, :-1], projection, padding)
    with pytest.raises(ValueError, match="'depth'"):
        op.forward(source, depth.float(), projection, padding)
    with pytest.raises(ValueError, match="'projection'"):
        op.forward(source, depth, projection.float(), padding)
    with pytest.raises(ValueError, match="'source'"):
        op.forward(source[0], depth, projection, padding)
    with pytest.raises(ValueError, match="'source'"):
        op.forward(source.to(torch.int32), depth.to(torch.int32), projection, padding)
    with pytest.raises(ValueError, match="'padding'"):
        op.forward(source, depth, projection, "reflection")
    with pytest.raises(ValueError, match="'grad_warped'"):
        op.backward(source[:, :2], source, depth, projection, padding)
    with pytest.raises(ValueError, match="'grad_warped'"):
        op.backward(source.float(), source, depth, projection, padding)


@settings(max_examples=6)
@given(
    seed=st.integers(0, 2**16),
    depth=st.floats(0.05, 500.0),
    padding=st.sampled_from(PADDINGS),
)
def test_identity_pose_reproduces_the_source(seed, depth, padding):
    source, _, K, _, _ = make_case(B=2, seed=seed)
    B, _, H, W = source.shape
    T = torch.eye(4, dtype=torch.float64).expand(B, 4, 4)
    depth_map = torch.full((B, 1, H, W), depth, dtype=torch.float64)
    inputs = on_triton_device([source, depth_map, K, T])
    warped, valid = (
        x.cpu() for x in ops.backproject_warp(*inputs, padding=padding, backend="triton")
    )
    # Row and column 0 land within rounding of the border (K K^-1 is not
    # exactly the identity), so only the interior is certainly valid.
    assert valid[..., 1:-1, 1:-1].all()
    # x = u d / (d + 1e-7) moves a sample by at most 1e-7 / d * (W - 1) pixels.
    shift = 1e-7 / depth * max(W - 1, H - 1)
    step = max(source.diff(dim=-1).abs().max(), source.diff(dim=-2).abs().max())
    interior = (warped - source)[..., 1:-1, 1:-1]
    assert interior.abs().max() <= 2 * shift * step + 1e-12
