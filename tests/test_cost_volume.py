"""cost_volume: the C++ kernel against the reference on many shapes and
options, gradients against the reference, geometric properties, and ManyDepth's
post-processing. The contracts every op keeps (opcheck, torch.compile,
gradcheck, determinism, float32, input checks) are in test_op_contracts.py."""

import math

import pytest
import torch
from helpers import assert_backends_agree_in_gradient, intrinsics, rotation
from helpers import cost_volume_case as make_case
from hypothesis import given
from hypothesis import strategies as st

import mfdgeo.ops as ops

pytestmark = pytest.mark.requires_cpp


CASES = {
    "basic": {},
    "three_views": {"S": 3},
    "two_views_k_source": {"S": 2, "k_source": True},
    "odd_sizes": {"H": 7, "W": 13, "C": 3, "D": 5},
    "many_bins": {"B": 1, "C": 2, "H": 9, "W": 12, "D": 96},
    "per_batch_bins": {"B": 3, "S": 2, "per_batch_bins": True},
    "noncontiguous": {"S": 2, "noncontiguous": True},
    "border_0": {"border": 0},
    "border_3": {"border": 3, "H": 12, "W": 15},
    "one_row": {"H": 1, "W": 9, "border": 0, "max_angle": 0.0},
    "one_column": {"H": 9, "W": 1, "border": 0, "max_angle": 0.0},
    "large_motion": {"S": 2, "max_angle": 0.6, "max_translation": 3.0},
    "many_channels": {"B": 1, "C": 67, "H": 6, "W": 8, "D": 4},
    "empty_batch": {"B": 0},
}


def run(case, backend, dtype=torch.float64):
    target, sources, K, T, bins, kwargs = case
    cast = [x.to(dtype) for x in (target, sources, K, T, bins)]
    if "K_source" in kwargs:
        kwargs = {**kwargs, "K_source": kwargs["K_source"].to(dtype)}
    return ops.cost_volume(*cast, backend=backend, **kwargs)


@pytest.mark.parametrize("name", sorted(CASES))
def test_matches_reference_float64(name):
    case = make_case(**CASES[name])
    cost, count = run(case, "cpp")
    ref_cost, ref_count = run(case, "reference")
    assert cost.shape == ref_cost.shape == (case[0].shape[0], case[4].shape[-1], *case[0].shape[2:])
    assert count.dtype == torch.int32
    assert torch.equal(count, ref_count)
    torch.testing.assert_close(cost, ref_cost, rtol=1e-10, atol=1e-12)
    if name not in ("empty_batch", "one_row", "one_column"):
        # The case exercises valid and invalid matches alike.
        assert 0 < (count > 0).float().mean() < 1


@pytest.mark.parametrize("name", ["basic", "two_views_k_source", "per_batch_bins", "noncontiguous"])
def test_gradients_match_reference(name):
    target, sources, K, T, bins, kwargs = make_case(**CASES[name])

    def loss(t, s, backend):
        cost, _ = ops.cost_volume(t, s, K, T, bins, backend=backend, **kwargs)
        weight = torch.randn(
            cost.shape, generator=torch.Generator().manual_seed(1), dtype=cost.dtype
        )
        return (cost * weight).sum()

    assert_backends_agree_in_gradient(loss, (target, sources), rtol=1e-10, atol=1e-12)


def test_sources_as_four_dimensional_tensor_means_one_view():
    target, sources, K, T, bins, kwargs = make_case(S=1)
    full = ops.cost_volume(target, sources, K, T, bins, **kwargs)
    short = ops.cost_volume(target, sources[:, 0], K, T[:, 0], bins, **kwargs)
    assert torch.equal(full[0], short[0]) and torch.equal(full[1], short[1])


