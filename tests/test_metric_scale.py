"""Metric depth from the camera's height (mfdgeo.tasks.metric_scale): the
scale recovered from rendered roads seen by a pitched and rolled camera with
cars ahead, frames without road, bad input, and ``mfdgeo.cli.evaluate
--camera_height`` on a small synthetic drive."""

from __future__ import annotations

import json
import math
import types

import numpy as np
import pytest
import torch

from mfdgeo.cli import evaluate as ev
from mfdgeo.data.kitti import load_dense_depth
from mfdgeo.data.loading import kitti_file
from mfdgeo.data.scenes import CAMERA_HEIGHT
from mfdgeo.masks import GroundPlane
from mfdgeo.metrics import evaluate_dataset
from mfdgeo.tasks import evaluation
from mfdgeo.tasks.metric_scale import camera_height_scale

H, W = 96, 160
K = torch.tensor([[100.0, 0.0, 79.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
# Backs of cars ahead (x from, x to, distance, height; metres): they reach into the
# lower rows the road is fitted in.
CARS = ((-3.0, -0.6, 7.0, 1.5), (0.9, 3.2, 9.0, 1.5), (-0.5, 0.8, 14.0, 2.5))


def camera_to_road(pitch: float, roll: float) -> torch.Tensor:
    """The rotation from camera to road coordinates (y down): the camera
    pitched down by ``pitch`` and rolled by ``roll`` degrees."""
    p, r = math.radians(pitch), math.radians(roll)
    pitch_down = torch.tensor(
        [[1, 0, 0], [0, math.cos(p), math.sin(p)], [0, -math.sin(p), math.cos(p)]]
    )
    rolled = torch.tensor(
        [[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]]
    )
    return (rolled @ pitch_down).double()


def render(height=1.65, pitch=3.0, roll=1.0, cars=CARS, wall=None) -> torch.Tensor:
    """Depth [1, 1, H, W] (camera-frame z; 0 for the sky) of a flat road
    ``height`` below the camera, with the backs of ``cars`` standing on it
    and, with ``wall`` (metres), a wall across the road that far ahead."""
    v, u = torch.meshgrid(torch.arange(H).double(), torch.arange(W).double(), indexing="ij")
    rays = torch.linalg.inv(K.double()) @ torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    x, y, z = camera_to_road(pitch, roll) @ rays  # rays in road coordinates, depth 1 each
    inf = torch.full_like(y, math.inf)
    t = torch.where(y > 1e-9, height / y, inf)  # the road
    for left, right, distance, tall in cars:
        hit = distance / z
        at_x, at_y = hit * x, hit * y
        on = (z > 0) & (at_x >= left) & (at_x <= right) & (at_y <= height) & (at_y >= height - tall)
        t = torch.minimum(t, torch.where(on, hit, inf))
    if wall is not None:
        t = torch.minimum(t, torch.where(z > 0, wall / z, inf))
    return torch.where(torch.isfinite(t), t, 0).reshape(1, 1, H, W).float()


@pytest.mark.parametrize(("pitch", "roll"), [(0.0, 0.0), (3.0, 1.0), (-2.0, -2.5)])
@pytest.mark.parametrize(("cars", "tolerance"), [((), 1e-6), (CARS, 1e-3)])
def test_the_scale_makes_the_camera_stand_at_its_height(pitch, roll, cars, tolerance):
    """Depth of unknown scale (x 0.037) of a road 1.65 m below the camera:
    the scale is 1 / 0.037 to 1e-6, the plane's normal the road's up. With
    cars ahead to 1e-3: the bottom rows of their backs lie within the fit's
    inlier distance of the road (3e-4 here). A wrong height, a missed pitch
    or a car back taken for the road would be off by far more."""
    depth = render(pitch=pitch, roll=roll, cars=cars) * 0.037
    [(scale, plane)] = camera_height_scale(depth, K, 1.65)
    assert plane.source == "fit"
    assert scale == pytest.approx(1 / 0.037, rel=tolerance)
    up = camera_to_road(pitch, roll).T @ torch.tensor([0.0, -1.0, 0.0]).double()
    assert torch.allclose(plane.normal.double(), up, atol=tolerance)
    # The scale follows the height asked for, and the data's camera height.
    [(taller, _)] = camera_height_scale(depth, K, 2 * 1.65)
    assert taller == pytest.approx(2 * scale, rel=1e-9)
    metric = render(height=CAMERA_HEIGHT, pitch=pitch, roll=roll, cars=cars)
    [(scale, _)] = camera_height_scale(metric, K, CAMERA_HEIGHT)
    assert scale == pytest.approx(1.0, rel=tolerance)


def test_noisy_depth_keeps_the_scale_within_a_percent():
    """1 % multiplicative noise per pixel (and a batch of two frames of
    different scales): each scale within 0.5 %."""
    g = torch.Generator().manual_seed(0)
    depth = torch.cat([render() * 0.2, render(pitch=5.0, roll=-1.0) * 3.0])
    noisy = depth * (1 + 0.01 * torch.randn(depth.shape, generator=g))
    found = camera_height_scale(noisy, K, 1.65)
    assert [s.plane.source for s in found] == ["fit", "fit"]
    assert found[0].scale == pytest.approx(5.0, rel=5e-3)
    assert found[1].scale == pytest.approx(1 / 3.0, rel=5e-3)


def test_every_layout_of_the_intrinsics_gives_the_same_scales():
    depth = torch.cat([render() * 0.5, render(pitch=1.0) * 2.0])
    K4 = torch.eye(4)
    K4[:3, :3] = K
    wanted = [s.scale for s in camera_height_scale(depth, K, 1.65)]
    for intrinsics in (K4, K.expand(2, 3, 3), K4.expand(2, 4, 4)):
        assert [s.scale for s in camera_height_scale(depth, intrinsics, 1.65)] == wanted


def test_a_frame_without_road_says_so_and_a_sequence_can_carry_the_last_plane():
    """A wall 2 m ahead fills the lower image: no scale, the plane
    "nominal". The previous frame's plane as fallback gives its scale,
    marked "fallback"; a "nominal" plane passed on is ignored. Depth that
    is 0 where the road would be gives no scale either, and no error."""
    road, wall = render() * 0.5, render(wall=2.0) * 0.5
    [(scale, plane)] = camera_height_scale(wall, K, 1.65)
    assert scale is None and plane.source == "nominal"
    [(previous, fitted)] = camera_height_scale(road, K, 1.65)
    [(carried, plane)] = camera_height_scale(wall, K, 1.65, fallback=fitted)
    assert plane.source == "fallback" and carried == pytest.approx(previous, rel=1e-12)
    # Each frame's plane passed on to the next: road, wall, wall, road.
    frames, last, scales = [road, wall, wall, road], None, []
    for depth in frames:
        [(scale, last)] = camera_height_scale(depth, K, 1.65, fallback=last)
        scales.append(scale)
    assert scales == pytest.approx([previous] * 4, rel=1e-12)
    [(scale, plane)] = camera_height_scale(wall, K, 1.65, fallback=GroundPlane(
        torch.tensor([0.0, -1.0, 0.0]), 1.0, 0, "nominal"))  # fmt: skip
    assert scale is None and plane.source == "nominal"
    empty = road.clone()
    empty[..., H // 2 :, :] = 0
    [(scale, plane)] = camera_height_scale(empty, K, 1.65)
    assert scale is None and plane.source == "nominal"
    [(scale, plane)] = camera_height_scale(empty, K, 1.65, fallback=fitted)
    assert scale == pytest.approx(previous) and plane.source == "fallback"


@pytest.mark.parametrize(
    ("change", "argument"),
    [
        ({"depth": torch.ones(H, W)}, "'depth' must be a tensor [B, 1, H, W], got [96, 160]"),
        ({"depth": torch.ones(1, 2, H, W)}, "'depth'"),
        ({"depth": np.ones((1, 1, H, W))}, "'depth'"),
        ({"K": torch.eye(3).expand(2, 3, 3)}, "'K' must be [B, 3, 3], [B, 4, 4], [3, 3] or"),
        ({"K": torch.ones(3, 4)}, "with B = 1, got [3, 4]"),
        ({"camera_height": 0.0}, "'camera_height' must be positive and finite, got 0.0"),
        ({"camera_height": -1.65}, "'camera_height'"),
        ({"camera_height": math.nan}, "'camera_height'"),
        ({"camera_height": math.inf}, "'camera_height'"),
        ({"camera_height": "1.65"}, "'camera_height' must be a number of metres, got str"),
        ({"fallback": [None, None]}, "'fallback' must be a GroundPlane or B = 1 of them"),
        ({"fits": 0}, "'fits' must be an integer >= 1, got 0"),
    ],
)
def test_bad_input_names_the_argument(change, argument):
    args = {"depth": render(), "K": K, "camera_height": 1.65, **change}
    with pytest.raises(ValueError, match="^camera_height_scale: ") as error:
        camera_height_scale(args.pop("depth"), args.pop("K"), args.pop("camera_height"), **args)
    assert argument in str(error.value)


# --- mfdgeo.cli.evaluate --camera_height on a synthetic drive -----------------------------

SCALE = 0.02  # the "network's" unknown scale: its depth is the ground truth times this


@pytest.fixture(scope="module")
def drive(synthetic_data):
    """A synthetic dataset (read only: its test split, 3 frames at 96 x 64)
    and its test frames' ground truth."""
    root = synthetic_data(sequences=2, frames=5, width=96, height=64)
    lines = (root / "splits" / "synthetic" / "test_files.txt").read_text().split("\n")
    entries = [(line.split()[0], int(line.split()[1]), "l") for line in lines if line]
    gts = [load_dense_depth(kitti_file(root, "proj_depth/groundtruth", e)) for e in entries]
    return root, np.stack(gts)


def test_the_test_sets_intrinsics_are_its_items_without_loading_them(drive, monkeypatch):
    from mfdgeo.data import kitti
    from mfdgeo.tasks.metric_scale import dataset_intrinsics

    test_set = evaluation.load_test_set(drive[0], "synthetic", 64, 96, (0,), False, None)
    items = torch.stack([test_set.dataset[i][("K", 0)] for i in range(len(test_set.dataset))])
    monkeypatch.setattr(kitti, "load_image", lambda path: pytest.fail(f"loaded {path}"))
    assert torch.equal(dataset_intrinsics(test_set.dataset), items)


def predicted(gts: np.ndarray) -> np.ndarray:
    """Depth of unknown scale: the ground truth times SCALE, 200 m (as far
    as the data goes) in the sky."""
    return np.where(gts > 0, gts, 200.0).astype(np.float32) * SCALE


def run_cli(tmp_path, root, *argv) -> dict:
    out = tmp_path / "metrics.json"
    ev.main(["--data_path", str(root), "--eval_split", "synthetic", *argv, "--json", str(out)])
    return json.loads(out.read_text())


def test_evaluate_scales_each_image_by_the_camera_height(drive, tmp_path, capsys):
    """Predictions of unknown scale (ground truth x 0.02): the camera-height
    scales are 50 (the data's camera stands 1.65 m high), their errors
    against the median ratios below 1 % (the ground truth is stored to
    1/256 m), the metrics those of the predictions scaled by them."""
    root, gts = drive
    np.save(tmp_path / "disps.npy", 1 / predicted(gts))
    result = run_cli(tmp_path, root, "--ext_disp_to_eval", str(tmp_path / "disps.npy"),
                     "--camera_height", str(CAMERA_HEIGHT))  # fmt: skip
    out = capsys.readouterr().out
    assert "Camera-height scaling: each image scaled so that the camera stands 1.65 m" in out
    line = f" Camera height 1.65 m | scale med: {result['ratio_median']:.3f} | std: "
    assert line in out and "no road: 0 images" in out
    assert "scale error |s / s_gt - 1| med: " in out and "(3 images)" in out
    assert result["camera_scales"] == pytest.approx([1 / SCALE] * 3, rel=1e-2)
    assert result["gt_ratios"] == pytest.approx([1 / SCALE] * 3, rel=1e-6)
    assert max(result["scale_errors"]) < 1e-2 and result["no_ground"] == 0
    assert result["scale_error_median"] == pytest.approx(np.median(result["scale_errors"]))
    assert result["scale_error_p90"] == pytest.approx(np.percentile(result["scale_errors"], 90))
    scaled = predicted(gts) * np.float32(result["camera_scales"])[:, None, None]
    wanted = evaluate_dataset(list(gts), list(scaled), crop=None, median_scaling=False)
    for name in ("abs_rel", "rmse", "a1"):
        assert result[name] == pytest.approx(wanted[name], rel=1e-6), name
    assert result["abs_rel"] < 0.01
    # Median scaling of the same file: the ratios are the ground truth's.
    median = run_cli(tmp_path, root, "--ext_disp_to_eval", str(tmp_path / "disps.npy"))
    assert "camera_height" not in median and median["ratio_median"] == pytest.approx(1 / SCALE)


def test_images_without_road_take_the_others_median_scale(drive, tmp_path, capsys):
    """An image whose prediction is a wall (constant depth) has no road: it
    is counted and scaled by the median of the others' scales; with no road
    anywhere the evaluation fails in one line (exit 1)."""
    root, gts = drive
    depths = predicted(gts)
    depths[1] = 0.1  # a wall 5 m ahead at the true scale
    np.save(tmp_path / "disps.npy", 1 / depths)
    result = run_cli(tmp_path, root, "--ext_disp_to_eval", str(tmp_path / "disps.npy"),
                     "--camera_height", "1.65")  # fmt: skip
    out = capsys.readouterr().out
    assert "1 of 3 test images show no road plane (the first: index 1): scaled by the median" in out
    assert result["no_ground"] == 1 and result["no_ground_indices"] == [1]
    others = [result["camera_scales"][0], result["camera_scales"][2]]
    assert result["no_ground_scale"] == pytest.approx(np.median(others))
    assert result["camera_scales"][1] == result["no_ground_scale"]
    assert result["scale_errors"][1] is None and result["scale_error_images"] == 2
    np.save(tmp_path / "disps.npy", np.full_like(depths, 10.0))
    with pytest.raises(SystemExit) as code:
        run_cli(tmp_path, root, "--ext_disp_to_eval", str(tmp_path / "disps.npy"),
                "--camera_height", "1.65")  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code.value.code == 1 and len(err) == 1
    assert "--camera_height: none of the 3 test images shows a road plane" in err[0]


def test_a_weights_folder_is_evaluated_with_the_camera_height(drive, tmp_path, monkeypatch):
    """The network path passes --camera_height through (the networks and
    their prediction stubbed: the ground truth x SCALE at 96 x 64)."""
    root, gts = drive
    nets = types.SimpleNamespace(height=64, width=96, teacher=object(), options={})
    monkeypatch.setattr(evaluation, "load_networks", lambda folder, device: nets)
    monkeypatch.setattr(evaluation, "predict", lambda nets, dataset, **_: (predicted(gts), 0))
    result = run_cli(tmp_path, root, "--load_weights_folder", str(tmp_path), "--eval_teacher",
                     "--camera_height", "1.65", "--num_workers", "0")  # fmt: skip
    assert result["mode"] == "mono" and result["camera_scales"] == pytest.approx([50] * 3, 1e-2)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--camera_height", "0"], "--camera_height must be a positive number of metres, got 0.0"),
        (["--camera_height", "nan"], "--camera_height must be a positive number of metres"),
        (
            ["--camera_height", "1.65", "--disable_median_scaling"],
            "--camera_height sets each image's scale itself: drop --disable_median_scaling "
            "(median scaling and the fixed scale are the other scalings)",
        ),
        (
            ["--camera_height", "1.65", "--pred_depth_scale_factor", "5.4", "--eval_mono"],
            "drop --pred_depth_scale_factor and --eval_mono",
        ),
    ],
)
def test_conflicting_or_bad_flags_are_one_line_exit_2(drive, tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as code:
        ev.main(["--load_weights_folder", str(tmp_path), "--data_path", str(drive[0]),
                 "--eval_split", "synthetic", *flags])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code.value.code == 2 and len(err) == 1 and message in err[0], err


def test_predicts_scaler_makes_each_frame_metric_and_carries_the_last_road():
    """mfdgeo-predict's --camera_height: a rendered road in an unknown unit
    (x 0.2) at 160 x 96, fitted at the network's 80 x 48, comes back in
    metres; a frame with a wall in front takes the previous road's scale;
    before any road the depth stays as it is."""
    from mfdgeo.tasks.prediction import CameraHeightScaler

    K_normalized = (K / torch.tensor([[W], [H], [1.0]])).numpy()
    scaler = CameraHeightScaler(1.65, K_normalized, height=48, width=80)
    wall = {"depth": (render(wall=2.0) * 0.2)[0, 0].float().numpy()}
    assert scaler(wall) is None and np.array_equal(wall["depth"], (render(wall=2.0) * 0.2)[0, 0])
    truth = render()[0, 0].float().numpy()
    road = {"depth": truth * np.float32(0.2)}
    scale = scaler(road)
    assert scale == pytest.approx(5.0, rel=2e-3)
    valid = truth > 0
    assert np.allclose(road["depth"][valid], truth[valid], rtol=3e-3)
    wall = {"depth": (render(wall=2.0) * 0.2)[0, 0].float().numpy()}
    assert scaler(wall) == scale
    summary = scaler.summary()
    assert f"scale x{scale:.4g} (median of 2 frames)" in summary
    assert "1 frames without a road took the previous frame's plane" in summary
    assert "1 frames before the first road left unscaled" in summary
