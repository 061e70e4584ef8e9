"""ssim and photometric_error: C++ kernels against the references (Monodepth2's
SSIM module and its reprojection loss), gradients, properties, registration,
input checks."""

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import mfdgeo.ops as ops

pytestmark = pytest.mark.requires_cpp

SHAPES = {
    "basic": (2, 3, 9, 13),
    "two_by_two": (1, 2, 2, 2),
    "two_rows": (2, 1, 2, 7),
    "two_columns": (1, 3, 6, 2),
    "odd": (3, 5, 7, 11),
    "one_channel": (2, 1, 12, 5),
    "empty_batch": (0, 3, 6, 8),
}


def images(shape, dtype=torch.float64, seed=0, noncontiguous=False):
    """Two random images of `shape` ([B, C, H, W]), optionally channel-strided."""
    g = torch.Generator().manual_seed(seed)
    B, C, H, W = shape

    def make():
        if noncontiguous:
            wide = torch.rand(B, H, W, 2 * C, generator=g, dtype=dtype)
            return wide[..., ::2].permute(0, 3, 1, 2)
        return torch.rand(B, C, H, W, generator=g, dtype=dtype)

    return make(), make()


@pytest.mark.parametrize("noncontiguous", [False, True])
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_ssim_matches_reference(name, noncontiguous):
    x, y = images(SHAPES[name], noncontiguous=noncontiguous)
    out = ops.ssim(x, y, backend="cpp")
    assert out.shape == x.shape
    torch.testing.assert_close(out, ops.ssim(x, y, backend="reference"), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 0.85, 1.0])
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_photometric_error_matches_reference(name, alpha):
    t, r = images(SHAPES[name], seed=1)
    out = ops.photometric_error(t, r, alpha, backend="cpp")
    assert out.shape == (t.shape[0], 1, *t.shape[2:])
    ref = ops.photometric_error(t, r, alpha, backend="reference")
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)


