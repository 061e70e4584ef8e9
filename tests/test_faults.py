"""Faults injected into real training runs (tiny synthetic runs): each ends
in one line with a documented exit code and loses no finished work.

A failing validation, a missing or empty train image, missing neighbours,
resume with changed options, a full disk, stale temporary files and corrupt
weights. (NaN updates: tests/test_trainer.py; corrupt calibration and
velodyne files: tests/test_bad_files.py.)"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys

import pytest
import torch
from helpers import SPARSE_DATA, error_lines
from helpers import tiny_run as args

from mfdgeo import io
from mfdgeo.cli.train import main
from mfdgeo.data.kitti import KITTIRawDataset, read_split
from mfdgeo.engine import checkpoint
from mfdgeo.engine.checkpointer import set_learning_rate
from mfdgeo.engine.config import parse_config
from mfdgeo.engine.networks import build_networks
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.engine.trainer import Trainer

pytestmark = pytest.mark.slow  # fault injection into tiny runs: 100 s


@pytest.fixture(scope="module")
def data(synthetic_data):
    return synthetic_data(**SPARSE_DATA)  # read only


def fails(capsys, argv, code):
    """Runs the trainer, which must exit with ``code`` and one stderr line
    (the progress bars aside); returns the line."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == code
    lines = error_lines(capsys)
    assert len(lines) == 1, lines
    assert lines[0].startswith("python -m mfdgeo.cli.train: error: ")
    return lines[0]


def weights_of(folder):
    return {f.name: torch.load(f, weights_only=True) for f in sorted(folder.glob("*.pth"))}


def same_weights(a, b) -> bool:
    wa, wb = weights_of(a), weights_of(b)
    return wa.keys() == wb.keys() and all(
        wa[f].keys() == wb[f].keys()
        and all(torch.equal(torch.as_tensor(wa[f][k]), torch.as_tensor(wb[f][k])) for k in wa[f])
        for f in wa
    )


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


# --- a failing validation -----------------------------------------------------------


def fail_first_validation(monkeypatch, error: Exception) -> list[int]:
    """The trainer's first validation raises ``error``; returns the steps of
    every validation, as they happen."""
    validate = Trainer.validate
    calls = []

    def failing_once(self):
        calls.append(self.step)
        if len(calls) == 1:
            raise error
        return validate(self)

    monkeypatch.setattr(Trainer, "validate", failing_once)
    return calls


def test_a_failing_validation_loses_no_training_and_resumes_at_the_epochs_end(
    tmp_path, data, capsys, monkeypatch
):
    # A schedule that steps every epoch: resuming must not step it twice.
    extra = ("--num_epochs", "2", "--scheduler_step_size", "1")
    main(args(data, tmp_path, "whole", *extra))
    calls = fail_first_validation(monkeypatch, ValueError("missing velodyne points /data/x.bin"))
    line = fails(capsys, args(data, tmp_path, "cut", *extra), 2)
    assert line.startswith("python -m mfdgeo.cli.train: error: missing velodyne points /data/x.bin")
    assert line.endswith(f"(traceback: {tmp_path / 'cut' / 'error.log'})")
    assert "ValueError" in (tmp_path / "cut" / "error.log").read_text()
    state = checkpoint.load_resume(tmp_path / "cut")
    assert (state["epoch"], state["step"], state["epoch_trained"]) == (0, 3, True)
    main(args(data, tmp_path, "cut", *extra, "--resume"))
    assert calls == [3, 3, 6]  # epoch 0's validation again, no step trained twice
    for epoch in ("weights_0", "weights_1"):
        assert same_weights(
            tmp_path / "whole" / "models" / epoch, tmp_path / "cut" / "models" / epoch
        )
    lines = read_metrics(tmp_path / "cut" / "metrics.jsonl")
    assert [line["step"] for line in lines if "val/abs_rel" in line] == [3, 6]
    assert [line["step"] for line in lines if "loss" in line] == [1, 2, 3, 4, 5, 6]


