"""The cost volume's gradients with respect to its geometry (K, K_source, T and
the depth bins), asked for by ``requires_grad`` as torch asks for any: every
backend (the C++ kernel, the reference, the chunked path) in float64 against
finite differences and against each other, determinism, and nothing extra
when no geometry tensor requires a gradient."""

import pytest
import torch
from helpers import requires_cpp

import mfdgeo.ops as ops
from mfdgeo.ops import _cost_volume_chunked, reference

B, S, C, H, W = 1, 2, 2, 7, 9


def geometry(seed: int = 0):
    """Features and a geometry whose matches all fall inside the image, none
    on a pixel's edge: the cost is smooth there, finite differences apply."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, C, H, W, generator=g, dtype=torch.float64)
    sources = torch.rand(B, S, C, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[[6.0, 0.0, 4.1], [0.0, 5.5, 3.2], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(B, S, 1, 1)
    T[..., 0, 3] = torch.tensor([0.13, -0.11], dtype=torch.float64)
    T[..., 2, 3] = 0.05
    T[:, 1, 0, 1], T[:, 1, 1, 0] = 0.02, -0.02  # a small rotation of the second view
    bins = torch.tensor([[2.3, 3.7, 5.9]], dtype=torch.float64)
    return target, sources, K, T, bins


BACKENDS = [pytest.param("cpp", marks=requires_cpp), "reference", "chunked"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("rules", ["mfdgeo", "manydepth"])
def test_gradcheck_in_every_input(backend, rules):
    inputs = [x.requires_grad_() for x in geometry()]

    def cost(target, sources, K, T, bins):
        return ops.cost_volume(
            target, sources, K, T, bins, border=0, rules=rules, backend=backend, chunk_bins=2
        )[0]

    assert torch.autograd.gradcheck(cost, inputs, eps=1e-6, atol=1e-7, rtol=1e-4)


def test_a_separate_source_camera_and_shared_bins_get_their_gradients():
    target, sources, K, T, bins = geometry(1)
    K_source = (K[:, None].repeat(1, S, 1, 1) * 1.03).requires_grad_()
    shared = bins[0].clone().requires_grad_()  # [D], expanded to the batch inside

    def cost(K_source, shared):
        return ops.cost_volume(
            target, sources, K, T, shared, K_source=K_source, border=0, backend="chunked",
            chunk_bins=1,
        )[0]  # fmt: skip

    assert torch.autograd.gradcheck(cost, (K_source, shared), eps=1e-6, atol=1e-7, rtol=1e-4)


def test_the_chunked_gradients_are_the_references():
    inputs = [x.requires_grad_() for x in geometry(2)]
    grads = {}
    for backend in ("reference", "chunked"):
        cost = ops.cost_volume(*inputs, border=0, backend=backend, chunk_bins=2)[0]
        grads[backend] = torch.autograd.grad((cost * cost).sum(), inputs)
    for a, b in zip(grads["reference"], grads["chunked"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert grads["chunked"][3].abs().max() > 1e-3 and grads["chunked"][4].abs().max() > 1e-3


@requires_cpp
@pytest.mark.parametrize("rules", ["mfdgeo", "manydepth"])
def test_the_kernels_geometry_gradients_are_the_references_and_deterministic(rules):
    """At a size where the kernel splits the rows between threads: the same
    gradients as the reference, bit for bit from one run to the next and
    with 1 or 2 threads."""
    g = torch.Generator().manual_seed(5)
    target = torch.rand(2, 4, 12, 20, generator=g, dtype=torch.float64)
    sources = torch.rand(2, 2, 4, 12, 20, generator=g, dtype=torch.float64)
    K = torch.tensor([[[14.0, 0.0, 9.7], [0.0, 13.0, 5.6], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(2, 2, 1, 1)
    T[..., 0, 3] = torch.tensor([[0.2, -0.15], [0.1, 0.25]], dtype=torch.float64)
    T[..., 2, 3] = 0.1
    bins = torch.linspace(1.5, 9.0, 6, dtype=torch.float64)
    inputs = [K.expand(2, 3, 3).clone(), T, bins]
    grads = {}
    threads = torch.get_num_threads()
    try:
        for name, backend, count in (("cpp1", "cpp", 1), ("cpp2", "cpp", 2), ("again", "cpp", 2),
                                     ("reference", "reference", 1)):  # fmt: skip
            torch.set_num_threads(count)
            leaves = [x.clone().requires_grad_() for x in inputs]
            cost = ops.cost_volume(target, sources, *leaves, rules=rules, backend=backend)[0]
            grads[name] = torch.autograd.grad((cost * cost).sum(), leaves)
    finally:
        torch.set_num_threads(threads)
    for a, b, c, ref in zip(grads["cpp1"], grads["cpp2"], grads["again"], grads["reference"],
                            strict=True):  # fmt: skip
        assert torch.equal(a, b) and torch.equal(b, c)
        torch.testing.assert_close(a, ref, rtol=1e-9, atol=1e-11)
    assert all(x.abs().max() > 1e-3 for x in grads["cpp1"])


@requires_cpp
def test_without_a_geometry_gradient_the_kernels_own_autograd_runs(monkeypatch):
    from mfdgeo.ops import _cost_volume

    calls = []
    real = _cost_volume.KernelCostVolume.apply
    monkeypatch.setattr(
        _cost_volume.KernelCostVolume, "apply", lambda *a: calls.append(1) or real(*a)
    )
    target, sources, K, T, bins = geometry(3)
    sources.requires_grad_()
    ops.cost_volume(target, sources, K, T, bins, backend="cpp")[0].sum().backward()
    assert not calls and sources.grad is not None
    T.requires_grad_()
    ops.cost_volume(target, sources, K, T, bins, backend="cpp")[0].sum().backward()
    assert calls == [1] and T.grad is not None


def test_nothing_about_the_geometry_is_differentiated_unless_asked(monkeypatch):
    """The chunked backward recomputes each chunk with autograd tracking only
    the inputs that require a gradient."""
    target, sources, K, T, bins = geometry(4)
    target.requires_grad_()
    seen = []
    real = reference.cost_volume_validated

    def recording(*args):
        seen.append([x.requires_grad for x in args[:6]])
        return real(*args)

    monkeypatch.setattr(_cost_volume_chunked.reference, "cost_volume_validated", recording)
    cost = ops.cost_volume(target, sources, K, T, bins, backend="chunked", chunk_bins=2)[0]
    cost.sum().backward()
    assert len(seen) == 4  # two chunks forward, two recomputed in backward
    assert all(flags == [True, False, False, False, False, False] for flags in seen)
    assert K.grad is None and T.grad is None and bins.grad is None
