"""mfdgeo.metrics: the Eigen metrics and the evaluation protocol."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mfdgeo import metrics


def test_hand_computed_metrics():
    gt = np.array([2.0, 4.0])
    pred = np.array([1.0, 5.0])
    errors = metrics.compute_errors(gt, pred)
    assert errors["abs_rel"] == pytest.approx((1 / 2 + 1 / 4) / 2)
    assert errors["sq_rel"] == pytest.approx((1 / 2 + 1 / 4) / 2)
    assert errors["rmse"] == pytest.approx(math.sqrt((1 + 1) / 2))
    assert errors["rmse_log"] == pytest.approx(
        math.sqrt((math.log(2) ** 2 + math.log(1.25) ** 2) / 2)
    )
    # max ratios: 2 and 1.25; 1.25 is not < 1.25.
    assert (errors["a1"], errors["a2"], errors["a3"]) == (0.0, 0.5, 0.5)
    errors = metrics.compute_errors(
        torch.tensor([10.0, 10.0, 10.0]), torch.tensor([12.0, 9.0, 20.0])
    )
    assert errors["sq_rel"] == pytest.approx((4 + 1 + 100) / 10 / 3)
    assert errors["a1"] == pytest.approx(2 / 3) and errors["a3"] == pytest.approx(2 / 3)


def test_rmse_and_rmse_log_are_roots_of_means_not_the_appendix_misprints():
    # Errors 0 and 5 m, log errors 0 and log 2: the root of the mean square
    # differs from the appendix's mean of per-pixel roots (the mean absolute error).
    gt = np.array([1.0, 10.0])
    pred = np.array([1.0, 5.0])
    errors = metrics.compute_errors(gt, pred)
    assert errors["rmse"] == pytest.approx(5 / math.sqrt(2), rel=1e-12)  # misprint: 2.5
    assert errors["rmse_log"] == pytest.approx(math.log(2) / math.sqrt(2), rel=1e-12)  # ln2 / 2
    assert errors["abs_rel"] == pytest.approx((0 + 5 / 10) / 2, rel=1e-12)
    assert errors["sq_rel"] == pytest.approx((0 + 25 / 10) / 2, rel=1e-12)  # squared, as printed
    # Ratios 1 and 2; 2 > 1.25**3 = 1.953125.
    assert (errors["a1"], errors["a2"], errors["a3"]) == (0.5, 0.5, 0.5)


def test_perfect_prediction_is_exact():
    gt = np.random.default_rng(0).uniform(1, 80, 1000)
    errors = metrics.compute_errors(gt, gt.copy())
    assert errors == {
        "abs_rel": 0.0,
        "sq_rel": 0.0,
        "rmse": 0.0,
        "rmse_log": 0.0,
        "a1": 1.0,
        "a2": 1.0,
        "a3": 1.0,
    }


@given(scale=st.floats(0.01, 100.0), seed=st.integers(0, 1000))
def test_median_scaling_makes_metrics_invariant_to_a_global_scale(scale, seed):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0, 90, (24, 80)) * (rng.uniform(size=(24, 80)) > 0.3)
    pred = rng.uniform(2, 60, (12, 40))
    base, _ = metrics.evaluate_depth(gt, pred, crop=None)
    scaled, ratio = metrics.evaluate_depth(gt, pred * scale, crop=None)
    assert ratio > 0
    for name in metrics.METRIC_NAMES:
        assert scaled[name] == pytest.approx(base[name], rel=1e-9, abs=1e-12)


def test_eigen_crop_matches_the_published_fractions():
    mask = metrics.eigen_crop_mask(375, 1242)
    rows, cols = np.nonzero(mask)
    assert rows.min() == int(0.40810811 * 375) and rows.max() == int(0.99189189 * 375) - 1
    assert cols.min() == int(0.03594771 * 1242) and cols.max() == int(0.96405229 * 1242) - 1


def test_protocol_masks_depth_range_crop_and_region_and_clamps():
    gt = np.full((20, 30), 10.0)
    gt[0, 0] = 0.0  # no ground truth
    gt[5, 5] = 85.0  # beyond 80 m
    pred = np.full((20, 30), 5.0)
    errors, ratio = metrics.evaluate_depth(gt, pred, crop=None)
    assert ratio == pytest.approx(2.0) and errors["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    errors, ratio = metrics.evaluate_depth(gt, pred, crop=None, median_scaling=False)
    assert ratio == 1.0 and errors["abs_rel"] == pytest.approx(0.5)
    errors, _ = metrics.evaluate_depth(
        gt, np.full((20, 30), 1000.0), crop=None, median_scaling=False
    )
    assert errors["abs_rel"] == pytest.approx((80 - 10) / 10)  # prediction clamped to 80
    errors, ratio = metrics.evaluate_depth(
        gt, pred, crop=None, median_scaling=False, fixed_scale=5.4
    )
    assert ratio == 5.4 and errors["abs_rel"] == pytest.approx(abs(27 - 10) / 10)
    region = np.zeros((20, 30), dtype=bool)
    assert metrics.evaluate_depth(gt, pred, region_mask=region) == (None, None)
    region[10:12, 10:12] = True
    gt_region = gt.copy()
    gt_region[10:12, 10:12] = 20.0
    errors, ratio = metrics.evaluate_depth(gt_region, pred, crop=None, region_mask=region)
    assert ratio == pytest.approx(4.0)


def test_prediction_is_resized_in_inverse_depth():
    gt = np.full((4, 4), 10.0)
    pred = np.array([[1.0, 4.0]])  # inverse depths 1 and 0.25
    resized = metrics.resize_depth(pred, 4, 4)
    # The middle columns mix the disparities, not the depths.
    assert 1 / resized[0, 1] == pytest.approx(1.0 * 0.75 + 0.25 * 0.25)
    assert metrics.evaluate_depth(gt, pred, crop=None)[0] is not None


def test_dataset_average_weighs_each_image_the_same():
    gts = [np.full((4, 4), 10.0), np.full((4, 4), 20.0), np.zeros((4, 4))]
    preds = [np.full((4, 4), 10.0), np.full((4, 4), 10.0), np.ones((4, 4))]
    result = metrics.evaluate_dataset(gts, preds, crop=None, median_scaling=False)
    assert result["abs_rel"] == pytest.approx((0.0 + 0.5) / 2)
    assert result["images"] == 2 and result["skipped"] == 1


def test_format_prints_seven_columns():
    errors = dict(
        zip(metrics.METRIC_NAMES, [0.09, 0.653, 4.173, 0.167, 0.911, 0.968, 0.985], strict=True)
    )
    header, values = metrics.format_metrics(errors).splitlines()
    assert len(header.split("|")) == 7
    assert [float(v) for v in values.split("|")] == [0.09, 0.653, 4.173, 0.167, 0.911, 0.968, 0.985]


def test_bad_input():
    with pytest.raises(ValueError, match="'gt' and 'pred'"):
        metrics.compute_errors(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="'crop'"):
        metrics.evaluate_depth(np.ones((4, 4)), np.ones((4, 4)), crop="garg")
