"""The cost volume's gradients with respect to its geometry (K, K_source, T and
the depth bins), asked for by ``requires_grad`` as torch asks for any: the
reference and the chunked path in float64 against finite differences, the
``"auto"`` backend's routing, the C++ backend's refusal, and nothing extra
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


@pytest.mark.parametrize("backend", ["reference", "chunked"])  # "auto" is "chunked" here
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
def test_auto_takes_the_chunked_path_for_geometry_gradients_and_cpp_refuses():
    target, sources, K, T, bins = geometry(3)
    T.requires_grad_()
    with pytest.raises(ValueError, match="backend 'cpp' has no gradient with respect to K, T"):
        ops.cost_volume(target, sources, K, T, bins, backend="cpp")
    cost, count = ops.cost_volume(target, sources, K, T, bins)
    kernel, kernel_count = ops.cost_volume(target, sources, K, T.detach(), bins, backend="cpp")
    torch.testing.assert_close(cost, kernel, rtol=1e-12, atol=1e-12)
    assert torch.equal(count, kernel_count)
    (grad,) = torch.autograd.grad(cost.sum(), T)
    (expected,) = torch.autograd.grad(
        reference.cost_volume(target, sources, K, T, bins)[0].sum(), T
    )
    torch.testing.assert_close(grad, expected)
    with torch.no_grad():  # no gradient asked for: the kernel runs, T or not
        torch.testing.assert_close(ops.cost_volume(target, sources, K, T, bins)[0], kernel)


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
