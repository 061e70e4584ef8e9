"""The trainer end to end, at tiny sizes on generated synthetic data: each
recipe trains (its loss falls) and writes ManyDepth-layout checkpoints; the
freeze schedule keeps the LR schedule; the bins start from a teacher's depth.
(Resume, signals, torchrun and non-finite updates: tests/test_trainer_resume.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers import SPARSE_DATA, TINY_RUN, losses, mean
from helpers import tiny_run as args

from mfdgeo.cli.evaluate import main as evaluate_main
from mfdgeo.cli.make_masks import main as make_masks_main
from mfdgeo.cli.train import main
from mfdgeo.data.loading import data_motion_masks
from mfdgeo.engine import checkpoint
from mfdgeo.engine.networks import build_networks, disparity_to_depth
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.metrics import evaluate_dataset
from mfdgeo.models import load_manydepth
from mfdgeo.tasks.evaluation import evaluate, load_test_set

pytestmark = pytest.mark.slow  # tiny training runs: 200 s

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(synthetic_data):
    # Read only (the traffic layout is the pipeline tests' data).
    return synthetic_data(**SPARSE_DATA)


@pytest.fixture(scope="module")
def teacher_run(data, module_tmp):
    """A stage-1 teacher, for the recipes that start from one."""
    log_dir = module_tmp("teacher")
    main(
        [
            *TINY_RUN,
            "--data_path",
            str(data),
            "--log_dir",
            str(log_dir),
            "--model_name",
            "t",
            "--recipe",
            "teacher",
            "--num_epochs",
            "1",
        ]
    )
    drop_resume_files(log_dir / "t")
    return log_dir / "t" / "models" / "weights_0"


@pytest.fixture(scope="module")
def stage_3(data, teacher_run, module_tmp):
    """A stage-2 network from the teacher, and stage 3's masks of both."""
    log_dir = module_tmp("stage2")
    main(
        [
            *TINY_RUN,
            "--data_path",
            str(data),
            "--log_dir",
            str(log_dir),
            "--model_name",
            "i",
            "--recipe",
            "inconsistent",
            "--num_epochs",
            "1",
            "--mono_weights_folder",
            str(teacher_run),
        ]
    )
    drop_resume_files(log_dir / "i")
    inconsistent = log_dir / "i" / "models" / "weights_0"
    masks = log_dir / "masks"
    make_masks_main(
        [
            "--teacher_folder",
            str(teacher_run),
            "--inconsistent_folder",
            str(inconsistent),
            "--data_path",
            str(data),
            "--split",
            "synthetic",
            "--dataset",
            "synthetic",
            "--out",
            str(masks),
            "--no_progress",
        ]
    )
    return inconsistent, masks


def drop_resume_files(run: Path) -> None:
    """A fixture's finished run needs no resume files (0.5 GB each here)."""
    for name in (checkpoint.RESUME, checkpoint.PREVIOUS_RESUME):
        (run / name).unlink(missing_ok=True)


RECIPE_FILES = {
    "teacher": {"mono_encoder.pth", "mono_depth.pth", "pose_encoder.pth", "pose.pth"},
    "manydepth": {
        "encoder.pth",
        "depth.pth",
        "pose_encoder.pth",
        "pose.pth",
        "mono_encoder.pth",
        "mono_depth.pth",
    },
}
RECIPE_FILES["inconsistent"] = RECIPE_FILES["final"] = RECIPE_FILES["manydepth"]


def recipe_args(recipe, teacher_run, stage_3):
    if recipe == "inconsistent":
        return ["--mono_weights_folder", str(teacher_run)]
    if recipe == "final":  # the pipeline's initialisation: teacher of stage 1, pose of stage 2
        inconsistent, masks = stage_3
        return [
            "--inconsistency_masks",
            str(masks),
            "--mono_weights_folder",
            str(teacher_run),
            "--load_weights_folder",
            str(inconsistent),
            "--models_to_load",
            "pose_encoder",
            "pose",
        ]
    return []