def test_a_failing_mid_epoch_validation_is_redone_on_resume(tmp_path, data, capsys, monkeypatch):
    # Validation and a checkpoint due at step 2 of 3 in the epoch.
    extra = ("--max_steps", "4", "--val_steps", "2", "--checkpoint_steps", "2")
    main(args(data, tmp_path, "whole", *extra))
    calls = fail_first_validation(monkeypatch, FileNotFoundError("missing image /data/x.png"))
    fails(capsys, args(data, tmp_path, "cut", *extra), 2)
    state = checkpoint.load_resume(tmp_path / "cut")
    assert (state["step"], state["step_hooks_pending"]) == (2, True)
    assert not (tmp_path / "cut" / "models" / "weights_step_2").exists()
    main(args(data, tmp_path, "cut", *extra, "--resume"))
    assert calls == [2, 2, 3, 4]  # step 2's validation again, then the epoch's end and step 4's
    models = tmp_path / "whole" / "models"
    for name in ("weights_step_2", "weights_step_4", "weights_1"):
        assert same_weights(models / name, tmp_path / "cut" / "models" / name)
    lines = read_metrics(tmp_path / "cut" / "metrics.jsonl")
    assert [line["step"] for line in lines if "val/abs_rel" in line] == [2, 3, 4]


def test_a_resumed_learning_rate_is_the_schedules_to_the_last_bit(data, tmp_path):
    def trainer(*extra):
        return Trainer(
            parse_config(args(data, tmp_path, "lr", "--scheduler_step_size", "1", *extra)),
            load_data=False,
        )

    run = trainer("--learning_rate", "1e-3")
    for _ in range(2):  # 1e-3 x 0.1 x 0.1, as StepLR multiplies
        run.optimizer.step()
        run.scheduler.step()
    rate = run.optimizer.param_groups[0]["lr"]
    assert rate != 1e-3 * 0.1**2  # the closed form differs in the last bit
    for given, expected in (("1e-3", rate), ("3e-4", 3e-4 * 0.1 * 0.1)):
        resumed = trainer("--learning_rate", given)
        resumed.optimizer.load_state_dict(run.optimizer.state_dict())
        resumed.scheduler.load_state_dict(run.scheduler.state_dict())
        set_learning_rate(resumed.scheduler, float(given), 1)
        assert resumed.optimizer.param_groups[0]["lr"] == expected
        assert resumed.scheduler.get_last_lr() == [expected]
        resumed.scheduler.step()
        assert resumed.optimizer.param_groups[0]["lr"] == expected * 0.1


# --- train images -------------------------------------------------------------------


def split_files(data):
    """(the first train line's target image, a neighbour image that no line targets)."""
    entries = read_split(data / "splits" / "synthetic" / "train_files.txt")
    probe = KITTIRawDataset(data, [], 32, 32, img_ext=".png")
    targets = {probe.image_path(f, i, s) for f, i, s in entries}
    neighbours = sorted(probe.image_path(f, i + d, s) for f, i, s in entries for d in (-1, 1))
    return probe.image_path(*entries[0]), next(p for p in neighbours if p not in targets)


def test_a_missing_or_empty_train_image_stops_the_run_before_its_first_step(
    tmp_path, synthetic_data, capsys
):
    data = synthetic_data(into=tmp_path / "data", **SPARSE_DATA)
    target, _ = split_files(data)
    lines = data / "splits" / "synthetic" / "train_files.txt"
    original = open(target, "rb").read()
    open(target, "wb").close()
    line = fails(capsys, args(data, tmp_path, "empty"), 2)
    assert line.endswith(f"error: empty file (0 bytes) {target} (of {lines})")
    assert not (tmp_path / "empty" / "metrics.jsonl").exists()  # no step ran
    os.remove(target)
    line = fails(capsys, args(data, tmp_path, "missing"), 2)
    assert line.endswith(f"error: missing file {target} (of {lines})")
    assert not (tmp_path / "missing" / "metrics.jsonl").exists()
    # --no_image_check: the loader finds it, mid-epoch, still in one line.
    line = fails(capsys, args(data, tmp_path, "unchecked", "--no_image_check"), 2)
    assert f"missing image {target}" in line
    open(target, "wb").write(original)


