"""The synthetic data's motion ground truth and the ideal-matcher ceiling
of M_i (mfdgeo.data.motion_truth, benchmarks/mask_oracle.py)."""

import json

import numpy as np
import pytest
from helpers import run_benchmark

from mfdgeo.data import motion_truth, scenes
from mfdgeo.data.kitti import read_split

K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 20.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("speed,factor", [(0.0, 1.0), (0.5, 2.0), (0.75, 4.0), (-1.0, 0.5)])
def test_ideal_depth_explains_motion_along_the_view_with_the_closed_form(speed, factor):
    """The camera drives 1 m forward between the source and the target frame;
    a car moves ``speed`` m along z in that time. A point at depth z then
    matches at z / (1 - speed): static 1x, half the camera's speed 2x, an
    oncoming car at 1 m a frame half the depth."""
    H, W = 40, 100
    depth = np.full((H, W), 12.0)
    cars = np.zeros((H, W), dtype=np.uint8)
    cars[5:15, 70:90] = 1  # off the epipole (the principal point), where depth is observable
    objects = [{"index": 0, "moving": speed != 0, "velocity": [0.0, 0.0, speed]}]
    target, source = np.eye(4), np.eye(4)
    target[2, 3] = 1.0
    ideal = motion_truth.ideal_inconsistent_depth(depth, cars, objects, target, source, K)
    np.testing.assert_allclose(ideal[5:15, 70:90], 12.0 * factor, rtol=0.008)
    assert (ideal[cars == 0] == 12.0).all()  # static pixels keep their depth


def test_a_car_keeping_pace_matches_at_the_farthest_depth():
    depth = np.full((40, 100), 8.0)
    cars = np.ones((40, 100), dtype=np.uint8)
    objects = [{"index": 0, "moving": True, "velocity": [0.0, 0.0, 1.0]}]
    target = np.eye(4)
    target[2, 3] = 1.0
    ideal = motion_truth.ideal_inconsistent_depth(depth, cars, objects, target, np.eye(4), K)
    off_axis = np.ones((40, 100), dtype=bool)
    off_axis[15:26, 45:56] = False
    assert ideal[off_axis].min() == motion_truth.SEARCH_DEPTHS[-1]


@pytest.fixture(scope="module")
def traffic(synthetic_data):
    return synthetic_data(sequences=3, frames=5, width=96, height=32, seed=2)


@pytest.mark.slow
def test_instance_masks_and_objects_agree_with_the_motion_mask(traffic):
    for folder, frame, side in read_split(traffic / "splits/synthetic/train_files.txt"):
        kinds = motion_truth.kind_map(traffic, folder, side, frame)
        from PIL import Image

        path = traffic / folder / "dynamic_mask/image_02" / f"{frame:010d}.png"
        moving = np.asarray(Image.open(path)) > 127
        np.testing.assert_array_equal(kinds != motion_truth.STATIC, moving)
    objects = motion_truth.load_objects(traffic, folder)
    assert {o["kind"] for o in objects} <= set(scenes.KINDS)
    assert any(o["kind"] == "same_direction" for o in objects)


@pytest.mark.slow
def test_motion_statistics_are_written_and_add_up(traffic):
    stats = json.loads((traffic / "motion.json").read_text())
    assert stats["layout"] == "traffic" and stats["frames"] == 15
    assert 0 < stats["moving_share"]["mean"] < 1
    assert sum(stats["moving_share"]["histogram"]) == 15
    for kind, row in stats["cars"].items():
        assert sum(row["speed_histogram"]) == row["car_frames"], kind
    # Followers keep pace: their speed relative to the camera is at most
    # 0.1 x 1.5 m a frame (plus the camera's 10 % jitter of its own speed).
    same = stats["cars"]["same_direction"]["speed_histogram"]
    assert same[0] == sum(same) > 0


@pytest.mark.parametrize("layout", ["traffic", "sparse"])
def test_each_layout_keeps_its_cars_and_kinds(layout):
    rng = np.random.default_rng([0, 1])
    scene = scenes.Scene(rng, 40, 6, scenes.DEFAULT_MOVING[layout], 1, layout)
    kinds = [b.kind for b in scene.boxes]
    assert kinds.count("parked") >= 5
    assert {"same_direction", "oncoming"} <= set(kinds)
    if layout == "traffic":  # followers in the adjacent lanes, rears 5-15 m ahead at frame 0
        beside = [
            b
            for b in scene.boxes
            if b.kind == "same_direction" and abs(abs(b.centre[0]) - scenes.LANE) < 1.0
        ]
        rears = [b.bounds(0)[0][2] for b in beside]
        assert len(beside) >= 2 and sum(5 <= z <= 15 for z in rears) >= 2
    with pytest.raises(ValueError, match="'layout' must be one of"):
        scenes.Scene(rng, 4, 0, 0, 1, "grid")


@pytest.mark.slow
def test_mask_oracle_benchmark_reports_the_ceiling_by_kind(traffic):
    report = json.loads(run_benchmark("mask_oracle", "--data_path", str(traffic), "--json"))
    assert report["frames"] == 3 and report["alignment"] == "mode"
    # Ideal depths leave static pixels consistent: the mode alignment finds the
    # true scale and nearly every moving pixel is flagged.
    assert report["precision"] > 0.99 and report["iou"] > 0.9
    assert set(report["by_kind"]) == set(motion_truth.MOVING_KINDS)
    assert report["by_kind"]["same_direction"]["recall"] > 0.9
    assert report["ground_recall_loss"] >= 0
    assert report["without_ground"]["recall"] >= report["recall"]
    # The paper's median alignment follows the many moving pixels.
    assert report["alignments"]["median"]["iou"] < report["iou"]
    assert "| mode | all moving |" in run_benchmark("mask_oracle", "--data_path", str(traffic))
