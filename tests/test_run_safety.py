"""What a run folder keeps and what a run trusts, with the real command line
on tiny synthetic runs: a finished run is never overwritten without
--resume or --overwrite; two processes never train in one folder; a resumed
run trains on the split it began with; resume files and weights are checked
against their SHA-256 before they are loaded, and a file that is not a
resume file is named; a skipped non-finite step leaves nothing behind, its
BatchNorm statistics included; what --load_weights_folder loads is said;
images whose aspect is not their calibration's are refused; a symlink loop
is a bad input. (Non-finite weights in evaluate and predict, 16-bit images:
tests/test_evaluate.py, tests/test_predict.py; option bounds and sizes:
tests/test_options.py.)"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import SPARSE_DATA, error_lines
from helpers import tiny_run as args
from PIL import Image

from mfdgeo import io
from mfdgeo.cli.train import main
from mfdgeo.engine import checkpoint, guard
from mfdgeo.engine.config import parse_config
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.engine.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "python -m mfdgeo.cli.train: error: "


@pytest.fixture(scope="module")
def data(synthetic_data):
    return synthetic_data(**SPARSE_DATA)  # read only


@pytest.fixture
def data_copy(synthetic_data, tmp_path):
    return synthetic_data(into=tmp_path / "data", **SPARSE_DATA)


def fails(capsys, argv, code=2) -> str:
    """The run exits with ``code`` and one error line; returns it."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == code
    lines = error_lines(capsys)
    assert len(lines) == 1, lines
    assert lines[0].startswith(PREFIX)
    return lines[0][len(PREFIX) :]


def file_bytes(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --- finished work is never overwritten ----------------------------------------------


def test_a_finished_run_is_refused_without_resume_and_replaced_with_overwrite(
    tmp_path, data, capsys
):
    argv = args(data, tmp_path, "run", "--max_steps", "2")
    main(argv)
    run = tmp_path / "run"
    before = file_bytes(run / "models") | {Path("resume.pt"): (run / "resume.pt").read_bytes()}
    capsys.readouterr()
    line = fails(capsys, argv)
    assert line.startswith(f"--model_name run: {run} already holds a run (models, resume.pt")
    assert "--resume continues it, --overwrite replaces it" in line
    after = file_bytes(run / "models") | {Path("resume.pt"): (run / "resume.pt").read_bytes()}
    assert after == before
    # --overwrite: the earlier run's files go, said aloud; its log starts again.
    main([*args(data, tmp_path, "run", "--max_steps", "1"), "--overwrite"])
    err = capsys.readouterr().err
    assert f"overwrite: removed the earlier run's models, resume.pt from {run}" in err
    assert [line["step"] for line in read_metrics(run / "metrics.jsonl") if "loss" in line] == [1]
    assert checkpoint.load_resume(run)["step"] == 1
    assert not (run / "resume.prev.pt").exists()


def test_a_second_process_on_a_run_folder_is_refused_naming_the_first(tmp_path, data, capsys):
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable, "-c",
            "import sys, time; from mfdgeo.io import FolderLock\n"
            f"with FolderLock({str(run)!r}, 'run folder'):\n"
            "    print('held', flush=True); time.sleep(60)",
        ],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        line = fails(capsys, args(data, tmp_path, "run", "--max_steps", "1"))
        assert line.startswith(f"{run}: the run folder is in use by process {holder.pid} on ")
        assert not (run / "models").exists() and not (run / "error.log").exists()
    finally:
        holder.kill()
        holder.wait()
    # Its lock file stays, naming a dead process: taken over.
    assert f"process {holder.pid}" in (run / ".lock").read_text()
    main(args(data, tmp_path, "run", "--max_steps", "1"))
    assert checkpoint.load_resume(run)["step"] == 1


def test_resume_refuses_a_changed_train_split(tmp_path, data_copy, capsys):
    main(args(data_copy, tmp_path, "run", "--max_steps", "2", "--num_epochs", "3"))
    split = data_copy / "splits" / "synthetic" / "train_files.txt"
    lines = split.read_text().splitlines(keepends=True)
    split.write_text("".join(lines[:-1]))  # one line removed
    extra = ("--max_steps", "4", "--num_epochs", "3", "--resume")
    line = fails(capsys, args(data_copy, tmp_path, "run", *extra))
    assert line.startswith(f"--resume: {split} changed since the run began (SHA-256 ")
    split.write_text("".join(lines))  # restored: the run goes on
    main(args(data_copy, tmp_path, "run", *extra))
    assert checkpoint.load_resume(tmp_path / "run")["step"] == 4


# --- damaged files are found before they are used -----------------------------------------


