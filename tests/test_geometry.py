"""mfdgeo.geometry: poses, disparity, intrinsics, depth bins, adaptive range."""

import functools
import math
import multiprocessing
from datetime import timedelta

import numpy as np
import pytest
import torch
from helpers import rotation
from hypothesis import given
from hypothesis import strategies as st
from torch import distributed as dist

from mfdgeo import geometry

vectors = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3)


@given(axis_angle=vectors, translation=vectors)
def test_pose_composed_with_its_inverse_is_the_identity(axis_angle, translation):
    a = torch.tensor([axis_angle], dtype=torch.float64)
    t = torch.tensor([translation], dtype=torch.float64)
    T = geometry.pose_vector_to_matrix(a, t)
    T_inv = geometry.pose_vector_to_matrix(a, t, invert=True)
    eye = torch.eye(4, dtype=torch.float64)[None]
    torch.testing.assert_close(T @ T_inv, eye, rtol=0, atol=1e-6)
    torch.testing.assert_close(T_inv @ T, eye, rtol=0, atol=1e-6)
    torch.testing.assert_close(geometry.invert_pose(T), T_inv, rtol=0, atol=1e-6)


@given(axis_angle=vectors)
def test_rodrigues_gives_rotations(axis_angle):
    # Monodepth2 normalises the axis by |v| + 1e-7, so rotations are
    # orthonormal to about 1e-7 / |v|; angles here are >= 0.1 or exactly 0.
    vector = torch.tensor(axis_angle, dtype=torch.float64)
    if 0 < vector.norm() < 0.1:
        vector = vector / vector.norm() * 0.1
    R = geometry.rotation_from_axis_angle(vector)
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-5)
    assert abs(torch.linalg.det(R).item() - 1) < 1e-5


def test_rodrigues_matches_a_known_rotation():
    R = geometry.rotation_from_axis_angle(
        torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)
    )
    expected = torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(R, expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(
        geometry.rotation_from_axis_angle(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)),
        rotation([0.3, -0.2, 0.5], math.sqrt(0.09 + 0.04 + 0.25)),
        rtol=0,
        atol=1e-6,
    )


def test_zero_pose_vector_is_the_identity_and_translation_lands_in_the_last_column():
    T = geometry.pose_vector_to_matrix(torch.zeros(2, 3), torch.zeros(2, 3))
    assert torch.equal(T, torch.eye(4).expand(2, 4, 4))
    T = geometry.pose_vector_to_matrix(torch.zeros(1, 3), torch.tensor([[1.0, 2.0, 3.0]]))
    assert T[0, :3, 3].tolist() == [1.0, 2.0, 3.0]
    T_inv = geometry.pose_vector_to_matrix(
        torch.zeros(1, 3), torch.tensor([[1.0, 2.0, 3.0]]), invert=True
    )
    assert T_inv[0, :3, 3].tolist() == [-1.0, -2.0, -3.0]


def test_disp_to_depth_spans_the_depth_range():
    scaled, depth = geometry.disp_to_depth(torch.tensor([0.0, 1.0, 0.5]), 0.1, 100.0)
    torch.testing.assert_close(depth[:2], torch.tensor([100.0, 0.1]))
    torch.testing.assert_close(scaled[2], torch.tensor((0.01 + 10.0) / 2))
    torch.testing.assert_close(depth * scaled, torch.ones(3))


