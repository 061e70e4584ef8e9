"""mfdgeo.masks: ground plane, inconsistency mask, robust and ManyDepth masks,
packed storage, mask quality."""

import math

import numpy as np
import pytest
import torch

from mfdgeo import masks

H, W = 96, 320
K = torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], dtype=torch.float64)
CAMERA_HEIGHT = 1.65


def test_ground_plane_fit_recovers_height_and_normal_with_outliers():
    g = torch.Generator().manual_seed(0)
    pitch = math.radians(3.0)
    normal = torch.tensor([0.0, -math.cos(pitch), -math.sin(pitch)], dtype=torch.float64)
    # Road points: n . X = -h, spread over 5..40 m ahead, 1 cm of noise.
    n_road, n_out = 1400, 600  # 30 % outliers
    a = torch.empty(n_road, dtype=torch.float64).uniform_(-8, 8, generator=g)
    b = torch.empty(n_road, dtype=torch.float64).uniform_(5, 40, generator=g)
    e1 = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    e2 = torch.linalg.cross(normal, e1)
    road = -CAMERA_HEIGHT * normal + a[:, None] * e1 + b[:, None] * e2
    road = road + 0.01 * torch.randn(road.shape, generator=g, dtype=torch.float64)
    outliers = torch.stack(
        [
            torch.empty(n_out, dtype=torch.float64).uniform_(-10, 10, generator=g),
            torch.empty(n_out, dtype=torch.float64).uniform_(-3, 1.5, generator=g),
            torch.empty(n_out, dtype=torch.float64).uniform_(5, 40, generator=g),
        ],
        dim=1,
    )
    points = torch.cat([road, outliers])[torch.randperm(n_road + n_out, generator=g)]
    plane = masks.fit_ground_plane(points)
    assert abs(plane.height - CAMERA_HEIGHT) / CAMERA_HEIGHT < 0.02
    angle = math.degrees(math.acos(min(1.0, float(plane.normal @ normal))))
    assert angle < 1.0
    assert plane.inliers >= 0.9 * n_road


def scene():
    """Consistent depth of a road (camera 1.65 m up) with a far wall, and the
    pixel boxes of four upright objects standing on the road."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    rays = torch.linalg.inv(K) @ torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    ry = rays[1].reshape(H, W)
    depth = torch.where(ry > 1e-6, CAMERA_HEIGHT / ry.clamp(min=1e-6), torch.full_like(ry, 40.0))
    depth = depth.clamp(max=40.0)
    boxes = {}
    for name, (x0, x1, z) in {
        "over": (-1.0, 1.0, 12.0),
        "under": (2.0, 4.0, 9.0),
        "mild": (-5.0, -3.0, 15.0),
    }.items():
        # An upright box from 0.3 m to 1.5 m above the road.
        u0, u1 = int(K[0, 0] * x0 / z + K[0, 2]), int(K[0, 0] * x1 / z + K[0, 2])
        v0 = int(K[1, 1] * (CAMERA_HEIGHT - 1.5) / z + K[1, 2])
        v1 = int(K[1, 1] * (CAMERA_HEIGHT - 0.3) / z + K[1, 2])
        depth[v0:v1, u0:u1] = z
        boxes[name] = (slice(v0, v1), slice(u0, u1))
    road_rows = slice(int(0.85 * H), H)
    boxes["road"] = (road_rows, slice(int(0.2 * W), int(0.4 * W)))
    return depth[None, None], boxes


def test_inconsistency_mask_flags_over_and_under_estimation_only():
    consistent, boxes = scene()
    inconsistent = consistent.clone()
    for name, factor in {"over": 3.0, "under": 0.5, "mild": 1.1, "road": 3.0}.items():
        rows, cols = boxes[name]
        inconsistent[0, 0, rows, cols] *= factor
    result = masks.depth_inconsistency_mask(inconsistent, consistent, K)
    assert abs(result.planes[0].height - CAMERA_HEIGHT) / CAMERA_HEIGHT < 0.02
    m = result.inconsistent[0, 0]

    def share(name, mask):
        rows, cols = boxes[name]
        return mask[rows, cols].float().mean().item()

    assert share("over", m) > 0.95 and share("over", result.over[0, 0]) > 0.95
    assert share("under", m) > 0.95 and share("under", result.under[0, 0]) > 0.95
    assert share("mild", m) == 0.0
    assert share("road", m) == 0.0  # wrong on the road, but the road is not near-ground
    assert share("road", result.over[0, 0]) > 0.95 and share("road", result.ground[0, 0]) == 0.0
    outside = torch.ones(H, W, dtype=torch.bool)
    for rows, cols in boxes.values():
        outside[rows, cols] = False
    assert m[outside].float().mean() < 0.001


def test_median_alignment_removes_a_global_scale():
    consistent, _ = scene()
    aligned = masks.median_align(consistent * 7.0, consistent)
    torch.testing.assert_close(aligned, consistent)


def test_robust_and_manydepth_masks():
    teacher = torch.tensor([[[[0.1, 0.5, 0.3]]]])
    student = torch.tensor([[[[0.2, 0.4, 0.3]]]])
    assert masks.robust_mask(teacher, student)[0, 0, 0].tolist() == [True, False, False]
    cv = torch.tensor([[[[1.0, 3.0, 10.0, 5.0]]]])
    mono = torch.tensor([[[[1.5, 1.4, 5.1, 5.0]]]])
    assert masks.manydepth_consistency_mask(cv, mono)[0, 0, 0].tolist() == [True, False, True, True]
    confidence = torch.tensor([[[[True, True, True, False]]]])
    assert masks.manydepth_consistency_mask(cv, mono, confidence)[0, 0, 0].tolist() == [
        True,
        False,
        True,
        False,
    ]


def test_packed_masks_round_trip_at_one_bit_per_pixel(tmp_path):
    g = torch.Generator().manual_seed(1)
    stack = torch.rand(37, 75, 203, generator=g) > 0.7  # H * W not a multiple of 8
    frames = list(range(100, 137))
    path = tmp_path / "2011_09_26_drive_0001_sync.npz"
    masks.save_packed_masks(path, stack, frames)
    loaded = masks.PackedMasks(path)
    assert len(loaded) == 37 and loaded.frame_ids == frames and 105 in loaded
    for i, frame in enumerate(frames):
        mask = loaded[frame]
        assert mask.dtype == torch.bool and torch.equal(mask, stack[i])
    pixels = stack.numel()
    assert path.stat().st_size <= pixels / 8 + 4096
    assert loaded._bits.nbytes <= math.ceil(75 * 203 / 8) * 37
    with pytest.raises(KeyError):
        loaded[99]
    with pytest.raises(ValueError, match="'masks'"):
        masks.save_packed_masks(path, stack, frames[:-1])


def test_mask_quality_against_ground_truth():
    truth = torch.tensor([True, True, False, False])
    predicted = torch.tensor([True, False, True, False])
    assert masks.mask_quality(predicted, truth) == {"precision": 0.5, "recall": 0.5, "iou": 1 / 3}
    empty = torch.zeros(4, dtype=torch.bool)
    assert masks.mask_quality(empty, empty) == {"precision": 1.0, "recall": 1.0, "iou": 1.0}
    assert masks.mask_quality(empty, truth)["recall"] == 0.0


def test_fit_needs_points():
    with pytest.raises(ValueError, match="at least 3"):
        masks.fit_ground_plane(torch.tensor([[0.0, 1.0, 2.0], [float("nan"), 0, 0]]))
    assert np.isfinite(masks.fit_ground_plane(torch.randn(50, 3)).height)