def test_missing_neighbours_load_as_zeros_and_are_counted_once(tmp_path, synthetic_data, capsys):
    data = synthetic_data(into=tmp_path / "data", **SPARSE_DATA)
    _, neighbour = split_files(data)
    os.remove(neighbour)
    main(args(data, tmp_path, "run", "--max_steps", "1"))
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    lines = data / "splits" / "synthetic" / "train_files.txt"
    assert warnings == [
        f"python -m mfdgeo.cli.train: warning: {lines}: 1 neighbour images are missing and "
        f"load as zeros, as in ManyDepth; the first: {neighbour}"
    ]


# --- resume with changed options -------------------------------------------------------


def test_resume_refuses_options_that_cannot_change_and_applies_the_others(tmp_path, data, capsys):
    main(args(data, tmp_path, "run", "--max_steps", "2"))
    first = weights_of(tmp_path / "run" / "models" / "weights_0")
    # The same options (the data's path spelled otherwise): a finished run trains no more.
    main(args(f"{data}/.", tmp_path, "run", "--max_steps", "2", "--resume"))
    lines = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [line["step"] for line in lines if "loss" in line] == [1, 2]
    again = weights_of(tmp_path / "run" / "models" / "weights_0")
    assert all(torch.equal(first["pose.pth"][k], v) for k, v in again["pose.pth"].items())
    capsys.readouterr()
    before = checkpoint.load_resume(tmp_path / "run")
    line = fails(
        capsys,
        args(data, tmp_path, "run", "--resume", "--batch_size", "3", "--num_depth_bins", "8"),
        2,
    )
    assert "options, which cannot change: --batch_size 2 -> 3, --num_depth_bins 16 -> 8" in line
    line = fails(capsys, args(data, tmp_path, "run", "--resume", "--recipe", "manydepth"), 2)
    assert "which cannot change: " in line and "--recipe teacher -> manydepth" in line
    # Nothing was written by the refused runs.
    after = checkpoint.load_resume(tmp_path / "run")
    assert after["step"] == before["step"] == 2
    main(
        args(
            data,
            tmp_path,
            "run",
            "--resume",
            "--max_steps",
            "3",
            "--learning_rate",
            "3e-5",
            "--log_frequency",
            "3",
        )
    )
    err = capsys.readouterr().err
    assert (
        "resume: applying --learning_rate 0.0001 -> 3e-05, --log_frequency 1 -> 3, "
        "--max_steps 2 -> 3" in err
    )
    lines = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert [(line["step"], line["lr"]) for line in lines if "loss" in line] == [
        (1, 1e-4), (2, 1e-4), (3, 3e-5)
    ]  # fmt: skip
    recorded = json.loads((tmp_path / "run" / "opt.json").read_text())
    assert recorded["learning_rate"] == 3e-5 and recorded["max_steps"] == 3
    assert checkpoint.load_resume(tmp_path / "run")["options"]["learning_rate"] == 3e-5


def test_resume_without_a_resume_file_is_one_line_and_debug_shows_the_traceback(
    tmp_path, data, capsys
):
    line = fails(capsys, args(data, tmp_path, "none", "--resume"), 2)
    assert f"--resume: no readable resume file in {tmp_path / 'none'}" in line
    with pytest.raises(FileNotFoundError, match="no readable resume file"):
        main(args(data, tmp_path, "none", "--resume", "--debug"))


# --- a full disk, stale temporaries -----------------------------------------------------


