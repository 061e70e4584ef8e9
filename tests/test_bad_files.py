"""Corrupt calibration, velodyne and ground-truth files (issue 20): each
reader raises one ValueError naming the file and the field; the trainer
stops on a corrupt file with one line naming it; evaluation counts the test
images without ground truth it leaves out, and --strict_gt refuses them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import SPARSE_DATA, architecture_options, error_lines, tiny_run
from PIL import Image

from mfdgeo.cli import evaluate as ev
from mfdgeo.cli.train import main as train_main
from mfdgeo.data import scene_writer, scenes
from mfdgeo.data.kitti_format import generate_depth_map, load_velodyne_points
from mfdgeo.engine.checkpoint import save_weights
from mfdgeo.engine.networks import build_networks
from mfdgeo.metrics import evaluate_dataset
from mfdgeo.tasks import evaluation

W, H = 128, 64
CAM, VELO = "calib_cam_to_cam.txt", "calib_velo_to_cam.txt"
DATE = "2011_01_01"
VAL_DRIVE = f"{DATE}/{DATE}_drive_0002_sync"
TEST_DRIVE = f"{DATE}/{DATE}_drive_0003_sync"


def set_field(path: Path, key: str, value: bytes) -> None:
    """Replaces the values of ``key`` in a calibration file, bytes as given."""
    lines = path.read_bytes().split(b"\n")
    index = next(i for i, line in enumerate(lines) if line.startswith(key.encode() + b":"))
    lines[index] = key.encode() + b": " + value
    path.write_bytes(b"\n".join(lines))


@pytest.fixture
def calibrated(tmp_path):
    """A drive's calibration as the synthetic generator writes it (KITTI's
    format), and a velodyne scan of three points in front of the camera."""
    scene_writer.write_calibration(str(tmp_path), scenes.intrinsics(W, H), W, H)
    points = np.array([[10.0, 0, 0, 0.5], [20.0, 1, 0.5, 0.5], [5.0, -0.5, 0, 0.5]], np.float32)
    points.tofile(tmp_path / "scan.bin")
    return tmp_path


def test_the_untouched_files_give_a_depth_map(calibrated):
    # The cases below fail through their corruption, not through the fixture.
    depth = generate_depth_map(calibrated, calibrated / "scan.bin")
    assert depth.shape == (H, W)
    # Depth is the velodyne's x less the camera's 0.27 m behind it (scenes.VELO_TRANSLATION).
    assert sorted(depth[depth > 0].tolist()) == pytest.approx([4.73, 9.73, 19.73])


K = scenes.intrinsics(W, H)


def p_rect(*, fx=K[0, 0], fy=K[1, 1], cx="65", last_row="0 0 1 0") -> bytes:
    """P_rect_02's values as write_calibration writes them (cx, cy 1-based: 65, 33)."""
    return f"{fx} 0 {cx} 0 0 {fy} 33 0 {last_row}".encode()


# (file, key, new values or None for the whole file, what the message says besides the file)
BAD_CALIBRATION = {
    "binary_file": (CAM, None, b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "line 1: not text"),
    "binary_values": (CAM, "P_rect_02", b"\xff\xfe\x00\x01", "line 4 (P_rect_02): not text"),
    "short_P_rect": (CAM, "P_rect_02", p_rect()[: p_rect().rindex(b" ")], "P_rect_02 holds 11"),
    "zero_fx": (CAM, "P_rect_02", p_rect(fx=0), "P_rect_02 has focal lengths fx 0,"),
    "negative_fy": (CAM, "P_rect_02", p_rect(fy=-5), "P_rect_02 has focal lengths"),
    "nan": (CAM, "P_rect_02", p_rect(cx="nan"), "P_rect_02 holds a non-finite value (nan"),
    "singular_K": (CAM, "P_rect_02", p_rect(last_row="0 0 0 1"), "P_rect_02's intrinsics"),
    "short_R_rect": (CAM, "R_rect_00", b"1 0 0 0 1 0 0 0", "R_rect_00 holds 8 values"),
    "singular_R_rect": (CAM, "R_rect_00", b"1 0 0 0 1 0 0 0 0", "R_rect_00 is not invertible"),
    "zero_image_size": (CAM, "S_rect_02", b"0 0", "S_rect_02 (width height) is 0 0"),
    "fractional_image_size": (CAM, "S_rect_02", b"128.5 64", "S_rect_02 (width height)"),
    "singular_velo_R": (VELO, "R", b"0 -1 0 0 -1 0 1 0 0", ": R is not invertible"),
    "short_T": (VELO, "T", b"0 0", ": T holds 2 values, expected 3"),
    "inf_T": (VELO, "T", b"0 inf 0", ": T holds a non-finite value (inf at position 2"),
}


@pytest.mark.parametrize("case", BAD_CALIBRATION)
def test_a_bad_calibration_file_is_one_value_error_naming_file_and_field(calibrated, case):
    name, key, value, says = BAD_CALIBRATION[case]
    path = calibrated / name
    if key is None:
        path.write_bytes(value)
    else:
        set_field(path, key, value)
    with pytest.raises(ValueError) as error:
        generate_depth_map(calibrated, calibrated / "scan.bin")
    message = str(error.value)
    assert message.startswith(f"calibration file {path}") and says in message, message
    assert "\n" not in message


def test_a_velodyne_file_of_17_bytes_names_the_file_and_its_size(calibrated):
    scan = calibrated / "scan.bin"
    scan.write_bytes(scan.read_bytes()[:17])
    with pytest.raises(ValueError, match="not a whole number of 16-byte points") as error:
        generate_depth_map(calibrated, scan)
    assert str(error.value).startswith(f"velodyne file {scan}: 17 bytes")


