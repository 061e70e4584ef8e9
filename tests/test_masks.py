"""mfdgeo.masks: ground plane, inconsistency mask, robust and ManyDepth masks,
mask quality; their packed storage (mfdgeo.data.mask_store)."""

import math

import numpy as np
import pytest
import torch

from mfdgeo import masks
from mfdgeo.data import mask_store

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
    assert plane.inliers >= 0.9 * n_road and plane.source == "fit" and not plane.fallback


UP = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)


def degrees_between(a, b):
    return math.degrees(math.acos(min(1.0, float(a @ b) / float(a.norm() * b.norm()))))


def tilted_plane_points(tilt_deg, n=1500):
    """[n, 3] points, 1 cm of noise, on a plane 1.65 m below the camera whose
    normal is tilted by ``tilt_deg`` towards the camera's forward axis (a road
    rising ahead: a slope, or a wall when steep), 5..40 m along it."""
    g = torch.Generator().manual_seed(2)
    t = math.radians(tilt_deg)
    normal = torch.tensor([0.0, -math.cos(t), -math.sin(t)], dtype=torch.float64)
    along = torch.tensor([0.0, -math.sin(t), math.cos(t)], dtype=torch.float64)
    a = torch.empty(n, dtype=torch.float64).uniform_(-8, 8, generator=g)
    b = torch.empty(n, dtype=torch.float64).uniform_(5, 40, generator=g)
    points = -CAMERA_HEIGHT * normal + a[:, None] * torch.eye(3, dtype=torch.float64)[0]
    points = points + b[:, None] * along
    return points + 0.01 * torch.randn(points.shape, generator=g, dtype=torch.float64), normal


PREVIOUS = masks.GroundPlane(
    torch.tensor([0.0, -math.cos(0.03), -math.sin(0.03)], dtype=torch.float64), 1.6, 0, "fit"
)


@pytest.mark.parametrize("tilt, max_tilt", [(20.0, 30.0), (40.0, 30.0), (40.0, 45.0)])
def test_orientation_prior_accepts_slopes_and_rejects_steeper_surfaces(tilt, max_tilt):
    points, normal = tilted_plane_points(tilt)
    plane = masks.fit_ground_plane(points, max_tilt=max_tilt)
    if tilt < max_tilt:
        assert plane.source == "fit"
        assert degrees_between(plane.normal, normal) < 0.5
        assert abs(plane.height - CAMERA_HEIGHT) / CAMERA_HEIGHT < 0.01
    else:  # the only plane seen is outside the prior: the nominal level road
        assert plane.source == "nominal" and plane.fallback
        assert torch.equal(plane.normal, UP)
        given = masks.fit_ground_plane(points, max_tilt=max_tilt, fallback=PREVIOUS)
        assert given.source == "fallback" and given.height == PREVIOUS.height
        assert torch.equal(given.normal, PREVIOUS.normal)


def road_with_face(x0, x1, z, bottom, top):
    """Depth [1, 1, H, W] of the road (camera 1.65 m above it, depth capped
    at 40 m) in front of which stands a fronto-parallel face at depth ``z``
    spanning x in (x0, x1) m and heights (bottom, top) m above the road; the
    face's pixels [H, W] bool; and [H, W] the height above the road of each
    pixel's ray at depth ``z`` (on the face: the pixel's height)."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    road = torch.where(ry > 1e-6, CAMERA_HEIGHT / ry.clamp(min=1e-6), torch.full_like(ry, 40.0))
    height = CAMERA_HEIGHT - ry * z
    face = (rx * z > x0) & (rx * z < x1) & (height > bottom) & (height < top)
    depth = torch.where(face, torch.full_like(road, z), road.clamp(max=40.0))
    return depth[None, None], face, height


def candidate_share(mask):
    """Share of ground_candidates' points that fall on the [H, W] mask."""
    return masks.ground_candidates(mask[None].double().expand(3, H, W))[:, 0].mean().item()


@pytest.mark.parametrize(
    "half_width, fallback, source",
    [(1.6, None, "fit"), (1.9, None, "nominal"), (1.9, PREVIOUS, "fallback")],
)
def test_vehicle_back_filling_the_road_region_is_never_the_ground(half_width, fallback, source):
    # A truck's back 3 m ahead, 2.5 m tall: 77 % of the candidate points with
    # half width 1.6 m (road still has the 20 % a fit needs), 91 % with 1.9 m
    # (it has not). Without the prior the fit returned the truck's back
    # (height 3 m, normal along z) and M_g dropped the truck.
    depth, truck, _ = road_with_face(-half_width, half_width, 3.0, 0.0, 2.5)
    assert candidate_share(truck) > 0.75
    ground, planes = masks.ground_mask(depth, K, fallback=fallback)
    plane = planes[0]
    assert plane.source == source
    assert degrees_between(plane.normal, UP) < 2.0  # PREVIOUS is 1.7 degrees off
    expected = CAMERA_HEIGHT if fallback is None else fallback.height
    assert abs(plane.height - expected) / expected < 0.02
    # Every visible truck pixel is 0.88-2.5 m above the road: inside (0, 2 y_g).
    assert ground[0, 0][truck].all()


