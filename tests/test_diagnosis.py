"""The diagnosis of the multi-frame network (mfdgeo.tasks.diagnosis and its two
benchmark scripts) and the synthetic data's true poses that it and
``--matching_poses truth`` read."""

import json

import numpy as np
import pytest
import torch
from helpers import architecture_options, run_benchmark

from mfdgeo import ops
from mfdgeo.data.kitti import load_dense_depth, read_split
from mfdgeo.data.loading import build_dataset
from mfdgeo.data.true_poses import mirrored_pose, read_poses, relative_pose
from mfdgeo.engine.checkpoint import save_weights
from mfdgeo.engine.networks import Networks, build_networks, truth_in_network_unit
from mfdgeo.tasks import diagnosis
from mfdgeo.tasks.evaluation import load_test_set

H, W = 64, 96


@pytest.fixture(scope="module")
def data(synthetic_data):
    return synthetic_data(sequences=3, frames=8, width=W, height=H, seed=3)


def rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    R = np.eye(4)
    R[0, 0], R[0, 2], R[2, 0], R[2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    return R


def val_item(data, index=3):
    lines = read_split(data / "splits/synthetic/val_files.txt")
    dataset = build_dataset("synthetic", data, lines, H, W, frames=(0, -1), num_scales=1)
    dataset.load_true_poses = True
    folder, frame, side = lines[index]
    depth = load_dense_depth(
        str(data / folder / "proj_depth/groundtruth/image_02" / f"{frame:010d}.png")
    )
    return dataset[index], torch.from_numpy(np.asarray(depth, dtype=np.float32))


def warp_error(item, depth, T, K=None, flip=False):
    """Mean |frame -1 warped into frame 0 - frame 0| over the pixels with depth."""
    target, source = item[("color", 0, 0)][None], item[("color", -1, 0)][None]
    K = item[("K", 0)][None] if K is None else K
    depth = depth[None, None]
    if flip:
        target, source, depth = target.flip(-1), source.flip(-1), depth.flip(-1)
    warped, valid = ops.backproject_warp(source, depth, K, torch.as_tensor(T)[None].float())
    keep = valid & (depth > 0)
    return float(((warped - target).abs().mean(1, keepdim=True))[keep].mean())


def test_the_true_pose_warps_the_previous_frame_onto_the_target(data):
    item, depth = val_item(data)
    T = item[("true_pose", -1)].numpy().astype(np.float64)
    assert T.shape == (4, 4) and np.abs(T[:3, 3]).max() > 0.3  # the camera moved
    right = warp_error(item, depth, T)
    # The inverse (source -> target) and no motion both explain the pair far worse.
    assert right < 0.5 * warp_error(item, depth, np.linalg.inv(T))
    assert right < 0.5 * warp_error(item, depth, np.eye(4))


def test_mirrored_pose_is_the_pose_of_the_flipped_pair(data):
    item, depth = val_item(data)
    T = item[("true_pose", -1)].numpy().astype(np.float64)
    K = item[("K", 0)][None].clone()
    K[..., 0, 2] = (W - 1) - K[..., 0, 2]  # the loader's flip of the intrinsics
    flipped = warp_error(item, depth, mirrored_pose(T), K=K, flip=True)
    assert flipped == pytest.approx(warp_error(item, depth, T), rel=1e-3)
    assert flipped < 0.5 * warp_error(item, depth, T, K=K, flip=True)  # the mirror matters
    np.testing.assert_allclose(mirrored_pose(mirrored_pose(T)), T, atol=1e-12)


def test_relative_pose_composes_and_inverts():
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (3, 1, 1))
    for i in range(3):
        poses[i] = rotation_y(rng.uniform(-20, 20))
        poses[i, :3, 3] = rng.normal(size=3)
    step = relative_pose(poses, 1, 0) @ relative_pose(poses, 2, 1)  # 2 -> 1 -> 0
    np.testing.assert_allclose(step, relative_pose(poses, 2, 0), atol=1e-12)
    np.testing.assert_allclose(relative_pose(poses, 0, 2) @ step, np.eye(4), atol=1e-12)
    point = np.array([0.3, -0.2, 5.0, 1.0])  # in camera 2; the same world point
    np.testing.assert_allclose(
        poses[0] @ (relative_pose(poses, 2, 0) @ point), poses[2] @ point, atol=1e-12
    )


