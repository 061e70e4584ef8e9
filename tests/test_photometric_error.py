"""photometric_error: the C++ kernel against the reference (Monodepth2's
compute_reprojection_loss) on many shapes and weights, gradients against the
reference, properties. The contracts every op keeps (opcheck, torch.compile,
gradcheck, determinism, float32, input checks, alpha outside [0, 1]) are in
test_op_contracts.py."""

import pytest
import torch
from helpers import IMAGE_SHAPES as SHAPES
from helpers import assert_backends_agree_in_gradient, images
from hypothesis import given
from hypothesis import strategies as st

import mfdgeo.ops as ops

pytestmark = pytest.mark.requires_cpp


@pytest.mark.parametrize("alpha", [0.0, 0.85, 1.0])
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_photometric_error_matches_reference(name, alpha):
    t, r = images(SHAPES[name], seed=1)
    out = ops.photometric_error(t, r, alpha, backend="cpp")
    assert out.shape == (t.shape[0], 1, *t.shape[2:])
    ref = ops.photometric_error(t, r, alpha, backend="reference")
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", ["basic", "odd", "two_by_two"])
def test_noncontiguous_inputs_match_reference(name):
    t, r = images(SHAPES[name], seed=8, noncontiguous=True)
    out = ops.photometric_error(t, r, backend="cpp")
    ref = ops.photometric_error(t.contiguous(), r.contiguous(), backend="reference")
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 0.85, 1.0])
@pytest.mark.parametrize("name", ["basic", "odd", "two_by_two"])
def test_gradients_match_reference(name, alpha):
    x, y = images(SHAPES[name], seed=2)
    weight = torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=x.dtype)
    err_weight = weight[:, :1]
    assert_backends_agree_in_gradient(
        lambda a, b, backend: (
            ops.photometric_error(a, b, alpha, backend=backend) * err_weight
        ).sum(),
        (x, y),
        rtol=1e-9,
        atol=1e-11,
    )


@given(seed=st.integers(0, 2**16), H=st.integers(2, 9), W=st.integers(2, 9), C=st.integers(1, 3))
def test_error_of_an_image_with_itself_is_zero(seed, H, W, C):
    x, _ = images((2, C, H, W), seed=seed)
    for backend in ("cpp", "reference"):
        assert torch.equal(
            ops.photometric_error(x, x, backend=backend), torch.zeros(2, 1, H, W, dtype=x.dtype)
        )


@given(seed=st.integers(0, 2**16), alpha=st.floats(0.0, 1.0))
def test_photometric_error_is_the_composition_of_its_parts(seed, alpha):
    t, r = images((2, 3, 6, 7), seed=seed)
    expected = alpha * ops.ssim(t, r).mean(1, keepdim=True) + (1 - alpha) * (t - r).abs().mean(
        1, keepdim=True
    )
    torch.testing.assert_close(ops.photometric_error(t, r, alpha), expected, rtol=1e-12, atol=1e-14)