def test_ground_mask_falls_back_per_frame_to_the_given_planes():
    road, _ = scene()
    wall, _, _ = road_with_face(-5.0, 5.0, 3.0, 0.0, 2.5)  # no road in the candidates
    depth = torch.cat([road, wall])
    _, planes = masks.ground_mask(depth, K, fallback=[None, PREVIOUS])
    assert [p.source for p in planes] == ["fit", "fallback"]
    assert abs(planes[0].height - CAMERA_HEIGHT) / CAMERA_HEIGHT < 0.02
    assert planes[1].height == PREVIOUS.height
    # The next frame of a sequence falls back to this frame's planes.
    _, following = masks.ground_mask(wall.expand(2, -1, -1, -1), K, fallback=planes)
    assert [p.source for p in following] == ["fallback"] * 2
    assert following[0].height == planes[0].height and following[1].height == PREVIOUS.height
    with pytest.raises(ValueError, match="'fallback'.*B = 2.*got 3"):
        masks.ground_mask(depth, K, fallback=[None] * 3)
    with pytest.raises(ValueError, match="'planes'.*B = 2.*got 1"):
        masks.ground_mask(depth, K, planes=planes[:1])


def test_default_ground_band_starts_at_the_road():
    # A box standing on the road 8 m ahead: its lowest 16 cm (0.1 y_g) are
    # kept by the paper's band (the default) and dropped by margin 0.1. Its
    # bottom centimetre is left out: it lies within the fit's inlier distance,
    # which moves the fitted road by millimetres.
    depth, box, height = road_with_face(-1.0, 1.0, 8.0, 0.0, 1.5)
    box = box & (height > 0.01)
    low = box & (height < 0.1 * CAMERA_HEIGHT)
    assert low.sum() >= 40
    default, _ = masks.ground_mask(depth, K)
    with_margin, _ = masks.ground_mask(depth, K, margin=0.1)
    assert default[0, 0][box].all()
    assert not with_margin[0, 0][low].any() and with_margin[0, 0][box & ~low].all()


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
    assert share("road", result.over[0, 0]) > 0.95
    # The road lies on the default band's lower edge; a margin keeps a road
    # that D_i gets wrong out of M_g.
    with_margin = masks.depth_inconsistency_mask(inconsistent, consistent, K, margin=0.1)
    assert (
        share("road", with_margin.ground[0, 0]) == 0.0
        and share("road", with_margin.inconsistent[0, 0]) == 0.0
    )
    assert share("over", with_margin.inconsistent[0, 0]) > 0.95
    outside = torch.ones(H, W, dtype=torch.bool)
    for rows, cols in boxes.values():
        outside[rows, cols] = False
    assert m[outside].float().mean() < 0.001


@pytest.mark.parametrize("mode", ["mode", "median"])
def test_alignment_removes_a_global_scale(mode):
    consistent, _ = scene()
    aligned = masks.scale_align(consistent * 7.0, consistent, mode)
    torch.testing.assert_close(aligned, consistent)