def test_a_full_disk_keeps_the_last_good_pair_and_says_what_it_needs(
    tmp_path, data, capsys, monkeypatch
):
    run = tmp_path / "run"
    write = io._Recorder.write
    full = {"from_step": 3, "step": 0}

    def no_space_from_step_3(self, chunk):
        if full["step"] >= full["from_step"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(self, chunk)

    step = Trainer.train_step

    def counting_step(self, batch):
        full["step"] = self.step + 1
        return step(self, batch)

    monkeypatch.setattr(io._Recorder, "write", no_space_from_step_3)
    monkeypatch.setattr(Trainer, "train_step", counting_step)
    line = fails(
        capsys, args(data, tmp_path, "run", "--checkpoint_steps", "1", "--max_steps", "4"), 1
    )
    assert (
        f"error: no space left on device: {run / 'models' / 'weights_step_3'} (needs about " in line
    )
    assert line.split("(needs about ")[1].split(" MB)")[0].replace(".", "").isdigit()
    # The pair before the fault is intact, the folders before it too, and no temporary is left.
    assert torch.load(run / "resume.pt", weights_only=True)["step"] == 2
    assert torch.load(run / "resume.prev.pt", weights_only=True)["step"] == 1
    models = sorted(p.name for p in (run / "models").iterdir())
    assert models == ["weights_step_1", "weights_step_2"]
    assert not [p for p in run.rglob("*") if ".tmp" in p.name]
    # Writing the resume file itself fails too: resume.pt and resume.prev.pt stay as they were.
    with pytest.raises(io.NoSpaceError, match=f"no space left on device: {run / 'resume.pt'}"):
        checkpoint.save_resume(run, {"step": 99, "x": torch.zeros(1000)})
    assert torch.load(run / "resume.pt", weights_only=True)["step"] == 2
    assert torch.load(run / "resume.prev.pt", weights_only=True)["step"] == 1
    monkeypatch.undo()

    # A killed writer's temporaries: removed when the next run starts, but not those
    # of a process that still runs (this one's).
    pid = dead_pid()
    stale_file = run / f".resume.pt.tmp{pid}"
    stale_file.write_bytes(b"half a file")
    stale_folder = run / "models" / f".weights_step_9.tmp{pid}"
    stale_folder.mkdir()
    (stale_folder / "encoder.pth").write_bytes(b"half")
    (run / "models" / "weights_step_1" / f".depth.pth.tmp{pid}").write_bytes(b"half")
    live = run / f".notes.txt.tmp{os.getpid()}"
    live.write_bytes(b"being written")
    main(args(data, tmp_path, "run", "--checkpoint_steps", "1", "--max_steps", "4", "--resume"))
    left = sorted(p.name for p in run.rglob("*") if ".tmp" in p.name)
    assert left == [live.name]
    assert torch.load(run / "resume.pt", weights_only=True)["step"] == 4


def test_a_weights_folder_is_replaced_whole_even_after_a_killed_replacement(data, tmp_path):
    nets = build_networks(parse_config(args(data, tmp_path, "w")))
    folder = tmp_path / "models" / "weights_0"
    checkpoint.save_weights(folder, nets, {"recipe": "teacher"})
    # What a write killed between its two renames leaves, under this process's pid.
    old = tmp_path / "models" / f".weights_0.old.tmp{os.getpid()}"
    old.mkdir()
    (old / "depth.pth").write_bytes(b"stale")
    with torch.no_grad():
        next(nets.teacher.parameters()).add_(1.0)
    checkpoint.save_weights(folder, nets, {"recipe": "teacher"})
    assert sorted(p.name for p in (tmp_path / "models").iterdir()) == ["weights_0"]
    saved = checkpoint.read_state(folder / "mono_encoder.pth")
    name, value = next(iter(nets.teacher.state_dict().items()))
    assert torch.equal(saved[name], value)


# --- corrupt weights ------------------------------------------------------------------


class NotATensor:
    pass


@pytest.mark.parametrize(
    "content,problem",
    [
        (b"", "it is empty (0 bytes)"),
        (b"PK\x03\x04 not really a zip", "it is truncated or not a torch file"),
        ("object", "it holds objects other than tensors and plain values, which are not loaded"),
    ],
)
def test_corrupt_weights_are_named_without_torchs_unsafe_advice(tmp_path, content, problem):
    path = tmp_path / "encoder.pth"
    if content == "object":
        torch.save({"conv.weight": torch.zeros(2), "extra": NotATensor()}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError) as error:
        checkpoint.read_state(path)
    message = str(error.value)
    assert message.startswith(
        f"cannot read {path}: {problem}; it should be a state dict of tensors"
    )
    assert "retrain the stage" in message
    assert "weights_only=False" not in message and "\n" not in message
    resume = tmp_path / "resume.pt"
    resume.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="it should be a resume file written by mfdgeo.cli.train"):
        checkpoint.read_state(resume)
