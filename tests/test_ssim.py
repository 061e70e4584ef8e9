"""ssim: the C++ kernel against the reference (Monodepth2's SSIM module) on many
shapes, gradients against the reference, properties. The contracts every op
keeps (opcheck, torch.compile, gradcheck, determinism, float32, input checks)
are in test_op_contracts.py; photometric_error is in test_photometric_error.py."""

import pytest
import torch
from helpers import IMAGE_SHAPES as SHAPES
from helpers import assert_backends_agree_in_gradient, images
from hypothesis import given
from hypothesis import strategies as st

import mfdgeo.ops as ops

pytestmark = pytest.mark.requires_cpp


@pytest.mark.parametrize("noncontiguous", [False, True])
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_ssim_matches_reference(name, noncontiguous):
    x, y = images(SHAPES[name], noncontiguous=noncontiguous)
    out = ops.ssim(x, y, backend="cpp")
    assert out.shape == x.shape
    torch.testing.assert_close(out, ops.ssim(x, y, backend="reference"), rtol=1e-10, atol=1e-12)


def test_images_with_structure_match_reference_in_float32():
    # Smooth images (a real photo's regime) where sigma = E[x^2] - mu^2 is small
    # and cancellation is at its worst.
    v, u = torch.meshgrid(torch.linspace(0, 1, 32), torch.linspace(0, 1, 48), indexing="ij")
    x = (0.5 + 0.3 * torch.sin(6 * u + 3 * v))[None, None].repeat(1, 3, 1, 1)
    y = x + 0.02 * torch.cos(20 * u)[None, None]
    out = ops.ssim(x, y, backend="cpp")
    ref = ops.ssim(x.double(), y.double(), backend="reference")
    torch.testing.assert_close(out.double(), ref, rtol=1e-3, atol=2e-4)


@pytest.mark.parametrize("name", ["basic", "odd", "two_by_two"])
def test_gradients_match_reference(name):
    x, y = images(SHAPES[name], seed=2)
    weight = torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=x.dtype)
    assert_backends_agree_in_gradient(
        lambda a, b, backend: (ops.ssim(a, b, backend=backend) * weight).sum(),
        (x, y),
        rtol=1e-9,
        atol=1e-11,
    )


@given(seed=st.integers(0, 2**16), H=st.integers(2, 9), W=st.integers(2, 9), C=st.integers(1, 3))
def test_ssim_of_an_image_with_itself_is_zero(seed, H, W, C):
    x, _ = images((2, C, H, W), seed=seed)
    for backend in ("cpp", "reference"):
        assert torch.equal(ops.ssim(x, x, backend=backend), torch.zeros_like(x))


@given(seed=st.integers(0, 2**16), H=st.integers(2, 9), W=st.integers(2, 9))
def test_ssim_is_symmetric_and_bounded(seed, H, W):
    x, y = images((2, 3, H, W), seed=seed)
    y = y * 4 - 2  # also outside [0, 1], so the clamp engages
    out = ops.ssim(x, y, backend="cpp")
    assert torch.equal(out, ops.ssim(y, x, backend="cpp"))
    assert (out >= 0).all() and (out <= 1).all()