def test_mode_alignment_survives_a_large_moving_share_where_the_median_does_not():
    # 45 % of the pixels move and D_i puts them 3x too far; the rest is the
    # true depth at an unknown scale 0.37 with 5 % log-normal noise.
    g = torch.Generator().manual_seed(0)
    consistent = 2 + 30 * torch.rand(2, 1, 40, 60, generator=g)
    noise = torch.exp(0.05 * torch.randn(consistent.shape, generator=g))
    inconsistent = consistent * noise / 0.37
    moving = torch.rand(consistent.shape, generator=g) < 0.45
    inconsistent[moving] *= 3.0
    ratio = {
        m: float((masks.scale_align(inconsistent, consistent, m) / inconsistent).mean())
        for m in masks.ALIGNMENTS
    }
    assert ratio["mode"] == pytest.approx(0.37, rel=0.01)
    assert abs(ratio["median"] / 0.37 - 1) > 0.2  # the median follows the moving pixels
    # Pixels without depth (zeros, e.g. the sky) do not count; an image
    # without any keeps its scale.
    holes = inconsistent.clone()
    holes[:, :, :10] = 0
    aligned = masks.scale_align(holes, consistent)
    assert float(aligned[0, 0, 20, 30] / holes[0, 0, 20, 30]) == pytest.approx(0.37, rel=0.01)
    empty = torch.zeros(1, 1, 4, 4)
    torch.testing.assert_close(masks.scale_align(empty + 2, empty), empty + 2)
    with pytest.raises(ValueError, match="'mode' must be one of"):
        masks.scale_align(consistent, consistent, "mean")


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
    folder = "2011_09_26/2011_09_26_drive_0001_sync"
    keys = [(folder, "r" if i % 2 else "l", 100 + i // 2) for i in range(37)]
    path = tmp_path / "2011_09_26_drive_0001_sync.npz"
    mask_store.save_packed_masks(path, stack, keys)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left
    loaded = mask_store.PackedMasks(path)
    assert len(loaded) == 37 and loaded.keys() == keys
    assert (folder, "r", 117) in loaded and (folder, "r", 118) not in loaded
    for i, key in enumerate(keys):
        mask = loaded[key]
        assert mask.dtype == torch.bool and torch.equal(mask, stack[i])
    pixels = stack.numel()
    assert path.stat().st_size <= pixels / 8 + 4096
    assert loaded._bits.nbytes <= math.ceil(75 * 203 / 8) * 37
    with np.load(path, allow_pickle=False) as data:  # plain arrays, nothing pickled
        assert all(data[name].dtype.kind in "uiU" for name in data.files)
    with pytest.raises(KeyError):
        loaded[folder, "l", 99]
    with pytest.raises(KeyError):
        loaded["2011_09_26/2011_09_26_drive_0002_sync", "l", 101]


def test_packed_masks_keep_left_and_right_frames_of_a_folder_apart(tmp_path):
    left, right = torch.zeros(2, 4, 6, dtype=torch.bool), torch.zeros(2, 4, 6, dtype=torch.bool)
    left[0, 0, 0], right[0, 3, 5], left[1, 1, 2], right[1, 2, 1] = True, True, True, True
    folder = "2011_09_26/2011_09_26_drive_0001_sync"
    keys = [(folder, "l", 7), (folder, "r", 7), (folder, "l", 8), (folder, "r", 8)]
    path = tmp_path / "masks.npz"
    mask_store.save_packed_masks(path, torch.stack([left[0], right[0], left[1], right[1]]), keys)
    loaded = mask_store.PackedMasks(path)
    assert len(loaded) == 4
    assert torch.equal(loaded[folder, "l", 7], left[0]) and torch.equal(
        loaded[folder, "r", 7], right[0]
    )
    assert torch.equal(loaded[folder, "l", 8], left[1]) and torch.equal(
        loaded[folder, "r", 8], right[1]
    )
    assert loaded[folder, "l", np.int64(7)].equal(left[0])  # numpy frame indices work too


def test_packed_masks_reject_bad_keys_and_shapes(tmp_path):
    path = tmp_path / "masks.npz"
    stack = torch.zeros(2, 4, 6, dtype=torch.bool)
    folder = "2011_09_26/2011_09_26_drive_0001_sync"
    with pytest.raises(
        ValueError, match=r"'masks' must be \[N, H, W\] with N = len\(keys\) = 1, got \[2, 4, 6\]"
    ):
        mask_store.save_packed_masks(path, stack, [(folder, "l", 0)])
    for bad in (
        [0, 1],
        [(folder, "x", 0), (folder, "l", 1)],
        [(folder, "l", 0.0), (folder, "l", 1)],
    ):
        with pytest.raises(
            ValueError, match=r"'keys'\[0\] must be a \(folder: str, side: 'l' \| 'r'"
        ):
            mask_store.save_packed_masks(path, stack, bad)
    with pytest.raises(ValueError, match="'keys' must be distinct"):
        mask_store.save_packed_masks(path, stack, [(folder, "l", 0), (folder, "l", 0)])
    assert not path.exists()
    mask_store.save_packed_masks(path, stack, [(folder, "l", 0), (folder, "r", 0)])
    with pytest.raises(ValueError, match="key must be a"):
        mask_store.PackedMasks(path)[0]  # the old frame-only key


def test_mask_quality_against_ground_truth():
    truth = torch.tensor([True, True, False, False])
    predicted = torch.tensor([True, False, True, False])
    assert masks.mask_quality(predicted, truth) == {"precision": 0.5, "recall": 0.5, "iou": 1 / 3}
    empty = torch.zeros(4, dtype=torch.bool)
    assert masks.mask_quality(empty, empty) == {"precision": 1.0, "recall": 1.0, "iou": 1.0}
    assert masks.mask_quality(empty, truth)["recall"] == 0.0


def test_fit_needs_points_and_a_valid_prior():
    with pytest.raises(ValueError, match="'points' must be \\[N, 3\\], got \\[4, 2\\]"):
        masks.fit_ground_plane(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="'max_tilt'.*got 90"):
        masks.fit_ground_plane(torch.randn(50, 3), max_tilt=90)
    with pytest.raises(ValueError, match="at least 3"):
        masks.fit_ground_plane(torch.tensor([[0.0, 1.0, 2.0], [float("nan"), 0, 0]]))
    assert np.isfinite(masks.fit_ground_plane(torch.randn(50, 3)).height)