def test_intrinsics_pyramid_matches_monodepth2():
    K = torch.tensor([[0.58, 0, 0.5, 0], [0, 1.92, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    levels = geometry.intrinsics_pyramid(K, 640, 192, 4)
    for scale, (K_s, inv_K) in levels.items():
        w, h = 640 // 2**scale, 192 // 2**scale
        assert K_s[0, 0] == pytest.approx(0.58 * w) and K_s[0, 2] == pytest.approx(0.5 * w)
        assert K_s[1, 1] == pytest.approx(1.92 * h) and K_s[1, 2] == pytest.approx(0.5 * h)
        assert K_s[2, 2] == 1 and K_s[3, 3] == 1
        torch.testing.assert_close(K_s @ inv_K, torch.eye(4), rtol=0, atol=1e-5)


def test_depth_bins_linear_and_inverse_as_manydepth():
    linear = geometry.depth_bins(0.1, 10.0, 96, "linear")
    np.testing.assert_allclose(linear.numpy(), np.linspace(0.1, 10.0, 96), rtol=1e-6)
    inverse = geometry.depth_bins(0.1, 10.0, 96, "inverse")
    expected = (1 / np.linspace(1 / 10.0, 1 / 0.1, 96))[::-1]
    np.testing.assert_allclose(inverse.numpy(), expected, rtol=1e-5)
    assert (
        (inverse.diff() > 0).all()
        and inverse[0] == pytest.approx(0.1)
        and inverse[-1] == pytest.approx(10.0)
    )
    with pytest.raises(ValueError, match="mode"):
        geometry.depth_bins(0.1, 10.0, 8, "log")
    with pytest.raises(ValueError, match="min_depth < max_depth"):
        geometry.depth_bins(5.0, 1.0)


def test_adaptive_depth_range_follows_manydepth_rule():
    tracker = geometry.AdaptiveDepthRange()
    assert (tracker.min_depth_bin, tracker.max_depth_bin) == (0.1, 10.0)
    # Two images: minima 2 and 4 (mean 3), maxima 20 and 40 (mean 30).
    depth = torch.tensor([[[[2.0, 20.0]]], [[[4.0, 40.0]]]])
    lo, hi = tracker.update(depth)
    assert lo == pytest.approx(0.99 * 0.1 + 0.01 * max(0.1, 0.9 * 3))
    assert hi == pytest.approx(0.99 * 10.0 + 0.01 * 1.1 * 30)
    # Near depths are floored at min_depth before tracking.
    depth = torch.tensor([[[[0.01, 5.0]]]])
    lo2, hi2 = tracker.update(depth)
    assert lo2 == pytest.approx(0.99 * lo + 0.01 * 0.1)
    assert hi2 == pytest.approx(0.99 * hi + 0.01 * 5.5)
    state = tracker.state_dict()
    tracker.freeze()
    assert tracker.update(torch.full((1, 1, 2, 2), 50.0)) == (lo2, hi2)
    restored = geometry.AdaptiveDepthRange()
    restored.load_state_dict(state)
    assert (restored.min_depth_bin, restored.max_depth_bin, restored.frozen) == (lo2, hi2, False)
    assert restored.bins(4).tolist() == pytest.approx(np.linspace(lo2, hi2, 4).tolist())


def test_adaptive_depth_range_unfreezes_and_round_trips_the_frozen_state():
    tracker = geometry.AdaptiveDepthRange(min_depth_bin=1.0, max_depth_bin=20.0)
    tracker.freeze()
    assert tracker.update(torch.full((1, 1, 2, 2), 50.0)) == (1.0, 20.0)
    state = tracker.state_dict()
    restored = geometry.AdaptiveDepthRange()
    restored.load_state_dict(state)
    assert restored.frozen and restored.update(torch.full((1, 1, 2, 2), 50.0)) == (1.0, 20.0)
    restored.unfreeze()
    assert not restored.frozen
    # Resumes from the frozen range: min 0.9 * 50 = 45, max 1.1 * 50 = 55.
    lo, hi = restored.update(torch.full((1, 1, 2, 2), 50.0))
    assert lo == pytest.approx(0.99 * 1.0 + 0.01 * 45.0) and hi == pytest.approx(0.99 * 20.0 + 0.55)
    again = geometry.AdaptiveDepthRange()
    again.load_state_dict(restored.state_dict())
    assert (again.min_depth_bin, again.max_depth_bin, again.frozen) == (lo, hi, False)
    with pytest.raises(ValueError, match=r"'state' lacks keys \['frozen'\]"):
        again.load_state_dict({k: v for k, v in state.items() if k != "frozen"})


# Rank 0's batch: minima 2 and 4, maxima 20 and 40. Rank 1's: minimum 6, maximum 90.
RANK_BATCHES = (
    torch.tensor([[[[2.0, 20.0]]], [[[4.0, 40.0]]]]),
    torch.tensor([[[[6.0, 90.0]]]]),
)
# Over the three images: minimum 4, maximum 50, widened to 3.6 and 55.
UNION_RANGE = (0.99 * 0.1 + 0.01 * 3.6, 0.99 * 10.0 + 0.01 * 55.0)


def test_adaptive_depth_range_reduces_statistics_before_the_ema():
    other = torch.tensor([6.0, 90.0, 1.0], dtype=torch.float64)  # rank 1's sums and count
    calls = []

    def returning(stats):
        calls.append(stats.clone())
        return stats + other

    def in_place(stats):
        stats += other

    for reduce in (returning, in_place):
        tracker = geometry.AdaptiveDepthRange()
        assert tracker.update(RANK_BATCHES[0], all_reduce=reduce) == pytest.approx(UNION_RANGE)
    assert calls[0].tolist() == [6.0, 60.0, 2.0] and calls[0].dtype == torch.float64
    # A rank without an image still takes part, and moves with the others.
    tracker = geometry.AdaptiveDepthRange()
    empty = torch.empty(0, 1, 1, 2)
    lo, hi = tracker.update(empty, all_reduce=lambda stats: stats + other)
    assert (lo, hi) == pytest.approx((0.99 * 0.1 + 0.01 * 5.4, 0.99 * 10.0 + 0.01 * 99.0))
    # Without a process group, "auto" and None are this batch alone.
    local = (0.99 * 0.1 + 0.01 * 2.7, 0.99 * 10.0 + 0.01 * 33.0)
    assert geometry.AdaptiveDepthRange().update(RANK_BATCHES[0]) == pytest.approx(local)
    tracker = geometry.AdaptiveDepthRange()
    assert tracker.update(RANK_BATCHES[0], all_reduce=None) == pytest.approx(local)
    with pytest.raises(ValueError, match="'depth'.*at least one image"):
        tracker.update(empty, all_reduce=None)
    with pytest.raises(ValueError, match="'all_reduce'"):
        tracker.update(RANK_BATCHES[0], all_reduce="sum")
    tracker.freeze()
    assert tracker.update(RANK_BATCHES[0], all_reduce=lambda stats: 1 / 0) == pytest.approx(local)


def _tracked_range_worker(rank, init_method, results):
    dist.init_process_group(
        "gloo", init_method=init_method, rank=rank, world_size=2, timeout=timedelta(seconds=30)
    )
    try:
        tracker = geometry.AdaptiveDepthRange()
        first = tracker.update(RANK_BATCHES[rank])  # "auto": the process group
        explicit = functools.partial(dist.all_reduce, op=dist.ReduceOp.SUM)
        second = tracker.update(RANK_BATCHES[1 - rank] * 2, all_reduce=explicit)
        results.put((rank, first, second))
    finally:
        dist.destroy_process_group()


@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed is not available")
def test_adaptive_depth_range_is_the_same_on_every_rank(tmp_path):
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    init_method = f"file://{tmp_path / 'rendezvous'}"
    workers = [
        context.Process(target=_tracked_range_worker, args=(rank, init_method, results))
        for rank in range(2)
    ]
    for worker in workers:
        worker.start()
    try:
        replies = [results.get(timeout=60) for _ in workers]
        got = {rank: (first, second) for rank, first, second in replies}
    finally:
        for worker in workers:
            worker.join(timeout=30)
            if worker.is_alive():
                worker.terminate()
    assert [worker.exitcode for worker in workers] == [0, 0]
    assert got[0] == got[1]  # bitwise the same range on both ranks
    assert got[0][0] == pytest.approx(UNION_RANGE)
    # The same as one process seeing both ranks' images.
    reference = geometry.AdaptiveDepthRange()
    reference.update(torch.cat(RANK_BATCHES), all_reduce=None)
    assert got[0][1] == pytest.approx(
        reference.update(torch.cat(RANK_BATCHES) * 2, all_reduce=None), rel=1e-12
    )