def test_truth_in_network_unit_keeps_the_rotation_and_takes_the_pose_nets_scale():
    true = torch.from_numpy(np.stack([rotation_y(a) for a in (1.0, -2.0, 3.0, 0.5)]))[:, None]
    true[:, 0, :3, 3] = torch.tensor([[0, 0, 1.0], [0, 0, 2.0], [0, 0, 1.0], [0, 0, 0.0]])
    net = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1, 1)
    net[:, 0, :3, 3] = torch.tensor([[0, 0, 0.1], [0, 0, 0.1], [0, 0, 0.3], [0, 0, 0.2]])
    out = truth_in_network_unit(true, net)
    # Ratios 0.1, 0.05, 0.3 (the still pair does not vote): the median is 0.1.
    torch.testing.assert_close(out[..., :3, :3], true[..., :3, :3])
    torch.testing.assert_close(out[..., :3, 3], true[..., :3, 3] * 0.1)
    still = truth_in_network_unit(true[3:], net[3:])  # nothing moves: the truth as it is
    torch.testing.assert_close(still, true[3:])


def test_trajectory_and_ate_by_hand():
    step = np.eye(4)
    step[:3, 3] = [0.0, 0.0, 1.0]
    turn = rotation_y(90) @ step  # move 1 forward in the turned frame
    xyz = diagnosis.trajectory([step, turn, step])
    np.testing.assert_allclose(xyz, [[0, 0, 0], [0, 0, 1], [1, 0, 1], [2, 0, 1]], atol=1e-12)
    # Twice as long and moved: aligned away. Off by one metre at one of 4 points: 1 / 4.
    assert diagnosis.snippet_ate(xyz, 2 * xyz + 5) == pytest.approx(0.0, abs=1e-12)
    off = xyz.copy()
    off[3, 1] += 1.0
    assert diagnosis.snippet_ate(off, xyz) == pytest.approx(0.25)
    np.testing.assert_allclose(
        diagnosis.rotation_error_deg(rotation_y(30)[None, :3, :3], rotation_y(-10)[None, :3, :3]),
        [40.0],
    )
    t = np.array([[1.0, 0, 0], [0, 0, 2.0]])
    np.testing.assert_allclose(diagnosis.direction_error_deg(t, t[::-1]), [90.0, 90.0])


class TruthPoseNet(torch.nn.Module):
    """A pose net that knows the answer: the true T (target -> source) of
    each image pair it has been shown, turned by ``turn`` degrees about y
    and its translation times ``scale``."""

    def __init__(self, data, turn=0.0, scale=1.0):
        super().__init__()
        self.answers = {}
        for part in ("val", "train"):
            lines = read_split(data / f"splits/synthetic/{part}_files.txt")
            dataset = build_dataset("synthetic", data, lines, H, W, frames=(0, -1), num_scales=1)
            for i, (folder, frame, _side) in enumerate(lines):
                T = rotation_y(turn) @ relative_pose(read_poses(data, folder), frame, frame - 1)
                T[:3, 3] *= scale
                self.answers[dataset[i][("color", 0, 0)].numpy().tobytes()] = T

    def forward(self, target, source, offset):
        assert offset == -1
        found = [self.answers[t.numpy().tobytes()] for t in target]
        return torch.from_numpy(np.stack(found)).float()


