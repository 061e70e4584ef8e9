"""The Triton kernels of ssim and photometric_error (mfdgeo/ops/_triton/ssim.py,
photometric_error.py) against the reference and the C++ kernels: values and
both gradients in float64, float32 and bfloat16, on the sizes where the
reflection's multiplicities are hardest (2 x 2, 2 x N, 3 x 3, 3 x 2), odd
sizes and images of several tiles; non-contiguous inputs; the exact
identities ssim(x, x) == 0 and ssim(x, y) == ssim(y, x); the clamp; bitwise
determinism; the raw launchers' input checks.

On CPU tensors the kernels run in Triton's interpreter (TRITON_INTERPRET=1,
set by conftest.py), one Python call per program: the images are tiny. With
MFDGEO_TRITON_DEVICE=cuda the Triton side runs on the GPU (helpers.TRITON_DEVICE)
and is compared with the CPU's C++ kernel and reference the same way."""

import pytest
import torch
from helpers import IMAGE_SHAPES, TRITON_DEVICE, images, on_triton_device, requires_cpp

import mfdgeo.ops as ops
from mfdgeo.ops._triton import photometric_error as pe_kernels
from mfdgeo.ops._triton import ssim as ssim_kernels

# [B, C, H, W]: the reflection's edge cases, an odd size, one of 2 x 2 tiles
# (ssim.tiles(9, 70) is 8 x 64) and an empty batch.
SHAPES = {
    "two_by_two": IMAGE_SHAPES["two_by_two"],
    "two_rows": IMAGE_SHAPES["two_rows"],
    "two_columns": IMAGE_SHAPES["two_columns"],
    "three_by_three": (1, 2, 3, 3),
    "three_by_two": (2, 1, 3, 2),
    "odd": (2, 1, 5, 11),
    "tiles": (1, 1, 9, 70),
    "empty_batch": IMAGE_SHAPES["empty_batch"],
}
assert ssim_kernels.tiles(9, 70) == (8, 64)


def ssim_call(x, y, backend):
    return ops.ssim(x, y, backend=backend)


def pe_call(alpha):
    return lambda t, r, backend: ops.photometric_error(t, r, alpha, backend=backend)


def value_and_grads(call, x, y, weight, backend):
    """call(x, y)'s value and the gradients of sum(value * weight) with
    respect to x and y (CPU leaves with x's and y's strides; the Triton
    backend's inputs are their copies on TRITON_DEVICE, strides kept)."""
    leaves = [t.detach().requires_grad_() for t in (x, y)]
    inputs = on_triton_device(leaves) if backend == "triton" else leaves
    out = call(*inputs, backend).cpu()
    grads = torch.autograd.grad((out * weight.to(out.dtype)).sum(), leaves)
    return [out.detach(), *grads]


def raw(function, *args):
    """A raw launcher's results on TRITON_DEVICE, back on the CPU."""
    results = function(*on_triton_device(args))
    return tuple(r.cpu() for r in results) if isinstance(results, tuple) else results.cpu()


def weight_for(call, x, seed=3):
    """A random weight of the output's shape (the loss is sum(output * weight))."""
    B, C, H, W = x.shape
    shape = (B, C, H, W) if call is ssim_call else (B, 1, H, W)
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed)).to(x.dtype)


def assert_all_close(actual, expected, rtol, atol, names=("value", "grad_x", "grad_y")):
    for name, a, e in zip(names, actual, expected, strict=True):
        assert a.shape == e.shape and a.dtype == e.dtype, name
        torch.testing.assert_close(a, e, rtol=rtol, atol=atol, msg=lambda m, n=name: f"{n}: {m}")


def assert_all_equal(actual, expected, names=("value", "grad_x", "grad_y")):
    for name, a, e in zip(names, actual, expected, strict=True):
        assert torch.equal(a, e), f"{name}: max difference {(a - e).abs().max().item():.3g}"


OPS = {"ssim": ssim_call, "photometric_error": pe_call(0.85)}


# --- values and gradients against the reference and the C++ kernel --------------------


@requires_cpp
@pytest.mark.parametrize("name", sorted(SHAPES))
@pytest.mark.parametrize("op", sorted(OPS))
def test_float64_matches_reference_and_cpp(op, name):
    x, y = images(SHAPES[name], seed=2)
    y = y * 1.5 - 0.25  # partly outside [0, 1], as reconstructions are
    call = OPS[op]
    weight = weight_for(call, x)
    triton = value_and_grads(call, x, y, weight, "triton")
    assert_all_close(triton, value_and_grads(call, x, y, weight, "reference"), 1e-10, 1e-12)
    # The same operations in the same order as the C++ kernel (csrc/ssim_window.h),
    # without FMA contraction: in the interpreter (NumPy) the bits agree too.
    assert_all_equal(triton, value_and_grads(call, x, y, weight, "cpp"))
    if x.numel():
        assert all(g.abs().sum() > 0 for g in triton[1:])