@pytest.mark.parametrize("recipe", ["teacher", "manydepth", "inconsistent", "final"])
def test_each_recipe_trains_and_checkpoints(tmp_path, data, teacher_run, stage_3, recipe):
    extra = recipe_args(recipe, teacher_run, stage_3 if recipe == "final" else None)
    main(
        args(
            data,
            tmp_path,
            recipe,
            "--recipe",
            recipe,
            "--num_epochs",
            "4",
            "--save_frequency",
            "2",
            "--no_matching_augmentation",
            *extra,
        )
    )
    run = tmp_path / recipe
    values = losses(run)
    assert len(values) == 12
    assert mean(values[-3:]) < 0.9 * mean(values[:3]), values
    assert sorted(p.name for p in (run / "models").iterdir()) == ["weights_1", "weights_3"]
    files = {p.name for p in (run / "models" / "weights_3").iterdir()}
    assert RECIPE_FILES[recipe] | {"opt.json"} <= files
    assert "adam.pth" not in files  # only with --save_optimizer: resume.pt holds the optimiser
    nets = checkpoint.load_networks(run / "models" / "weights_3")
    assert (nets.depth is None) == (recipe == "teacher")
    validation = [line for line in read_metrics(run / "metrics.jsonl") if "val/abs_rel" in line]
    assert len(validation) == 4 and all(0 < line["val/abs_rel"] < 10 for line in validation)
    assert (run / "resume.pt").is_file() and (run / "opt.json").is_file()
    # mfdgeo.cli.evaluate of the saved folder gives the numbers of the trained networks
    # themselves (the resume file's states, the tracker's bins), evaluated in memory.
    report = tmp_path / "eval.json"
    mode = ["--eval_teacher"] if recipe == "teacher" else []
    folder = run / "models" / "weights_3"
    evaluate_main(
        [
            "--load_weights_folder",
            str(folder),
            "--data_path",
            str(data),
            "--eval_split",
            "synthetic",
            "--json",
            str(report),
            *mode,
        ]
    )
    state = checkpoint.read_state(run / "resume.pt")
    trained = build_networks(state["options"])
    for name, net in trained.modules().items():
        net.load_state_dict(state["models"][name])
    trained.min_depth_bin = state["depth_range"]["min_depth_bin"]
    trained.max_depth_bin = state["depth_range"]["max_depth_bin"]
    test_set = load_test_set(data, "synthetic", 64, 96, frames=(0, -1))
    expected = evaluate(trained.eval(), test_set, mode="teacher" if mode else "multi_frame")
    saved = json.loads(report.read_text())
    for name in ("abs_rel", "rmse", "a1", "dynamic_abs_rel", "static_abs_rel"):
        assert saved[name] == pytest.approx(expected[name], rel=1e-9, abs=1e-12), name


def test_manydepth_recipe_writes_folders_manydepth_reads(tmp_path, data):
    main(args(data, tmp_path, "m", "--recipe", "manydepth", "--max_steps", "2"))
    folder = tmp_path / "m" / "models" / "weights_0"
    theirs = load_manydepth(folder)  # ManyDepth's format, read strictly
    state = checkpoint.read_state(tmp_path / "m" / "resume.pt")
    ours = state["models"]["depth"]
    for name, value in theirs["depth"].state_dict().items():
        assert torch.equal(value, ours[name]), name
    assert theirs["min_depth_bin"] == pytest.approx(state["depth_range"]["min_depth_bin"])
    assert theirs["height"] == 64 and theirs["width"] == 96


def test_inconsistent_recipe_starts_the_bins_from_the_teachers_depth(tmp_path, data, teacher_run):
    main(
        args(
            data,
            tmp_path,
            "i",
            "--recipe",
            "inconsistent",
            "--max_steps",
            "1",
            "--mono_weights_folder",
            str(teacher_run),
        )
    )
    teacher = checkpoint.load_networks(teacher_run).teacher
    from mfdgeo.data.kitti import KITTIRawDataset

    lines = data / "splits" / "synthetic" / "train_files.txt"
    dataset = KITTIRawDataset(data, lines, 64, 96, frame_idxs=(0,))
    minima, maxima = [], []
    with torch.no_grad():
        for i in range(len(dataset)):  # 6 lines: fewer than the 4 batches of 2 it may use
            image = dataset[i][("color", 0, 0)][None]
            depth = disparity_to_depth(teacher(image)[("disp", 0)], (64, 96), 0.1, 100.0)
            minima.append(float(depth.min()))
            maxima.append(float(depth.max()))
    line = read_metrics(tmp_path / "i" / "metrics.jsonl")[0]
    # Frozen teacher: the range is its own, not ManyDepth's 0.1 .. 10, and does not move.
    assert line["min_depth_bin"] == pytest.approx(max(0.1, 0.9 * mean(minima)), rel=1e-5)
    assert line["max_depth_bin"] == pytest.approx(1.1 * mean(maxima), rel=1e-5)


def test_val_steps_validate_static_and_dynamic_regions_during_an_epoch(tmp_path, data):
    main(
        args(
            data,
            tmp_path,
            "v",
            "--recipe",
            "teacher",
            "--max_steps",
            "3",
            "--val_steps",
            "2",
            "--save_frequency",
            "9",
        )
    )
    lines = [line for line in read_metrics(tmp_path / "v") if "val/abs_rel" in line]
    assert [line["step"] for line in lines] == [2, 3]  # every 2 steps, and at the last one
    # The last one is the saved teacher on the first 2 val lines, with the data's motion masks.
    from mfdgeo.data.kitti import KITTIRawDataset

    teacher = checkpoint.load_networks(tmp_path / "v" / "models" / "weights_0").teacher
    val = KITTIRawDataset(
        data,
        data / "splits" / "synthetic" / "val_files.txt",
        64,
        96,
        frame_idxs=(0,),
        is_train=False,
        img_ext=".png",
        load_depth=True,
        intrinsics="calibration",
    )
    gts, preds = [], []
    with torch.no_grad():
        for i in range(2):
            sample = val[i]
            disp = teacher(sample[("color", 0, 0)][None])[("disp", 0)]
            preds.append(disp_to_depth_np(disp))
            gts.append(sample["depth_gt"][0].numpy())
    masks = data_motion_masks(data, val.entries[:2])
    expected = evaluate_dataset(gts, preds, [masks[0], masks[1]], crop=None, max_depth=80.0)
    for name in ("abs_rel", "static_abs_rel", "dynamic_abs_rel", "a1"):
        assert lines[-1]["val/" + name] == pytest.approx(expected[name], rel=1e-6), name
    assert lines[-1]["val/static_abs_rel"] != lines[-1]["val/dynamic_abs_rel"]


