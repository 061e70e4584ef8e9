"""The cost volume's Triton kernels, run in Triton's interpreter on CPU tensors
(TRITON_INTERPRET=1, set by conftest.py): values, counts and every gradient
(features, K, K_source, T, bins) against the reference and the C++ kernel,
both matching rules, sizes that are not multiples of the blocks, strided
inputs, bfloat16, the deterministic scatter, input checks."""

import subprocess
import sys

import pytest
import torch
from helpers import (
    TRITON_DEVICE,
    assert_close_to_scale,
    cost_volume_case,
    on_triton_device,
    requires_cpp,
)

import mfdgeo.ops as ops
from mfdgeo.ops import _triton
from mfdgeo.ops._triton import common

kernels = _triton.op_module("cost_volume")

# Odd sizes: 9 columns and 5 channels fill no block (BLOCK_U, BLOCK_C >= 16).
SMALL = {"B": 2, "S": 2, "C": 5, "H": 6, "W": 9, "D": 3, "border": 1}


def with_grads(case, geometry=True):
    target, sources, K, T, bins, kwargs = case
    leaves = [target, sources] + ([K, T, bins] if geometry else [])
    if "K_source" in kwargs and geometry:
        leaves.append(kwargs["K_source"])
    copies = {id(x): x.detach().clone().requires_grad_() for x in leaves}
    args = [copies.get(id(x), x) for x in (target, sources, K, T, bins)]
    kwargs = {
        k: copies.get(id(v), v) if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()
    }
    return args, kwargs, [copies[id(x)] for x in leaves]


def volume_and_gradients(case, backend, rules="mfdgeo", geometry=True, seed=5):
    args, kwargs, leaves = with_grads(case, geometry)
    if backend == "triton":
        args, kwargs = on_triton_device(args), on_triton_device(kwargs)
    cost, count = ops.cost_volume(*args, **kwargs, rules=rules, backend=backend)
    cost, count = cost.cpu(), count.cpu()
    weight = torch.randn(cost.shape, generator=torch.Generator().manual_seed(seed))
    grads = torch.autograd.grad((cost * weight.to(cost.dtype)).sum(), leaves)
    return cost, count, grads


@pytest.mark.parametrize(
    "rules, options",
    [
        ("mfdgeo", {}),
        ("manydepth", {"k_source": True, "per_batch_bins": True}),
        ("mfdgeo", {"noncontiguous": True, "k_source": True}),
    ],
)
def test_values_and_every_gradient_match_the_reference_in_float64(rules, options):
    case = cost_volume_case(**SMALL, **options, seed=3)
    cost, count, grads = volume_and_gradients(case, "triton", rules)
    ref_cost, ref_count, ref_grads = volume_and_gradients(case, "reference", rules)
    assert torch.equal(count, ref_count) and 0 < int(count.sum()) < count.numel() * 2
    torch.testing.assert_close(cost, ref_cost, rtol=1e-10, atol=1e-12)
    for name, grad, ref in zip(
        ["target", "sources", "K", "T", "bins", "K_source"], grads, ref_grads, strict=False
    ):
        assert ref.abs().sum() > 0, name
        assert_close_to_scale(grad, ref, 1e-9, name)


@requires_cpp
@pytest.mark.parametrize("rules", ["mfdgeo", "manydepth"])
def test_float32_matches_the_cpp_kernel(rules):
    case = cost_volume_case(**SMALL, dtype=torch.float32, seed=4)
    cost, count, grads = volume_and_gradients(case, "triton", rules)
    cpp_cost, cpp_count, cpp_grads = volume_and_gradients(case, "cpp", rules)
    assert torch.equal(count, cpp_count)
    torch.testing.assert_close(cost, cpp_cost, rtol=1e-6, atol=1e-6)
    for grad, ref in zip(grads, cpp_grads, strict=True):
        assert_close_to_scale(grad, ref, 2e-5)


def test_bfloat16_accumulates_in_float32():
    """bfloat16 features against the float32 reference on the same rounded
    values: only the output's rounding (8 bits) separates them."""
    target, sources, K, T, bins, kwargs = cost_volume_case(**SMALL, seed=6)
    target, sources = target.bfloat16(), sources.bfloat16()
    case = (target, sources, K, T, bins, kwargs)
    cost, count, (g_target, g_sources) = volume_and_gradients(case, "triton", geometry=False)
    rounded = (target.float(), sources.float(), K.float(), T.float(), bins.float(), kwargs)
    ref_cost, ref_count, ref_grads = volume_and_gradients(rounded, "reference", geometry=False)
    assert cost.dtype == g_target.dtype == g_sources.dtype == torch.bfloat16
    assert torch.equal(count, ref_count)
    assert_close_to_scale(cost.float(), ref_cost, 8e-3)
    assert_close_to_scale(g_target.float(), ref_grads[0], 8e-3)
    assert_close_to_scale(g_sources.float(), ref_grads[1], 8e-3)


def test_nothing_about_the_geometry_is_computed_unless_asked(monkeypatch):
    calls = []
    gradients = kernels.gradients

    def spy(*args, features, geometry):
        calls.append((features, geometry))
        return gradients(*args, features=features, geometry=geometry)

    monkeypatch.setattr(kernels, "gradients", spy)
    case = cost_volume_case(**SMALL, seed=7)
    volume_and_gradients(case, "triton", geometry=False)
    args, kwargs, _ = with_grads(case, geometry=False)
    args[3] = args[3].detach().requires_grad_()  # only T
    cost, _ = ops.cost_volume(*on_triton_device(args), **on_triton_device(kwargs), backend="triton")
    cost.sum().backward()
    assert calls == [(True, False), (True, True)]