@requires_cpp
@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_photometric_error_weights(alpha):
    x, y = images((1, 2, 3, 5), seed=4)
    call = pe_call(alpha)
    weight = weight_for(call, x)
    triton = value_and_grads(call, x, y, weight, "triton")
    assert_all_close(triton, value_and_grads(call, x, y, weight, "reference"), 1e-10, 1e-12)
    assert_all_close(triton, value_and_grads(call, x, y, weight, "cpp"), 1e-12, 1e-14)


@requires_cpp
@pytest.mark.parametrize("op", sorted(OPS))
def test_float32_matches_cpp_and_float64_reference(op):
    x, y = images((1, 2, 7, 13), dtype=torch.float32, seed=5)
    call = OPS[op]
    weight = weight_for(call, x)
    triton = value_and_grads(call, x, y, weight, "triton")
    assert_all_close(triton, value_and_grads(call, x, y, weight, "cpp"), 1e-5, 1e-6)
    reference = value_and_grads(call, x.double(), y.double(), weight, "reference")
    assert_all_close(triton, [r.float() for r in reference], 1e-4, 1e-5)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("op", sorted(OPS))
def test_half_precision_matches_float32_reference(op, dtype):
    # The kernels compute in float32 from the rounded inputs and round once at
    # the end: within half an ulp of the output dtype (at most 2^-8 relative
    # for bfloat16) of the float32 reference on the same inputs, plus
    # float32's cancellation in the gradients.
    x, y = images((1, 2, 6, 9), dtype=torch.float32, seed=6)
    x, y = x.to(dtype), y.to(dtype)
    call = OPS[op]
    weight = weight_for(call, x)
    triton = value_and_grads(call, x, y, weight, "triton")
    reference = value_and_grads(call, x.float(), y.float(), weight, "reference")
    assert all(t.dtype == dtype for t in triton)
    for name, t, r in zip(("value", "grad_x", "grad_y"), triton, reference, strict=True):
        scale = r.abs().max().item()
        torch.testing.assert_close(
            t.float(), r, rtol=2**-7, atol=1e-4 * scale, msg=lambda m, n=name: f"{n}: {m}"
        )


@requires_cpp
@pytest.mark.parametrize("layout", ["channels_strided", "transposed"])
@pytest.mark.parametrize("op", sorted(OPS))
def test_noncontiguous_inputs(op, layout):
    if layout == "channels_strided":
        x, y = images((1, 2, 4, 5), seed=7, noncontiguous=True)
    else:
        x, y = (t.transpose(2, 3) for t in images((1, 2, 6, 3), seed=7))
    assert not x.is_contiguous() and not y.is_contiguous()
    call = OPS[op]
    weight = weight_for(call, x)
    triton = value_and_grads(call, x, y, weight, "triton")
    assert_all_equal(triton, value_and_grads(call, x.contiguous(), y.contiguous(), weight, "cpp"))


# --- exact properties -------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(1, 1, 2, 2), (1, 1, 3, 3), (1, 1, 2, 5), (1, 2, 7, 11)])
def test_ssim_of_an_image_with_itself_is_zero_and_ssim_is_symmetric(shape, dtype):
    x, y = images(shape, dtype=dtype, seed=sum(shape))
    x, y = on_triton_device([x, y * 4 - 2])  # y outside [0, 1] too
    assert torch.equal(ops.ssim(x, x, backend="triton"), torch.zeros_like(x))
    out = ops.ssim(x, y, backend="triton")
    assert torch.equal(out, ops.ssim(y, x, backend="triton"))
    assert (out >= 0).all() and (out <= 1).all() and (out > 0).any()
    error = ops.photometric_error(x, x, 0.85, backend="triton")
    assert torch.equal(error, torch.zeros_like(x[:, :1]))