def test_points_behind_the_camera_are_never_valid():
    # A half turn about the camera's y axis puts every point behind the source
    # camera, yet each projects inside the image: (-X, Y, -Z) -> (fX/Z, fY/Z).
    target, sources, K, _, bins, kwargs = make_case(B=1, S=1)
    T = torch.eye(4, dtype=torch.float64).expand(1, 1, 4, 4).clone()
    T[0, 0, :3, :3] = rotation([0.0, 1.0, 0.0], math.pi)
    for backend in ("cpp", "reference"):
        cost, count = ops.cost_volume(target, sources, K, T, bins, backend=backend, **kwargs)
        assert count.sum() == 0 and cost.abs().sum() == 0


def test_behind_camera_depths_are_invalid_per_bin():
    # Source camera 3 m ahead of the target: points nearer than 3 m are behind it.
    target, sources, K, _, _, kwargs = make_case(B=1, S=1, H=12, W=16)
    T = torch.eye(4, dtype=torch.float64).expand(1, 1, 4, 4).clone()
    T[0, 0, 2, 3] = -3.0
    bins = torch.tensor([1.0, 2.0, 2.9, 3.5, 6.0, 20.0], dtype=torch.float64)
    for backend in ("cpp", "reference"):
        _, count = ops.cost_volume(target, sources, K, T, bins, backend=backend, **kwargs)
        per_bin = count.sum(dim=(0, 2, 3))
        assert per_bin[:3].sum() == 0
        assert (per_bin[3:] > 0).all()


@given(
    seed=st.integers(0, 2**16),
    S=st.integers(1, 3),
    H=st.integers(5, 10),
    W=st.integers(5, 12),
    border=st.integers(0, 2),
)
def test_identity_pose_with_equal_views_gives_zero_cost(seed, S, H, W, border):
    g = torch.Generator().manual_seed(seed)
    target = torch.randn(2, 3, H, W, generator=g, dtype=torch.float64)
    sources = target[:, None].expand(2, S, 3, H, W)
    K = intrinsics(H, W)
    T = torch.eye(4, dtype=torch.float64).expand(2, S, 4, 4)
    bins = torch.linspace(0.5, 30.0, 6, dtype=torch.float64)
    for backend in ("cpp", "reference"):
        cost, count = ops.cost_volume(target, sources, K, T, bins, border=border, backend=backend)
        # x = u d / (d + 1e-7) sits a hair left of u: the sample matches its
        # own pixel up to ~1e-7 of a pixel, and column / row `border` itself
        # falls just outside the window.
        assert cost.abs().max() < 1e-5
        inner = count[:, :, border + 1 : H - border, border + 1 : W - border]
        assert (inner == S).all()


@given(seed=st.integers(0, 2**16), S=st.integers(2, 3))
def test_cost_is_invariant_to_permuting_source_views(seed, S):
    target, sources, K, T, bins, kwargs = make_case(S=S, seed=seed, k_source=True)
    perm = torch.randperm(S, generator=torch.Generator().manual_seed(seed))
    permuted = {**kwargs, "K_source": kwargs["K_source"][:, perm]}
    for backend in ("cpp", "reference"):
        cost, count = ops.cost_volume(target, sources, K, T, bins, backend=backend, **kwargs)
        cost_p, count_p = ops.cost_volume(
            target, sources[:, perm], K, T[:, perm], bins, backend=backend, **permuted
        )
        assert torch.equal(count, count_p)
        torch.testing.assert_close(cost, cost_p, rtol=1e-12, atol=1e-12)


@given(seed=st.integers(0, 2**16), S=st.integers(1, 3), border=st.integers(0, 3))
def test_count_and_cost_bounds(seed, S, border):
    target, sources, K, T, bins, kwargs = make_case(
        S=S, seed=seed, border=border, max_angle=0.5, max_translation=2.0
    )
    cost, count = ops.cost_volume(target, sources, K, T, bins, **kwargs)
    assert (count >= 0).all() and (count <= S).all()
    assert (cost >= 0).all()
    assert (cost[count == 0] == 0).all()
    H, W = target.shape[-2:]
    outside = torch.ones(H, W, dtype=torch.bool)
    outside[border : H - border, border : W - border] = False
    assert (count[..., outside] == 0).all()


