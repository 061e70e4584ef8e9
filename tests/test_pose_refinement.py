"""Pose refinement through the cost volume's gradient with respect to ``T``
(examples/refine_pose.py) on a real stereo pair, Middlebury's motorcycle: a
pose perturbed by 2 degrees and 5 % of the baseline comes back to within a
fifth of both errors, and the controls that make that mean something."""

import pytest
import torch
from helpers import requires_cpp

from examples.refine_pose import (
    bin_weights,
    downscale,
    downscale_depth,
    load_motorcycle,
    matching_loss,
    perturb_pose,
    pose_errors,
    refine_pose,
)
from mfdgeo.geometry import depth_bins

ANGLE, FRACTION, SEED = 2.0, 0.05, 0

pytestmark = requires_cpp


@pytest.fixture(scope="module")
def motorcycle():
    target, source, K, K_source, depth, T_true = load_motorcycle()
    T_init = perturb_pose(T_true, ANGLE, FRACTION, SEED)
    return target, source, K, K_source, depth, T_true, T_init


def test_the_perturbation_is_exactly_the_one_asked_for(motorcycle):
    *_, T_true, T_init = motorcycle
    assert pose_errors(T_init, T_true) == pytest.approx((ANGLE, FRACTION), rel=1e-4)


def test_no_steps_leave_the_pose_where_it_started(motorcycle):
    """The pose's parametrisation starts exactly at T_init: without a step
    (nothing learnt from the gradient) the errors stay at their start."""
    target, source, K, K_source, depth, T_true, T_init = motorcycle
    T, history = refine_pose(
        target, source, K, K_source, depth, T_init, levels=(), steps=(), lrs=()
    )
    assert history == []
    torch.testing.assert_close(T, T_init, atol=1e-6, rtol=0)
    assert pose_errors(T, T_true) == pytest.approx((ANGLE, FRACTION), rel=1e-3)


def level_loss(motorcycle, T, factor=2):
    """The refinement's objective at one pyramid level, at pose ``T``."""
    target, source, K, K_source, depth, T_true, _ = motorcycle
    target, K = downscale(target, K, factor)
    source, K_source = downscale(source, K_source, factor)
    known = depth[depth > 0]
    bins = depth_bins(known.min().item() / 1.05, known.max().item() * 1.05, 64, "inverse")
    weights = bin_weights(downscale_depth(depth, factor), bins)
    with torch.no_grad():
        return matching_loss(target, source, K, K_source, T, bins, weights).item()


@pytest.mark.slow  # 6-12 s on one core
def test_refinement_removes_80_percent_of_both_errors(motorcycle):
    target, source, K, K_source, depth, T_true, T_init = motorcycle
    T, history = refine_pose(target, source, K, K_source, depth, T_init)
    rotation_error, translation_error = pose_errors(T, T_true)
    assert rotation_error <= 0.2 * ANGLE
    assert translation_error <= 0.2 * FRACTION
    # The objective prefers the true pose to the perturbed one, and the
    # refinement lowered it.
    start, refined, true = (level_loss(motorcycle, pose) for pose in (T_init, T, T_true))
    assert true < start
    assert refined < start
    assert len(history) == 140