@pytest.mark.parametrize("turn, scale", [(0.0, 1.0), (2.0, 3.0)])
def test_pose_accuracy_scores_a_pose_net_against_the_truth(data, turn, scale):
    nets = Networks(
        depth=None, pose=TruthPoseNet(data, turn, scale), teacher=None, height=H, width=W
    )
    report = diagnosis.pose_accuracy(nets, data, "val", snippet=3)
    assert report["pairs"] == 6  # frames 1 .. 6 of the val drive
    assert report["rotation_deg"] == pytest.approx(turn, abs=1e-3)
    assert report["scale_median"] == pytest.approx(scale, rel=1e-5)
    assert report["scale_spread"] == pytest.approx(0.0, abs=1e-5)
    assert report["snippets"] == 4  # starts 1 .. 4: steps to frame start + 2
    assert report["true_translation_m"]["median"] > 0.3
    if turn == 0:
        assert report["translation_direction_deg"] == pytest.approx(0.0, abs=0.05)
        assert report["ate_mean_m"] == pytest.approx(0.0, abs=1e-5)
    else:  # a turned camera moves sideways: its direction is off by the turn
        assert report["translation_direction_deg"] == pytest.approx(turn, abs=0.3)
        assert report["ate_mean_m"] > 1e-3


def test_lowest_cost_with_the_true_pose_finds_the_static_depth(data):
    """The image's plane sweep with the true pose lands near the true depth;
    with the pose inverted or without motion it does not: what the ceiling
    rests on. (Forward motion at 96 x 64 moves a point at the median depth
    by about a pixel: the median error stays near 0.2.)"""
    item, depth = val_item(data)
    T = item[("true_pose", -1)][None, None].float()
    target, source = item[("color", 0, 0)][None], item[("color", -1, 0)][None, None]
    K = item[("K", 0)][None, :3, :3]
    bins = torch.linspace(1.0, 60.0, 48)[None]
    valid = (depth > 0) & (depth < 60)
    errors = []
    for pose in (T, torch.linalg.inv(T[0, 0])[None, None], torch.eye(4)[None, None]):
        found = diagnosis.lowest_cost_depth(target, source, K, pose, bins)[0, 0]
        errors.append(float(((found - depth).abs() / depth)[valid].median()))
    assert errors[0] < 0.25 and min(errors[1:]) > 3 * errors[0], errors


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    options = architecture_options(num_depth_bins=8, max_depth_bin_scale=2.0)
    torch.manual_seed(0)
    nets = build_networks(options)
    nets.min_depth_bin, nets.max_depth_bin = 1.0, 30.0
    folder = tmp_path_factory.mktemp("diagnosis") / "w"
    save_weights(folder, nets, options)
    return folder


@pytest.mark.slow
def test_pose_accuracy_benchmark_reports_medians_and_the_ate(data, weights):
    args = ("--data_path", str(data), "--load_weights_folder", str(weights))
    report = json.loads(run_benchmark("pose_accuracy", *args, "--json"))
    assert report["lines"] == "val" and report["pairs"] == 6 and report["snippets"] == 2
    assert 0 <= report["rotation_deg"] <= 180 and 0 <= report["translation_direction_deg"] <= 180
    assert report["ate_mean_m"] >= 0
    assert "| rotation error |" in run_benchmark("pose_accuracy", *args)


@pytest.mark.slow
def test_matching_ceiling_benchmark_reports_every_row(data, weights):
    args = ("--data_path", str(data), "--load_weights_folder", str(weights))
    report = json.loads(run_benchmark("matching_ceiling", *args, "--json"))
    assert report["images"] == 6 and report["settings"]["num_depth_bins"] == 8
    assert report["settings"]["max_depth_bin"] == pytest.approx(60.0)
    for row in diagnosis.CEILING_ROWS:
        assert report[f"{row}_static_abs_rel"] > 0, row
    assert report["cost_volume_use"]["static_median"] >= 0
    text = run_benchmark("matching_ceiling", *args)
    assert "| the single-frame teacher |" in text and "Zeroing the cost volume" in text


@pytest.mark.slow
def test_the_diagnosis_scripts_fail_in_one_line(data, weights, tmp_path):
    import subprocess
    import sys

    from helpers import ROOT

    for name in ("pose_accuracy", "matching_ceiling"):
        cmd = [sys.executable, "-m", f"benchmarks.{name}", "--data_path", str(tmp_path)]
        result = subprocess.run(
            [*cmd, "--load_weights_folder", str(weights)], capture_output=True, text=True, cwd=ROOT
        )
        assert result.returncode == 2
        assert result.stderr.strip().endswith("val_files.txt"), result.stderr
        assert "Traceback" not in result.stderr


