"""Runs that stop and go on, at tiny sizes on generated synthetic data: a
run killed with SIGKILL and resumed ends bitwise where an uninterrupted run
ends; SIGTERM saves; a damaged resume file falls back to the previous one;
torchrun with two gloo processes keeps the ranks identical and resumes; a
non-finite update is never checkpointed (--non_finite stop / skip)."""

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
from helpers import SPARSE_DATA, losses, mean
from helpers import tiny_run as args

from mfdgeo.cli.train import main
from mfdgeo.engine import checkpoint, hooks
from mfdgeo.engine.config import parse_config
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.engine.trainer import Trainer

pytestmark = pytest.mark.slow  # SIGKILL, torchrun: 180 s

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(synthetic_data):
    return synthetic_data(**SPARSE_DATA)


def run_in_subprocess(argv):
    return subprocess.Popen(
        [sys.executable, "-m", "mfdgeo.cli.train", *argv],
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
        "mfdgeo.cli.train",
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
    assert err[0].startswith("python -m mfdgeo.cli.train: error: step 2: parameter ")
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
    step, compute = trainer.optimizer_step, trainer.compute_loss
    before = {}

    def recording_loss(batch):
        if trainer.step == 1:  # the second step, before its forward pass (BatchNorm statistics)
            before.update({k: v.clone() for k, v in trainer.nets.pose.state_dict().items()})
        return compute(batch)

    def corrupting_step(out, teacher_trains):
        step(out, teacher_trains)
        if trainer.step == 1:  # the second update (the counter moves after it)
            with torch.no_grad():
                next(trainer.nets.pose.parameters()).view(-1)[0] = float("inf")

    monkeypatch.setattr(trainer, "compute_loss", recording_loss)
    monkeypatch.setattr(trainer, "optimizer_step", corrupting_step)
    last = trainer.train()
    assert trainer.skipped_steps == 1 and last["skipped_steps"] == 1
    assert trainer.first_non_finite() is None
    after = trainer.nets.pose.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())  # the whole step undone
    lines = read_metrics(tmp_path / "skip" / "metrics.jsonl")
    assert [line.get("skipped_steps") for line in lines if "loss" in line] == [0, 1]
    assert checkpoint.load_resume(tmp_path / "skip")["skipped_steps"] == 1