@requires_cpp
def test_clamp_cuts_the_gradient():
    # Far from [0, 1] in float32, E[x^2] - E[x]^2 cancels: (1 - SSIM) / 2 leaves
    # [0, 1] at many pixels (the float64 reference stays inside), both ways.
    g = torch.Generator().manual_seed(0)
    x = 100 + 0.05 * torch.rand(1, 2, 5, 7, generator=g)
    y = x + 0.015 * torch.rand(1, 2, 5, 7, generator=g)
    loss = raw(ssim_kernels.forward, x, y)
    clamped_low, clamped_high = (loss == 0), (loss == 1)
    assert clamped_low.sum() >= 5 and clamped_high.sum() >= 3
    assert torch.equal(loss, torch.ops.mfdgeo.ssim_forward(x, y))
    # A clamped pixel's loss has no gradient; an unclamped one has.
    inside = ~(clamped_low | clamped_high)
    for mask, passes in ((clamped_low, False), (clamped_high, False), (inside, True)):
        index = mask.flatten().nonzero()[0, 0]
        grad = torch.zeros(loss.numel()).index_fill_(0, index, 1.0).reshape(loss.shape)
        grad_x, grad_y = raw(ssim_kernels.backward, grad, x, y)
        assert (grad_x.abs().sum() > 0) == passes and (grad_y.abs().sum() > 0) == passes
    grad = torch.randn(loss.shape, generator=g)
    triton = raw(ssim_kernels.backward, grad, x, y)
    assert_all_equal(triton, torch.ops.mfdgeo.ssim_backward(grad, x, y), ("grad_x", "grad_y"))


@pytest.mark.parametrize("op", sorted(OPS))
def test_backward_is_deterministic(op):
    x, y = images((1, 2, 5, 7), dtype=torch.float32, seed=9)
    call = OPS[op]
    weight = weight_for(call, x)
    first = value_and_grads(call, x, y, weight, "triton")
    assert_all_equal(value_and_grads(call, x, y, weight, "triton"), first)


# --- the raw launchers' checks ------------------------------------------------------------


def test_raw_ssim_rejects_bad_inputs():
    x, y = on_triton_device(images((1, 2, 4, 5), dtype=torch.float32))
    with pytest.raises(ValueError, match="argument 'x'.*H >= 2"):
        ssim_kernels.forward(x[:, :, :1], y[:, :, :1])
    with pytest.raises(ValueError, match="argument 'y'"):
        ssim_kernels.forward(x, y[:, :1])
    with pytest.raises(ValueError, match="argument 'y'.*dtype"):
        ssim_kernels.forward(x, y.double())
    with pytest.raises(ValueError, match="argument 'x'.*dtype"):
        ssim_kernels.forward(x.to(torch.int32), y.to(torch.int32))
    with pytest.raises(ValueError, match="argument 'x'"):
        ssim_kernels.forward(x[0], y[0])
    with pytest.raises(ValueError, match="argument 'grad_loss'"):
        ssim_kernels.backward(x[:, :1], x, y)
    with pytest.raises(ValueError, match="argument 'grad_loss'.*dtype"):
        ssim_kernels.backward(x.double(), x, y)


def test_raw_photometric_error_rejects_bad_inputs():
    t, r = on_triton_device(images((1, 2, 4, 5), dtype=torch.float32))
    with pytest.raises(ValueError, match="argument 'alpha'"):
        pe_kernels.forward(t, r, 1.5)
    with pytest.raises(ValueError, match="argument 'alpha'"):
        pe_kernels.backward(t[:, :1], t, r, float("nan"))
    with pytest.raises(ValueError, match="argument 'reconstructed'"):
        pe_kernels.forward(t, r[..., :4], 0.85)
    with pytest.raises(ValueError, match="argument 'target'.*channel"):
        pe_kernels.forward(t[:, :0], r[:, :0], 0.85)
    with pytest.raises(ValueError, match="argument 'grad_error'"):
        pe_kernels.backward(t, t, r, 0.85)  # [B, C, H, W], not [B, 1, H, W]
    with pytest.raises(ValueError, match="argument 'grad_error'.*dtype"):
        pe_kernels.backward(t[:, :1].double(), t, r, 0.85)
    # Empty outputs need no channel: as the C++ kernels.
    assert pe_kernels.forward(t[:0, :0], r[:0, :0], 0.85).shape == (0, 1, 4, 5)
    grads = pe_kernels.backward(t[:, :1], t[:, :0], r[:, :0], 0.85)
    assert [g.shape for g in grads] == [(1, 0, 4, 5)] * 2


@pytest.mark.skipif(TRITON_DEVICE != "cpu", reason="a CPU-only check")
def test_without_the_interpreter_cpu_tensors_are_refused(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    x, y = images((1, 2, 4, 5), dtype=torch.float32)
    with pytest.raises(ValueError, match="backend='triton' is not available: .*TRITON_INTERPRET=1"):
        ssim_kernels.forward(x, y)
    with pytest.raises(ValueError, match="backend='triton' is not available"):
        pe_kernels.backward(x[:, :1], x, y, 0.85)