def test_float32_matches_float64_reference():
    x, y = images((2, 3, 24, 40), dtype=torch.float32)
    out = ops.ssim(x, y, backend="cpp")
    assert out.dtype == torch.float32
    torch.testing.assert_close(
        out.double(), ops.ssim(x.double(), y.double(), backend="reference"), rtol=1e-4, atol=1e-5
    )
    err = ops.photometric_error(x, y, backend="cpp")
    ref = ops.photometric_error(x.double(), y.double(), backend="reference")
    torch.testing.assert_close(err.double(), ref, rtol=1e-4, atol=1e-5)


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
    err_weight = weight[:, :1]
    results = {}
    for backend in ("cpp", "reference"):
        a, b = x.clone().requires_grad_(), y.clone().requires_grad_()
        g_ssim = torch.autograd.grad((ops.ssim(a, b, backend=backend) * weight).sum(), (a, b))
        err = ops.photometric_error(a, b, 0.85, backend=backend)
        g_err = torch.autograd.grad((err * err_weight).sum(), (a, b))
        results[backend] = g_ssim + g_err
    for cpp, ref in zip(results["cpp"], results["reference"], strict=True):
        assert cpp.abs().sum() > 0
        torch.testing.assert_close(cpp, ref, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("backend", ["cpp", "reference"])
def test_gradcheck(backend):
    x, y = images((2, 2, 5, 6), seed=4)
    inputs = (x.requires_grad_(), y.requires_grad_())
    assert torch.autograd.gradcheck(lambda a, b: ops.ssim(a, b, backend=backend), inputs, atol=1e-8)
    assert torch.autograd.gradcheck(
        lambda a, b: ops.photometric_error(a, b, 0.7, backend=backend), inputs, atol=1e-8
    )


@given(seed=st.integers(0, 2**16), H=st.integers(2, 9), W=st.integers(2, 9), C=st.integers(1, 3))
def test_ssim_of_an_image_with_itself_is_zero(seed, H, W, C):
    x, _ = images((2, C, H, W), seed=seed)
    for backend in ("cpp", "reference"):
        assert torch.equal(ops.ssim(x, x, backend=backend), torch.zeros_like(x))
        assert torch.equal(
            ops.photometric_error(x, x, backend=backend), torch.zeros(2, 1, H, W, dtype=x.dtype)
        )


@given(seed=st.integers(0, 2**16), H=st.integers(2, 9), W=st.integers(2, 9))
def test_ssim_is_symmetric_and_bounded(seed, H, W):
    x, y = images((2, 3, H, W), seed=seed)
    y = y * 4 - 2  # also outside [0, 1], so the clamp engages
    out = ops.ssim(x, y, backend="cpp")
    assert torch.equal(out, ops.ssim(y, x, backend="cpp"))
    assert (out >= 0).all() and (out <= 1).all()


@given(seed=st.integers(0, 2**16), alpha=st.floats(0.0, 1.0))
def test_photometric_error_is_the_composition_of_its_parts(seed, alpha):
    t, r = images((2, 3, 6, 7), seed=seed)
    expected = alpha * ops.ssim(t, r).mean(1, keepdim=True) + (1 - alpha) * (t - r).abs().mean(
        1, keepdim=True
    )
    torch.testing.assert_close(ops.photometric_error(t, r, alpha), expected, rtol=1e-12, atol=1e-14)


def test_backward_is_bitwise_deterministic():
    x, y = images((2, 3, 32, 48), dtype=torch.float32)
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = []
        for _ in range(2):
            a, b = x.clone().requires_grad_(), y.clone().requires_grad_()
            (ops.ssim(a, b).sum() + ops.photometric_error(a, b).sum()).backward()
            runs.append((a.grad, b.grad))
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


def test_opcheck():
    for requires_grad in (False, True):
        x, y = (t.requires_grad_(requires_grad) for t in images((2, 2, 5, 6)))
        torch.library.opcheck(torch.ops.mfdgeo.ssim_forward.default, (x, y))
        torch.library.opcheck(torch.ops.mfdgeo.photometric_error_forward.default, (x, y, 0.85))
    x, y = images((2, 2, 5, 6))
    torch.library.opcheck(torch.ops.mfdgeo.ssim_backward.default, (torch.randn_like(x), x, y))
    torch.library.opcheck(
        torch.ops.mfdgeo.photometric_error_backward.default,
        (torch.randn_like(x[:, :1]), x, y, 0.85),
    )


def test_torch_compile_fullgraph():
    x, y = images((2, 3, 6, 7))

    def loss(a, b):
        return ops.photometric_error(a, b).sum() + ops.ssim(a, b).mean()

    compiled = torch.compile(loss, fullgraph=True, backend="aot_eager")
    results = []
    for fn in (loss, compiled):
        a, b = x.clone().requires_grad_(), y.clone().requires_grad_()
        value = fn(a, b)
        value.backward()
        results.append((value, a.grad, b.grad))
    for eager, traced in zip(*results, strict=True):
        torch.testing.assert_close(traced, eager, rtol=1e-12, atol=1e-12)


BAD = [
    ("ssim", {"x": torch.rand(3, 4, 5)}, "x", "[B, C, H, W]", "[3, 4, 5]"),
    ("ssim", {"y": torch.rand(2, 3, 4, 6)}, "y", "[2, 3, 4, 5]", "[2, 3, 4, 6]"),
    (
        "ssim",
        {"x": torch.rand(2, 3, 1, 5), "y": torch.rand(2, 3, 1, 5)},
        "x",
        "H >= 2 and W >= 2",
        "[2, 3, 1, 5]",
    ),
    ("ssim", {"y": torch.rand(2, 3, 4, 5, dtype=torch.float64)}, "y", "dtype", "torch.float64"),
    ("ssim", {"x": torch.randint(0, 5, (2, 3, 4, 5))}, "x", "floating", "torch.int64"),
    (
        "photometric_error",
        {"x": torch.rand(2, 3, 4, 1), "y": torch.rand(2, 3, 4, 1)},
        "target",
        "W >= 2",
        "[2, 3, 4, 1]",
    ),
    (
        "photometric_error",
        {"y": torch.rand(2, 1, 4, 5)},
        "reconstructed",
        "[2, 3, 4, 5]",
        "[2, 1, 4, 5]",
    ),
    ("photometric_error", {"alpha": 1.5}, "alpha", "[0, 1]", "1.5"),
    ("photometric_error", {"alpha": "0.85"}, "alpha", "[0, 1]", "'0.85'"),
    ("photometric_error", {"backend": "fast"}, "backend", "one of", "'fast'"),
]


@pytest.mark.parametrize(
    "op,changes,name,expected,got", BAD, ids=[f"{b[0]}-{b[2]}-{i}" for i, b in enumerate(BAD)]
)
def test_bad_input_raises_value_error_naming_the_argument(op, changes, name, expected, got):
    args = {"x": torch.rand(2, 3, 4, 5), "y": torch.rand(2, 3, 4, 5), **changes}
    fn = getattr(ops, op)
    with pytest.raises(ValueError) as info:
        fn(args.pop("x"), args.pop("y"), **args)
    message = str(info.value)
    assert f"'{name}'" in message and expected in message and got in message


@pytest.mark.parametrize(
    "call,name",
    [
        (
            lambda: torch.ops.mfdgeo.ssim_forward(torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 6)),
            "y",
        ),
        (
            lambda: torch.ops.mfdgeo.ssim_forward(torch.rand(2, 3, 1, 5), torch.rand(2, 3, 1, 5)),
            "x",
        ),
        (
            lambda: torch.ops.mfdgeo.ssim_backward(
                torch.rand(2, 3, 4, 4), torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 5)
            ),
            "grad_loss",
        ),
        (
            lambda: torch.ops.mfdgeo.photometric_error_forward(
                torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 5).double(), 0.85
            ),
            "reconstructed",
        ),
        (
            lambda: torch.ops.mfdgeo.photometric_error_backward(
                torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 5), torch.rand(2, 3, 4, 5), 0.85
            ),
            "grad_error",
        ),
    ],
)
def test_direct_op_calls_are_checked_in_cpp(call, name):
    with pytest.raises(ValueError, match=f"'{name}'"):
        call()