def test_a_non_finite_velodyne_point_is_an_error_not_a_dropped_point(calibrated):
    scan = calibrated / "scan.bin"
    points = np.fromfile(scan, np.float32).reshape(-1, 4)
    points[1, 2] = np.nan
    points.tofile(scan)
    with pytest.raises(ValueError) as error:
        load_velodyne_points(scan)
    assert str(error.value) == (
        f"velodyne file {scan}: 1 of 3 points have a non-finite x, y or z (the first: point 1)"
    )
    points[1, 2], points[2, 3] = 0.5, np.inf  # the reflectance is not used: kept
    points.tofile(scan)
    assert len(load_velodyne_points(scan)) == 3


# --- the trainer on a copied synthetic run ----------------------------------------


@pytest.fixture
def data_copy(synthetic_data, tmp_path):
    # The trainer tests' data (rendered once a session), copied to corrupt.
    return synthetic_data(into=tmp_path / "data", **SPARSE_DATA)


@pytest.mark.slow
def test_training_on_a_corrupt_calibration_file_stops_in_one_line(data_copy, tmp_path, capsys):
    calibration = data_copy / DATE / CAM
    set_field(calibration, "P_rect_02", p_rect(fx=0))
    with pytest.raises(SystemExit) as exit_info:
        train_main(tiny_run(data_copy, tmp_path / "logs", "run", "--max_steps", "1"))
    assert exit_info.value.code == 2
    err = error_lines(capsys)
    assert len(err) == 1, err
    assert err[0].startswith(
        f"python -m mfdgeo.cli.train: error: calibration file {calibration}: P_rect_02 "
        "has focal lengths fx 0,"
    )
    assert not (tmp_path / "logs" / "run" / "metrics.jsonl").exists()  # before the first step


@pytest.mark.slow
def test_training_on_a_corrupt_velodyne_file_stops_in_one_line(data_copy, tmp_path, capsys):
    # Validation's ground truth comes from the velodyne points; the check before
    # the first step finds the damaged scan.
    scan = data_copy / VAL_DRIVE / "velodyne_points" / "data" / "0000000001.bin"
    scan.write_bytes(scan.read_bytes()[:17])
    with pytest.raises(SystemExit) as exit_info:
        train_main(
            tiny_run(data_copy, tmp_path / "logs", "run", "--max_steps", "1", "--val_steps", "1")
        )
    assert exit_info.value.code == 2
    err = error_lines(capsys)
    assert len(err) == 1, err
    assert err[0].startswith(
        f"python -m mfdgeo.cli.train: error: velodyne file {scan}: 17 bytes, not a whole"
    )
    assert not (tmp_path / "logs" / "run" / "metrics.jsonl").exists()  # before the first step


# --- evaluation: test images without ground truth ---------------------------------


def test_the_scorer_and_the_strict_check_agree_on_images_without_ground_truth():
    gts = [np.full((4, 6), 5.0), np.full((4, 6), np.nan), np.zeros((4, 6)), np.full((4, 6), 90.0)]
    gts[3][0, 0] = 7.0  # one pixel in range: evaluated
    preds = [np.full((4, 6), 4.0)] * 4
    result = evaluate_dataset(gts, preds, crop=None)
    assert (result["images"], result["skipped"], result["skipped_indices"]) == (2, 2, [1, 2])
    test_set = evaluation.EvalSet("hand", None, gts, None, None)
    assert evaluation.images_without_ground_truth(test_set) == [1, 2]


@pytest.fixture
def weights(tmp_path):
    nets = build_networks(architecture_options(width=W)).eval()
    nets.min_depth_bin, nets.max_depth_bin = 0.5, 40.0
    save_weights(tmp_path / "weights", nets, architecture_options(width=W))
    return tmp_path / "weights"


def test_evaluation_counts_and_names_an_image_without_ground_truth(
    data_copy, weights, tmp_path, capsys
):
    # The third test line's dense ground truth holds no pixel.
    gt = data_copy / TEST_DRIVE / "proj_depth" / "groundtruth" / "image_02" / "0000000003.png"
    empty = np.zeros_like(np.asarray(Image.open(gt)))
    assert empty.dtype == np.uint16
    Image.fromarray(empty).save(gt)
    argv = ["--load_weights_folder", str(weights), "--data_path", str(data_copy)]
    argv += ["--eval_split", "synthetic", "--num_workers", "0", "--device", "cpu"]
    out = tmp_path / "metrics.json"
    ev.main([*argv, "--json", str(out)])
    result = json.loads(out.read_text())
    assert (result["images"], result["skipped"], result["skipped_indices"]) == (5, 1, [2])
    printed = capsys.readouterr().out
    assert "on synthetic (6 images)" in printed
    said = [line for line in printed.splitlines() if "no valid ground-truth pixel" in line]
    assert said == [
        f"   1 of 6 test images have no valid ground-truth pixel (the first: index 2, {gt}): "
        "left out, the metrics are over 5 images"
    ]

    with pytest.raises(SystemExit) as exit_info:
        ev.main([*argv, "--strict_gt"])
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert captured.err == (
        "python -m mfdgeo.cli.evaluate: error: --strict_gt: 1 of 6 test images have no "
        f"valid ground-truth pixel (the first: index 2, {gt})\n"
    )
    assert "-> Evaluating" not in captured.out  # refused before predicting