def test_load_test_set_reads_the_val_lines_with_their_true_poses(data):
    test_set = load_test_set(data, "synthetic", H, W, frames=(0, -1), lines="val")
    assert len(test_set.dataset) == 6 and test_set.dataset.load_true_poses
    assert ("true_pose", -1) in test_set.dataset[0]
    with pytest.raises(ValueError, match="argument 'lines' must be 'test'"):
        load_test_set(data, "eigen", H, W, lines="val")


@pytest.mark.slow
def test_matching_ceiling_with_a_truthful_pose_net(data):
    """A pose net that returns the true poses (metres): the true poses in its
    unit are its own, so the network's rows agree, and the ceiling's own cost
    volume on F_ms is the network's lowest cost. Turned by 3 degrees, the pose
    net's rows change and the true-pose rows do not."""
    options = architecture_options(num_depth_bins=16, max_depth_bin_scale=2.0)
    torch.manual_seed(0)
    nets = build_networks(options).eval()
    nets.min_depth_bin, nets.max_depth_bin = 1.0, 30.0
    reports = []
    for turn in (0.0, 3.0):
        nets.pose = TruthPoseNet(data, turn=turn)
        reports.append(diagnosis.matching_ceiling(nets, data, "val"))
    # A random network hardly reads its cost volume, but it does read it.
    same, moved = (r["true_poses_change"]["static_median"] for r in reports)
    assert same <= 1e-6 and moved > max(same, 1e-7)
    truthful, turned = (r["rows"] for r in reports)
    for name in ("abs_rel", "static_abs_rel", "dynamic_abs_rel"):
        for row in ("network_true_poses", "features", "image", "image_full_resolution"):
            assert turned[row][name] == pytest.approx(truthful[row][name], rel=1e-6), row
        for a, b in (("network", "network_true_poses"), ("features_pose_net", "features")):
            assert truthful[a][name] == pytest.approx(truthful[b][name], rel=1e-5), a
    assert turned["features_pose_net"]["static_abs_rel"] != pytest.approx(
        truthful["features"]["static_abs_rel"], rel=1e-3
    )


@pytest.mark.slow
def test_matching_ceiling_without_weights_sweeps_the_image_at_any_size(data, tmp_path):
    args = ("--data_path", str(data), "--height", "64", "--width", "96")
    report = json.loads(run_benchmark("matching_ceiling", *args, "--depth_range", "1,60", "--json"))
    assert report["weights"] is None and report["settings"]["max_depth_bin"] == 60.0
    assert set(report["by_depth"]) == set(diagnosis.IMAGE_ROWS)
    for parts in report["by_depth"].values():
        assert [(r["from"], r["to"]) for r in parts] == list(
            zip(diagnosis.DEPTH_EDGES, diagnosis.DEPTH_EDGES[1:], strict=False)
        )
        assert sum(r["share"] for r in parts) == pytest.approx(1.0)
    # The sweep at full size with the true pose is near the truth where its bins reach.
    assert report["image_full_resolution_static_abs_rel"] < report["image_static_abs_rel"]
    import subprocess
    import sys

    from helpers import ROOT

    script = [sys.executable, "-m", "benchmarks.matching_ceiling"]
    result = subprocess.run(
        [*script, "--data_path", str(data)], capture_output=True, text=True, cwd=ROOT
    )
    assert result.returncode == 2 and "--height and --width" in result.stderr


def test_by_true_depth_scores_each_range_by_hand():
    from types import SimpleNamespace

    gt = np.array([[4.0, 10.0, 20.0, 50.0]])
    mask = np.array([[False, False, False, True]])  # the 50 m pixel moves: left out
    test_set = SimpleNamespace(gt_depths=[gt], dynamic_masks=[mask])
    depth = np.array([[2.0, 5.0, 12.0, 1.0]])  # x2 by the static medians (10 / 5)
    parts = diagnosis.by_true_depth(test_set, depth[None])
    assert [p["share"] for p in parts] == pytest.approx([1 / 3, 1 / 3, 1 / 3, 0.0])
    assert [p["abs_rel"] for p in parts[:3]] == pytest.approx([0.0, 0.0, 0.2])
    assert parts[3]["abs_rel"] is None