def disp_to_depth_np(disp):
    return disparity_to_depth(disp, (64, 96), 0.1, 100.0)[0, 0].numpy()


def test_freezing_keeps_the_lr_schedule_and_fixes_teacher_pose_and_bins(tmp_path, data):
    main(
        args(
            data,
            tmp_path,
            "f",
            "--recipe",
            "manydepth",
            "--num_epochs",
            "3",
            "--scheduler_step_size",
            "1",
            "--freeze_teacher_epoch",
            "1",
        )
    )
    lines = [line for line in read_metrics(tmp_path / "f" / "metrics.jsonl") if "loss" in line]
    by_epoch = {}
    for line in lines:
        by_epoch.setdefault(line["epoch"], []).append(line)
    # StepLR goes on after freezing (ManyDepth's rebuilt optimiser never decays, #46).
    assert [by_epoch[e][0]["lr"] for e in range(3)] == pytest.approx([1e-4, 1e-5, 1e-6])
    frozen = [(line["min_depth_bin"], line["max_depth_bin"]) for line in lines[3:]]
    assert len(set(frozen)) == 1 and lines[0]["min_depth_bin"] != lines[3]["min_depth_bin"]
    first = checkpoint.load_networks(tmp_path / "f" / "models" / "weights_0")
    last = checkpoint.load_networks(tmp_path / "f" / "models" / "weights_2")
    for net in ("teacher", "pose"):
        a, b = getattr(first, net).state_dict(), getattr(last, net).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), net
    a, b = first.depth.state_dict(), last.depth.state_dict()
    assert not all(torch.equal(a[k], b[k]) for k in a)


def test_too_small_a_split_is_one_line_before_training(tmp_path, data, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(args(data, tmp_path, "s", "--batch_size", "7"))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train_files.txt: 6 samples" in err[0]
    assert not (tmp_path / "s").exists()


def test_final_without_masks_for_the_split_is_one_line_before_training(tmp_path, data, capsys):
    empty = tmp_path / "masks"
    empty.mkdir()
    with pytest.raises(SystemExit) as exit_info:
        main(args(data, tmp_path, "f", "--recipe", "final", "--inconsistency_masks", str(empty)))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no mask for 6 of 6 training frames" in err[0]


def test_matching_poses_truth_feeds_the_true_poses_to_the_cost_volume(tmp_path, data, monkeypatch):
    """--matching_poses truth: each step's cost volume gets the drive's true
    T (metres, from poses.txt) in the pose net's unit, and the saved run's
    evaluation matches with them too."""
    import numpy as np

    from mfdgeo.engine import networks, step
    from mfdgeo.engine.networks import batch_depth

    seen = []

    def recording(true_T, net_T):
        out = networks.truth_in_network_unit(true_T, net_T)
        seen.append((true_T.clone(), out.clone()))
        return out

    monkeypatch.setattr(step, "truth_in_network_unit", recording)
    main(args(data, tmp_path, "o", "--recipe", "manydepth", "--max_steps", "2",
              "--matching_poses", "truth"))  # fmt: skip
    assert len(seen) == 2  # once a step
    for true_T, used in seen:
        steps = true_T[:, 0, :3, 3].norm(dim=-1)
        assert ((steps > 0.4) & (steps < 2.0)).all()  # the generator's 0.5-1.5 m a frame
        torch.testing.assert_close(used[..., :3, :3], true_T[..., :3, :3])
    folder = tmp_path / "o" / "models" / "weights_0"
    nets = checkpoint.load_networks(folder)
    assert nets.options["matching_poses"] == "truth"
    test_set = load_test_set(data, "synthetic", 64, 96, frames=(0, -1))
    batch = torch.utils.data.default_collate([test_set.dataset[i] for i in range(2)])
    with_truth = batch_depth(nets, batch, device="cpu")
    nets.options["matching_poses"] = "pose_net"
    with_pose_net = batch_depth(nets, batch, device="cpu")
    assert not torch.allclose(with_truth["poses"], with_pose_net["poses"])
    np.testing.assert_allclose(
        with_truth["poses"][:, 0, :3, :3], batch[("true_pose", -1)][:, :3, :3], atol=1e-6
    )


def test_matching_poses_truth_without_poses_is_one_line(tmp_path, synthetic_data, capsys):
    copy = synthetic_data(into=tmp_path / "data", **SPARSE_DATA)
    drive = next(copy.glob("*/*_drive_0001_sync"))
    (drive / "poses.txt").unlink()
    with pytest.raises(SystemExit) as exit_info:
        main(args(copy, tmp_path, "p", "--recipe", "manydepth", "--matching_poses", "truth"))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no true poses" in err[0] and "poses.txt" in err[0], err