def flip_a_bit_inside(path: Path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x04  # among the tensors' bytes: torch.load does not notice
    path.write_bytes(bytes(raw))
    torch.load(path, weights_only=True)


def test_a_resume_file_with_flipped_bits_falls_back_to_the_previous_one_aloud(
    tmp_path, data, capsys
):
    extra = ("--num_epochs", "3", "--checkpoint_steps", "1")
    main(args(data, tmp_path, "whole", "--max_steps", "3", *extra))
    main(args(data, tmp_path, "cut", "--max_steps", "2", *extra))
    run = tmp_path / "cut"
    assert len((run / checkpoint.RESUME_CHECKSUMS).read_text().split()) >= 2
    previous = checkpoint.read_resume(run / "resume.prev.pt")["step"]
    flip_a_bit_inside(run / "resume.pt")
    capsys.readouterr()
    with pytest.warns(UserWarning, match="does not match the checksums in .*resume.sha256"):
        main(args(data, tmp_path, "cut", "--max_steps", "3", *extra, "--resume"))
    err = capsys.readouterr().err
    assert f"resume: from {run / 'resume.prev.pt'} (step {previous}), the previous" in err
    assert f"the damaged file is now {run / 'resume.pt.damaged'}" in err
    # From the previous file's step again: the end is the uninterrupted run's, bit for bit.
    whole, cut = checkpoint.load_resume(tmp_path / "whole"), checkpoint.load_resume(run)
    assert cut["step"] == whole["step"] == 3
    for name, state in whole["models"].items():
        assert all(torch.equal(state[k], cut["models"][name][k]) for k in state), name


def test_a_torch_file_that_is_not_a_resume_file_is_named_with_what_it_lacks(tmp_path, data, capsys):
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"weights": torch.zeros(3)}, run / "resume.pt")
    with pytest.warns(UserWarning, match="is a torch file but not a resume file"):
        line = fails(capsys, args(data, tmp_path, "run", "--max_steps", "1", "--resume"))
    assert f"{run / 'resume.pt'} is a torch file but not a resume file of mfdgeo.cli.train" in line
    assert "it lacks models, optimizer, scheduler, epoch, step, batch_in_epoch, rng" in line


def test_a_weights_folder_with_flipped_bits_is_not_warm_started_from(tmp_path, data, capsys):
    main(args(data, tmp_path, "teacher", "--max_steps", "1"))
    folder = checkpoint.last_weights_folder(tmp_path / "teacher")
    assert "pose.pth" in (folder / "checksums.sha256").read_text()
    flip_a_bit_inside(folder / "pose.pth")
    capsys.readouterr()
    line = fails(capsys, args(data, tmp_path, "next", "--load_weights_folder", str(folder)))
    assert line.startswith(f"{folder / 'pose.pth'} does not match its checksum")


# --- what the user asked for is what runs ---------------------------------------------


def test_a_teacher_folder_warm_starts_the_teacher_recipe_whole_and_says_so(tmp_path, data, capsys):
    main(args(data, tmp_path, "teacher", "--max_steps", "1"))
    folder = checkpoint.last_weights_folder(tmp_path / "teacher")
    saved = checkpoint.load_networks(folder)
    capsys.readouterr()
    trainer = Trainer(
        parse_config(args(data, tmp_path, "next", "--load_weights_folder", str(folder)))
    )
    err = capsys.readouterr().err
    assert (
        f"--load_weights_folder: loaded pose_encoder pose mono_encoder mono_depth from {folder}"
        in err
    )
    for name in ("teacher", "pose"):
        mine, theirs = getattr(trainer.nets, name).state_dict(), getattr(saved, name).state_dict()
        assert all(torch.equal(mine[k], theirs[k]) for k in theirs), name
    # ManyDepth's list, by name: the networks the recipe lacks are said to be left out.
    named = ("--models_to_load", "encoder", "depth", "pose_encoder", "pose")
    Trainer(
        parse_config(args(data, tmp_path, "named", "--load_weights_folder", str(folder), *named))
    )
    assert (
        f"loaded pose_encoder pose from {folder}; not encoder depth: --recipe teacher has no such"
        in capsys.readouterr().err
    )


def test_a_manydepth_run_folder_warm_starts_the_manydepth_recipe(tmp_path, data, capsys):
    extra = ("--recipe", "manydepth", "--max_steps", "1")
    main(args(data, tmp_path, "manydepth", *extra))
    folder = checkpoint.last_weights_folder(tmp_path / "manydepth")
    pose = torch.load(folder / "pose.pth", weights_only=True)
    assert pose["net.3.weight"].shape[0] == 12  # ManyDepth's two-frame decoder
    trainer = Trainer(
        parse_config(args(data, tmp_path, "next", *extra, "--load_weights_folder", str(folder)))
    )
    decoder = trainer.nets.pose.decoder
    assert torch.equal(decoder.pose2.weight, pose["net.3.weight"][:6])
    assert torch.equal(decoder.pose2.bias, pose["net.3.bias"][:6])
    trainer.train()  # and it trains


