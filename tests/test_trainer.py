"""The trainer end to end, at tiny sizes on generated synthetic data: each
recipe trains (its loss falls) and writes ManyDepth-layout checkpoints; a run
killed with SIGKILL and resumed ends bitwise where an uninterrupted run ends;
SIGTERM saves; the freeze schedule keeps the LR schedule; torchrun with two
gloo processes keeps the ranks identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mfdgeo.metrics import evaluate_dataset
from mfdgeo.models import load_manydepth
from mfdgeo.train import checkpoint, hooks
from mfdgeo.train.config import parse_config
from mfdgeo.train.data import data_motion_masks
from mfdgeo.train.evaluate import main as evaluate_main
from mfdgeo.train.evaluation import evaluate, load_test_set
from mfdgeo.train.logging import read_metrics
from mfdgeo.train.make_masks import main as make_masks_main
from mfdgeo.train.networks import build_networks, disparity_to_depth
from mfdgeo.train.train import main
from mfdgeo.train.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--dataset",
    "synthetic",
    "--split",
    "synthetic",
    "--height",
    "64",
    "--width",
    "96",
    "--batch_size",
    "2",
    "--num_workers",
    "0",
    "--num_depth_bins",
    "16",
    "--threads",
    "1",
    "--log_frequency",
    "1",
    "--num_val_images",
    "2",
]


@pytest.fixture(scope="module")
def data(synthetic_data):
    # The sparse layout: few moving pixels, so that a few steps of every recipe
    # visibly lower the loss (the traffic layout is the pipeline tests' data).
    # Read only: 6 training lines, 3 batches of 2 per epoch.
    return synthetic_data(sequences=3, frames=8, width=128, height=64, layout="sparse")


@pytest.fixture(scope="module")
def teacher_run(data, module_tmp):
    """A stage-1 teacher, for the recipes that start from one."""
    log_dir = module_tmp("teacher")
    main(
        [
            *TINY,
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
            *TINY,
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


def args(data, log_dir, name, *extra):
    return [
        *TINY,
        "--data_path",
        str(data),
        "--log_dir",
        str(log_dir),
        "--model_name",
        name,
        *extra,
    ]


def losses(run: Path) -> list[float]:
    return [line["loss"] for line in read_metrics(run / "metrics.jsonl") if "loss" in line]


def mean(values):
    return sum(values) / len(values)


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
    # mfdgeo.train.evaluate of the saved folder gives the numbers of the trained networks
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
    from mfdgeo.train.datasets import KITTIRawDataset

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
    from mfdgeo.train.datasets import KITTIRawDataset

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


def run_in_subprocess(argv):
    return subprocess.Popen(
        [sys.executable, "-m", "mfdgeo.train.train", *argv],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_step(run: Path, step: int, process, timeout: float = 120.0) -> None:
    start = time.time()
    while time.time() - start < timeout:
        if process.poll() is not None:
            raise AssertionError(f"the run ended early: {process.communicate()[1][-2000:]}")
        path = run / "metrics.jsonl"
        if path.is_file() and any(line.get("step", 0) >= step for line in read_metrics(path)):
            return
        time.sleep(0.05)
    raise AssertionError(f"no step {step} within {timeout} s")


def test_a_run_killed_mid_epoch_resumes_bitwise(tmp_path, data):
    common = [
        "--recipe",
        "manydepth",
        "--num_epochs",
        "3",
        "--checkpoint_steps",
        "2",
        "--keep_step_checkpoints",
        "1",
        "--save_frequency",
        "3",
        "--max_steps",
        "7",
        "--pytorch_random_seed",
        "3",
    ]
    main(args(data, tmp_path, "whole", *common))
    killed = run_in_subprocess(args(data, tmp_path, "killed", *common))
    wait_for_step(tmp_path / "killed", 5, killed)  # epoch 1, after the resume file of step 4
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    state = checkpoint.read_state(tmp_path / "killed" / "resume.pt")
    assert 4 <= state["step"] < 7 and state["batch_in_epoch"] > 0  # mid-epoch
    main(args(data, tmp_path, "killed", *common, "--resume"))
    whole = checkpoint.read_state(tmp_path / "whole" / "resume.pt")
    resumed = checkpoint.read_state(tmp_path / "killed" / "resume.pt")
    assert resumed["step"] == whole["step"] == 7
    for net, state in whole["models"].items():
        for name, value in state.items():
            assert torch.equal(value, resumed["models"][net][name]), f"{net}.{name}"
    assert resumed["depth_range"] == whole["depth_range"]
    assert torch.equal(resumed["rng"]["generator"], whole["rng"]["generator"])
    # The log holds each step once: what the killed run logged after its resume file is redone.
    logged = [line["step"] for line in read_metrics(tmp_path / "killed") if "loss" in line]
    assert logged == list(range(1, 8))


def test_sigterm_saves_a_resume_file_and_says_how_to_continue(tmp_path, data):
    process = run_in_subprocess(args(data, tmp_path, "term", "--recipe", "teacher"))
    wait_for_step(tmp_path / "term", 1, process)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM
    assert "--resume" in err
    assert checkpoint.read_state(tmp_path / "term" / "resume.pt")["step"] >= 1


def test_a_damaged_resume_file_falls_back_to_the_previous_one(tmp_path, data):
    main(
        args(
            data,
            tmp_path,
            "d",
            "--recipe",
            "teacher",
            "--max_steps",
            "3",
            "--checkpoint_steps",
            "1",
            "--keep_step_checkpoints",
            "2",
            "--save_optimizer",
        )
    )
    run = tmp_path / "d"
    names = sorted(p.name for p in (run / "models").iterdir())
    assert names == ["weights_0", "weights_step_2", "weights_step_3"]  # step 1's removed
    # ManyDepth's adam.pth: the optimiser of that step, the resume file's.
    adam = checkpoint.read_state(run / "models" / "weights_step_3" / "adam.pth")
    saved = checkpoint.read_state(run / "resume.pt")["optimizer"]
    assert adam["param_groups"] == saved["param_groups"]
    moments = [(adam["state"][k]["exp_avg"], saved["state"][k]["exp_avg"]) for k in adam["state"]]
    assert moments and all(torch.equal(a, b) for a, b in moments)
    (run / "resume.pt").write_bytes((run / "resume.pt").read_bytes()[:1000])  # truncated
    with pytest.warns(UserWarning, match=r"resume\.pt"):
        state = checkpoint.load_resume(run)
    assert state["step"] == 2  # resume.prev.pt, written one step earlier
    (run / "resume.prev.pt").write_bytes(b"not a checkpoint")
    with pytest.warns(UserWarning), pytest.raises(FileNotFoundError, match="no readable"):
        checkpoint.load_resume(run)


def test_too_small_a_split_is_one_line_before_training(tmp_path, data, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(args(data, tmp_path, "s", "--batch_size", "7"))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train_files.txt: 6 samples" in err[0]
    assert not (tmp_path / "s").exists()


def torchrun(data, log_dir, name, port, *extra):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        str(port),
        "-m",
        "mfdgeo.train.train",
        *args(
            data,
            log_dir,
            name,
            "--recipe",
            "manydepth",
            "--num_epochs",
            "6",
            "--save_frequency",
            "6",
            "--no_matching_augmentation",
            *extra,
        ),
    ]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return [json.loads((log_dir / name / "ranks" / f"rank{r}.json").read_text()) for r in (0, 1)]


def test_torchrun_two_gloo_processes_keep_identical_ranks_and_resume(tmp_path, data):
    ranks = torchrun(data, tmp_path, "ddp", 29531)
    assert ranks[0]["step"] == ranks[1]["step"] == 6  # 6 lines, 2 ranks x 2: a batch an epoch
    for key in ("weights_sha256", "min_depth_bin", "max_depth_bin"):
        assert ranks[0][key] == ranks[1][key], key
    assert ranks[0]["min_depth_bin"] != 0.1  # the range moved, the same way on both ranks
    values = losses(tmp_path / "ddp")
    assert len(values) == 6 and mean(values[-2:]) < mean(values[:2]), values
    # Stopped after 3 steps and resumed under torchrun: the same weights, bitwise.
    torchrun(data, tmp_path, "split", 29532, "--max_steps", "3")
    resumed = torchrun(data, tmp_path, "split", 29533, "--resume")
    assert resumed == ranks


def test_final_without_masks_for_the_split_is_one_line_before_training(tmp_path, data, capsys):
    empty = tmp_path / "masks"
    empty.mkdir()
    with pytest.raises(SystemExit) as exit_info:
        main(args(data, tmp_path, "f", "--recipe", "final", "--inconsistency_masks", str(empty)))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no mask for 6 of 6 training frames" in err[0]


# --- non-finite losses and updates (--non_finite) ---------------------------------


class Corrupt(hooks.Hook):
    """A fault: one parameter becomes NaN after step ``at`` (before the
    checkpoint hook sees the step)."""

    def __init__(self, at: int):
        self.at = at

    def after_step(self, trainer) -> None:
        if trainer.step == self.at:
            with torch.no_grad():
                next(trainer.nets.pose.parameters()).view(-1)[0] = float("nan")


def test_an_overflowing_update_stops_in_one_line_and_saves_nothing(tmp_path, data, capsys):
    # A finite learning rate whose step (lr x about 1 in Adam) overflows float32.
    with pytest.raises(SystemExit) as exit_info:
        main(args(data, tmp_path, "inf", "--learning_rate", "1e39", "--max_steps", "2"))
    assert exit_info.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    err = [line for line in err if not line.startswith("epoch ")]  # the progress bar's
    assert len(err) == 1, err
    # Step 1's update breaks the networks; step 2 finds it before its own update.
    assert err[0].startswith("python -m mfdgeo.train.train: error: step 2: parameter ")
    assert "is not finite; nothing saved" in err[0]
    assert "the last good checkpoint stays (none yet)" in err[0]
    run = tmp_path / "inf"
    assert not (run / "models").exists() and not (run / checkpoint.RESUME).exists()


def test_a_broken_model_is_never_checkpointed_and_the_last_good_one_stays(tmp_path, data):
    config = parse_config(
        args(data, tmp_path, "bad", "--checkpoint_steps", "1", "--max_steps", "3")
    )
    trainer = Trainer(config, hooks_=[Corrupt(at=2), *hooks.default_hooks()])
    with pytest.raises(checkpoint.NonFiniteError) as error:
        trainer.train()
    message = str(error.value)
    assert message.startswith("step 2: parameter pose.") and "is not finite" in message
    assert "resume.pt, step 1" in message
    run = tmp_path / "bad"
    state = checkpoint.load_resume(run)
    assert state["step"] == 1
    assert all(
        torch.isfinite(v).all() for v in state["models"]["pose"].values() if v.is_floating_point()
    )
    assert sorted(p.name for p in (run / "models").iterdir()) == ["weights_step_1"]


def test_skip_undoes_a_non_finite_update_and_counts_it(tmp_path, data, monkeypatch):
    config = parse_config(args(data, tmp_path, "skip", "--non_finite", "skip", "--max_steps", "2"))
    trainer = Trainer(config)
    step = trainer.optimizer_step
    before = {}

    def corrupting_step(out, teacher_trains):
        if trainer.step == 1:  # the second update (the counter moves after it)
            before.update({k: v.clone() for k, v in trainer.nets.pose.state_dict().items()})
        step(out, teacher_trains)
        if trainer.step == 1:
            with torch.no_grad():
                next(trainer.nets.pose.parameters()).view(-1)[0] = float("inf")

    monkeypatch.setattr(trainer, "optimizer_step", corrupting_step)
    last = trainer.train()
    assert trainer.skipped_steps == 1 and last["skipped_steps"] == 1
    assert trainer.first_non_finite() is None
    after = trainer.nets.pose.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())  # the update undone
    lines = read_metrics(tmp_path / "skip" / "metrics.jsonl")
    assert [line.get("skipped_steps") for line in lines if "loss" in line] == [0, 1]
    assert checkpoint.load_resume(tmp_path / "skip")["skipped_steps"] == 1