@given(seed=st.integers(0, 2**16))
def test_per_batch_bins_equal_separate_calls(seed):
    target, sources, K, T, bins, kwargs = make_case(B=3, S=2, seed=seed, per_batch_bins=True)
    cost, count = ops.cost_volume(target, sources, K, T, bins, **kwargs)
    for b in range(3):
        cost_b, count_b = ops.cost_volume(
            target[b : b + 1], sources[b : b + 1], K[b : b + 1], T[b : b + 1], bins[b], **kwargs
        )
        assert torch.equal(count_b, count[b : b + 1])
        torch.testing.assert_close(cost_b, cost[b : b + 1], rtol=0, atol=0)


@pytest.mark.parametrize("backend", ["cpp", "reference"])
def test_translation_recovers_the_depth_of_a_shifted_image(backend):
    # Source = target shifted right by k pixels. A camera translation tx moves
    # a point at depth d by fx * tx / d pixels, so the bin d = fx * tx / k
    # matches exactly and is the lowest-cost depth everywhere it is valid.
    H, W, k = 10, 24, 3
    g = torch.Generator().manual_seed(3)
    target = torch.randn(1, 4, H, W, generator=g, dtype=torch.float64)
    sources = torch.roll(target, shifts=k, dims=-1)
    K = intrinsics(H, W)
    fx, tx = K[0, 0].item(), 0.2
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = tx
    true_depth = fx * tx / k
    bins = true_depth * torch.tensor([0.5, 0.8, 0.9, 1.0, 1.15, 1.5, 3.0], dtype=torch.float64)
    cost, count = ops.cost_volume(target, sources, K, T, bins, border=0, backend=backend)
    match = 3
    valid = count[0, match] > 0
    assert valid.sum() > H * (W - 2 * k - 1) * 0.9
    assert cost[0, match][valid].abs().max() < 1e-5
    _, confidence, depth = ops.postprocess_cost_volume(cost, count, bins)
    torch.testing.assert_close(
        depth[0, 0][confidence[0, 0]], torch.full_like(depth[0, 0][confidence[0, 0]], true_depth)
    )
    assert confidence.sum() > 0


def test_postprocess_matches_manydepth_rules():
    cost = torch.tensor(
        [[[[0.5]], [[0.0]], [[0.2]], [[0.9]]], [[[0.0]], [[0.0]], [[0.0]], [[0.0]]]]
    )
    count = torch.tensor(
        [[[[1]], [[0]], [[2]], [[1]]], [[[0]], [[0]], [[0]], [[0]]]], dtype=torch.int32
    )
    bins = torch.tensor([1.0, 2.0, 3.0, 4.0])
    filled, confidence, depth = ops.postprocess_cost_volume(cost, count, bins)
    # Missing bin 1 takes the pixel's largest cost, 0.9; a pixel with no valid bin stays 0.
    assert torch.equal(filled[0, :, 0, 0], torch.tensor([0.5, 0.9, 0.2, 0.9]))
    assert torch.equal(filled[1], torch.zeros(4, 1, 1))
    assert not confidence.any()
    assert depth[0, 0, 0, 0] == 3.0  # lowest valid cost 0.2, not the missing 0.0
    assert depth[1, 0, 0, 0] == 1.0  # no valid bin: the first bin, as ManyDepth
    count_full = torch.ones_like(count)
    _, confidence, _ = ops.postprocess_cost_volume(cost, count_full, bins)
    assert confidence[0].all() and confidence[1].all()


def test_postprocess_per_batch_bins():
    cost = torch.tensor([[[[0.3]], [[0.1]]], [[[0.1]], [[0.3]]]])
    count = torch.ones_like(cost, dtype=torch.int32)
    bins = torch.tensor([[1.0, 2.0], [5.0, 6.0]])
    _, _, depth = ops.postprocess_cost_volume(cost, count, bins)
    assert depth.flatten().tolist() == [2.0, 5.0]