def test_identity_pose_on_the_same_features_costs_nothing():
    target, _, K, T, bins, kwargs = cost_volume_case(**SMALL, seed=8)
    identity = torch.eye(4, dtype=T.dtype).expand_as(T)
    sources = target[:, None].expand(-1, 2, -1, -1, -1)
    args = on_triton_device([target, sources, K, identity, bins])
    cost, count = ops.cost_volume(*args, **kwargs, backend="triton")
    # Only the 1e-7 added to p_z (Monodepth2's) moves a match, by 1e-7 * u / d px.
    assert count.sum() > 0 and cost.abs().max() < 1e-5


def test_the_scatter_is_exact_in_any_order():
    """The fixed-point sum behind every scatter: contributions added in the
    programs' order and in the reverse order give the same bits, where float
    sums in the two orders differ."""
    import triton
    import triton.language as tl

    @triton.jit
    def scatter(values, index, out, scale_ptr, n, REVERSE: tl.constexpr, BLOCK: tl.constexpr):
        program = tl.program_id(0)
        if REVERSE:
            program = tl.num_programs(0) - 1 - program
        offsets = program * BLOCK + tl.arange(0, BLOCK)
        mask = offsets < n
        value = tl.load(values + offsets, mask=mask)
        common.atomic_add_fixed(
            out + tl.load(index + offsets, mask=mask), value, tl.load(scale_ptr), mask
        )

    g = torch.Generator().manual_seed(0)
    values = (
        torch.randn(4096, generator=g)
        * torch.logspace(-6, 3, 4096)[torch.randperm(4096, generator=g)]
    )
    index = torch.randint(0, 7, (4096,), generator=g)
    scale = common.fixed_point_scale(values.abs().sum(dtype=torch.float64))
    sums = []
    for reverse in (False, True):
        out = torch.zeros(7, dtype=torch.int64, device=TRITON_DEVICE)
        device_args = on_triton_device([values, index, out, scale])
        scatter[(4096 // 64,)](*device_args, 4096, REVERSE=reverse, BLOCK=64)
        sums.append(common.from_fixed_point(device_args[2], device_args[3], torch.float32).cpu())
    assert torch.equal(sums[0], sums[1])
    exact = torch.zeros(7, dtype=torch.float64).index_add_(0, index, values.double())
    torch.testing.assert_close(sums[0], exact.float(), rtol=1e-6, atol=0)
    forward_order = torch.zeros(7).index_add_(0, index, values)
    backward_order = torch.zeros(7).index_add_(0, index.flip(0), values.flip(0))
    assert not torch.equal(forward_order, backward_order)  # what float atomics would risk


def test_a_non_finite_gradient_is_not_lost():
    case = cost_volume_case(**SMALL, seed=9)
    args, kwargs, leaves = with_grads(case, geometry=False)
    cost, _ = ops.cost_volume(*on_triton_device(args), **kwargs, backend="triton")
    grad = torch.zeros_like(cost)
    grad[0, 0, 2, 3] = float("inf")
    _, g_sources = torch.autograd.grad(cost, leaves, grad)
    assert not torch.isfinite(g_sources).all()


def test_bad_inputs_name_the_argument():
    target, sources, K, T, bins, _ = on_triton_device(cost_volume_case(**SMALL)[:5]) + (None,)
    target_hwc = target.permute(0, 2, 3, 1).contiguous()
    sources_hwc = sources.permute(0, 1, 3, 4, 2).contiguous()
    projection = torch.zeros(2, 2, 4, 4, dtype=torch.float64, device=TRITON_DEVICE)
    bins = bins.expand(2, -1).contiguous()
    with pytest.raises(ValueError, match="'projection'"):
        kernels.forward(target_hwc, sources_hwc, projection[:, :1], bins, 1)
    with pytest.raises(ValueError, match="'depth_bins'"):
        kernels.forward(target_hwc, sources_hwc, projection, bins.float(), 1)
    with pytest.raises(ValueError, match="'border'"):
        kernels.forward(target_hwc, sources_hwc, projection, bins, -1)
    with pytest.raises(ValueError, match="'target' must have dtype .*bfloat16.*got torch.int32"):
        kernels.forward(target_hwc.int(), sources_hwc.int(), projection, bins, 1)


@pytest.mark.skipif(TRITON_DEVICE != "cpu", reason="a CPU-only check")
def test_without_the_interpreter_cpu_tensors_are_refused(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    target, sources, K, T, bins, kwargs = cost_volume_case(**SMALL)
    with pytest.raises(ValueError, match="backend='triton' is not available: .*TRITON_INTERPRET=1"):
        ops.cost_volume(target, sources, K, T, bins, **kwargs, backend="triton")
    # "auto" never picks Triton for CPU tensors.
    assert not _triton.usable_for(target)


@requires_cpp
def test_the_kernels_register_as_the_cuda_implementation_of_the_cpp_schemas():
    """Where a GPU is present, loading the extension gives each C++ schema a
    CUDA kernel: the Triton launcher of its name (a fresh interpreter told
    that CUDA is available; a CPU build registers CUDA kernels as well)."""
    code = """if True:
        import torch
        torch.cuda.is_available = lambda: True
        import mfdgeo.ops as ops
        from mfdgeo.ops import _registration, _triton
        assert ops.backend_info().backend == "cpp"
        for op in _registration.DECLARED:
            for name, launcher in _triton.op_module(op.name).CUDA_KERNELS.items():
                assert torch._C._dispatch_has_kernel_for_dispatch_key(f"mfdgeo::{name}", "CUDA")
                print(name, launcher.__name__)
    """
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    names = dict(line.split() for line in done.stdout.splitlines())
    expected = {
        f"{op}_{kind}": kind for op in _triton.OP_MODULES for kind in ("forward", "backward")
    }
    assert names == {**expected, "cost_volume_geometry_backward": "geometry_backward"}