def test_skip_survives_a_nan_loss_and_undoes_its_batchnorm_statistics(tmp_path, data, monkeypatch):
    """NaN images at step 2: the forward pass writes NaN running statistics
    and the loss is NaN. The skipped step must take them back, or every
    later save is refused."""
    config = parse_config(args(data, tmp_path, "skip", "--non_finite", "skip", "--max_steps", "3"))
    trainer = Trainer(config)
    compute, states = trainer.compute_loss, {}

    def nan_images_at_step_2(batch):
        if trainer.step == 1:
            states["before"] = {k: v.clone() for k, v in trainer.nets.teacher.state_dict().items()}
            batch = {k: v * float("nan") if "color" in str(k) else v for k, v in batch.items()}
        result = compute(batch)
        if trainer.step == 1:
            assert not math.isfinite(float(result.loss))
            stats = [v for k, v in trainer.nets.teacher.state_dict().items() if "running" in k]
            assert not all(bool(torch.isfinite(v).all()) for v in stats)
        return result

    monkeypatch.setattr(trainer, "compute_loss", nan_images_at_step_2)
    non_finite = trainer.guard.non_finite

    def recorded(*arguments):
        out = non_finite(*arguments)
        states["after"] = {k: v.clone() for k, v in trainer.nets.teacher.state_dict().items()}
        return out

    monkeypatch.setattr(trainer.guard, "non_finite", recorded)
    last = trainer.train()  # every later save is allowed: nothing non-finite stays
    assert last["skipped_steps"] == 1
    assert all(torch.equal(states["after"][k], v) for k, v in states["before"].items())
    assert checkpoint.load_resume(tmp_path / "skip")["step"] == 3
    assert trainer.first_non_finite() is None


# --- inputs that are quietly reinterpreted ---------------------------------------------


def all_images(data: Path) -> list[Path]:
    return sorted(data.glob("*/*_sync/image_0[23]/data/*.*"))


def a_training_drive(data: Path) -> Path:
    first = (data / "splits" / "synthetic" / "train_files.txt").read_text().split()[0]
    return data / first


@pytest.mark.parametrize(
    "size,outcome",
    [((50, 40), "refused"), ((64, 32), "scaled")],
    ids=["another aspect", "half size"],
)
def test_an_image_of_another_size_than_its_calibration(tmp_path, data_copy, capsys, size, outcome):
    images = all_images(data_copy)
    assert images
    for path in images:
        with Image.open(path) as image:
            image.resize(size).save(path)
    argv = args(data_copy, tmp_path, "run", "--max_steps", "1")
    if outcome == "refused":
        line = fails(capsys, argv)
        assert (
            "is 50 x 40 but its calibration" in line and "is for 128 x 64, another aspect" in line
        )
    else:
        main(argv)
        notes = [line for line in capsys.readouterr().err.splitlines() if "note:" in line]
        assert len(notes) == 1, notes
        assert "is 64 x 32, calibrated 128 x 64): the normalised intrinsics" in notes[0]
        assert "sequences' images are another size than their calibration's frame" in notes[0]


def test_an_empty_val_split_is_said_once(tmp_path, data_copy, capsys):
    val = data_copy / "splits" / "synthetic" / "val_files.txt"
    val.write_text("")
    main(args(data_copy, tmp_path, "run", "--max_steps", "2"))
    err = capsys.readouterr().err
    assert err.count(f"warning: {val} is empty: the run trains without validation") == 1
    assert not any(
        "val/abs_rel" in line for line in read_metrics(tmp_path / "run" / "metrics.jsonl")
    )


def test_a_symlink_loop_in_the_data_is_a_bad_input(tmp_path, data_copy, capsys):
    drive = a_training_drive(data_copy)
    moved = drive.with_name(drive.name + "_moved")
    os.replace(drive, moved)
    os.symlink(drive.with_name("loop_b"), drive)
    os.symlink(drive, drive.with_name("loop_b"))
    line = fails(capsys, args(data_copy, tmp_path, "run", "--max_steps", "1"))
    assert str(drive) in line and "symbolic links" in line


def test_a_lock_is_released_when_its_holder_returns(tmp_path):
    with io.FolderLock(tmp_path, "run folder"):
        with pytest.raises(io.FolderInUseError, match=f"in use by process {os.getpid()} on "):
            with io.FolderLock(tmp_path, "run folder"):
                pass
    with io.FolderLock(tmp_path, "run folder"):
        pass
    assert (tmp_path / ".lock").read_text() == ""


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
@pytest.mark.parametrize("bad", [None, math.nan, math.inf, -math.inf])
def test_the_guards_finiteness_check_is_exact_for_every_dtype(dtype, bad):
    # The guard's check sums each tensor in float64 first; it must agree with
    # an element-by-element check, also where a sum overflows (float64
    # values near their limit) and where a sum in the tensor's own dtype would.
    generator = torch.Generator().manual_seed(0)
    tensors = [torch.randn(n, generator=generator).to(dtype) for n in (1, 7, 300, 4096)]
    top = torch.finfo(dtype).max
    tensors.append(torch.full((3,), top, dtype=dtype))  # its own-dtype sum is inf
    if bad is not None:
        tensors[2].view(-1)[123] = bad
    assert guard._all_finite(tensors) == (bad is None)
    assert guard._all_finite([]) is True
