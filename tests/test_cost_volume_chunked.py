"""The cost volume's memory-lean path (backend="chunked", the default where no
kernel runs): the plain reference's values and gradients, for chunk sizes
that do and do not divide the bins, both matching rules, several views; a
float64 gradcheck; the automatic choice; ops.use_backend."""

import pytest
import torch
from helpers import assert_backends_agree_in_gradient
from helpers import cost_volume_case as make_case

import mfdgeo.ops as ops
from mfdgeo.ops import _cost_volume_chunked

CASES = {
    "basic": {},
    "three_views": {"S": 3, "D": 11},
    "per_batch_bins_k_source": {"B": 3, "S": 2, "per_batch_bins": True, "k_source": True},
    "large_motion": {"S": 2, "max_angle": 0.6, "max_translation": 3.0},
    "noncontiguous": {"S": 2, "noncontiguous": True},
}


@pytest.mark.parametrize("rules", ["mfdgeo", "manydepth"])
@pytest.mark.parametrize("chunk_bins", [1, 3, 8, 100])
@pytest.mark.parametrize("name", sorted(CASES))
def test_values_equal_the_reference(name, chunk_bins, rules):
    target, sources, K, T, bins, kwargs = make_case(**CASES[name])
    cost, count = ops.cost_volume(
        target, sources, K, T, bins, backend="chunked", chunk_bins=chunk_bins, rules=rules, **kwargs
    )
    ref_cost, ref_count = ops.cost_volume(
        target, sources, K, T, bins, backend="reference", rules=rules, **kwargs
    )
    assert torch.equal(count, ref_count)
    torch.testing.assert_close(cost, ref_cost, rtol=1e-12, atol=1e-14)
    assert 0 < (count > 0).float().mean() < 1  # valid and invalid matches alike


@pytest.mark.parametrize("chunk_bins", [1, 3, 100])
@pytest.mark.parametrize("name", ["basic", "per_batch_bins_k_source", "noncontiguous"])
def test_gradients_equal_the_reference(name, chunk_bins):
    target, sources, K, T, bins, kwargs = make_case(**CASES[name])
    weight = None

    def loss(t, s, backend):
        nonlocal weight
        extra = {"chunk_bins": chunk_bins} if backend == "chunked" else {}
        cost, _ = ops.cost_volume(t, s, K, T, bins, backend=backend, **kwargs, **extra)
        if weight is None:
            weight = torch.randn(
                cost.shape, generator=torch.Generator().manual_seed(1), dtype=cost.dtype
            )
        return (cost * weight).sum()

    assert_backends_agree_in_gradient(
        loss, (target, sources), rtol=1e-10, atol=1e-12, backends=("chunked", "reference")
    )


def test_gradcheck_float64():
    target, sources, K, T, bins, kwargs = make_case(B=1, S=2, C=2, H=6, W=7, D=5)
    target.requires_grad_(True)
    sources.requires_grad_(True)

    def f(t, s):
        return ops.cost_volume(t, s, K, T, bins, backend="chunked", chunk_bins=2, **kwargs)[0]

    assert torch.autograd.gradcheck(f, (target, sources))


def test_gradient_into_the_target_only():
    target, sources, K, T, bins, kwargs = make_case()
    target.requires_grad_(True)
    cost, _ = ops.cost_volume(
        target, sources, K, T, bins, backend="chunked", chunk_bins=3, **kwargs
    )
    (grad,) = torch.autograd.grad(cost.sum(), target)
    ref = target.detach().requires_grad_(True)
    (expected,) = torch.autograd.grad(
        ops.cost_volume(ref, sources, K, T, bins, backend="reference", **kwargs)[0].sum(), ref
    )
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-14)
    assert sources.grad is None


def test_auto_uses_the_chunked_path_where_no_kernel_runs(monkeypatch):
    calls = []
    original = _cost_volume_chunked.ChunkedCostVolume.apply
    monkeypatch.setattr(
        _cost_volume_chunked.ChunkedCostVolume, "apply", lambda *a: calls.append(1) or original(*a)
    )
    target, sources, K, T, bins, kwargs = make_case()
    # bfloat16 has no kernel on CPU (as CUDA tensors have none): chunked.
    half = [x.to(torch.bfloat16) for x in (target, sources)]
    cost, _ = ops.cost_volume(*half, K.float(), T.float(), bins.float(), **kwargs)
    assert calls and cost.dtype == torch.bfloat16
    ref, _ = ops.cost_volume(
        *half, K.float(), T.float(), bins.float(), backend="reference", **kwargs
    )
    assert torch.equal(cost, ref)
    calls.clear()
    with ops.use_backend("reference"):  # ManyDepth's formulation: the plain reference
        ops.cost_volume(*half, K.float(), T.float(), bins.float(), **kwargs)
    assert not calls


def test_chunk_bins_is_checked():
    target, sources, K, T, bins, kwargs = make_case()
    with pytest.raises(ValueError, match="chunk_bins"):
        ops.cost_volume(target, sources, K, T, bins, backend="chunked", chunk_bins=0, **kwargs)


@pytest.mark.requires_cpp
def test_use_backend_routes_auto_calls_only():
    x = torch.rand(1, 3, 8, 9, dtype=torch.float64)
    y = torch.rand(1, 3, 8, 9, dtype=torch.float64)
    with ops.use_backend("reference"):
        assert ops._backend.choose_backend("ssim", "auto", x) == "reference"
        assert ops._backend.choose_backend("ssim", "cpp", x) == "cpp"
        torch.testing.assert_close(ops.ssim(x, y), ops.reference.ssim(x, y), rtol=0, atol=0)
    assert ops._backend.choose_backend("ssim", "auto", x) == "cpp"
    with pytest.raises(ValueError, match="use_backend: argument 'backend'"):
        with ops.use_backend("fast"):
            pass
