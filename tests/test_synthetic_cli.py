"""python -m mfdgeo.cli.synthetic's checks: a bad number is one line naming
the flag, exit code 2, and nothing written; generate raises the same check's
ValueError when called directly; the least values still make a dataset."""

import subprocess
import sys
from pathlib import Path

import pytest

from mfdgeo.cli import synthetic
from mfdgeo.data import scene_writer, scenes

REPOSITORY = Path(__file__).resolve().parents[1]
ERROR = "python -m mfdgeo.cli.synthetic: error: "
# The least value of every number: a bad value given after them replaces
# one, and a check that lets it through renders one small drive, not the defaults.
LEAST = ["--sequences", "1", "--frames", "3", "--width", "1", "--height", "1"]
LEAST += ["--static", "0", "--moving", "0", "--seed", "0", "--workers", "1"]

BAD = {  # the flags given after LEAST, then the whole message
    "frames 0": (["--frames", "0"], "--frames must be >= 3, got 0"),
    "frames 2: no frame with a neighbour either side": (
        ["--frames", "2"],
        "--frames must be >= 3, got 2",
    ),
    "sequences -1": (["--sequences", "-1"], "--sequences must be >= 1, got -1"),
    "sequences 0": (["--sequences", "0"], "--sequences must be >= 1, got 0"),
    "width 0": (["--width", "0"], "--width must be >= 1, got 0"),
    "height -32": (["--height", "-32"], "--height must be >= 1, got -32"),
    "static -1": (["--static", "-1"], "--static must be >= 0, got -1"),
    "moving -1": (["--moving", "-1"], "--moving must be >= 0, got -1"),
    "seed -1": (["--seed", "-1"], "--seed must be >= 0, got -1"),
    "seed 2**32": (["--seed", str(2**32)], "--seed must be <= 4294967295, got 4294967296"),
    "workers 0": (["--workers", "0"], "--workers must be >= 1, got 0"),
    "cars beyond the 8-bit masks": (
        ["--static", "200", "--moving", "56"],
        "--static + --moving must be <= 255 (8-bit instance masks), got 200 + 56",
    ),
}


def run_main(argv, capsys):
    """main(argv)'s exit code (None when it returns) and its stdout and stderr."""
    try:
        synthetic.main(argv)
        code = None
    except SystemExit as exit_info:
        code = exit_info.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("case", list(BAD))
def test_bad_number_is_one_line_naming_it_and_nothing_written(case, tmp_path, capsys):
    flags, message = BAD[case]
    out = tmp_path / "data"
    code, stdout, stderr = run_main(["--out", str(out), *LEAST, *flags], capsys)
    assert (code, stdout, stderr) == (2, "", f"{ERROR}{message}\n")
    assert not out.exists()


def test_the_layouts_default_moving_cars_count_towards_the_limit(tmp_path, capsys):
    out = tmp_path / "data"
    argv = ["--out", str(out), "--sequences", "1", "--frames", "3", "--width", "1"]
    argv += ["--height", "1", "--layout", "sparse", "--static", "253"]  # --moving: the layout's
    code, _, stderr = run_main(argv, capsys)
    moving = scenes.DEFAULT_MOVING["sparse"]
    assert code == 2 and stderr.endswith(f"got 253 + {moving}\n") and not out.exists()


def test_out_that_is_a_file(tmp_path, capsys):
    out = tmp_path / "data"
    out.write_text("mine")
    code, _, stderr = run_main(["--out", str(out), *LEAST], capsys)
    assert (code, stderr) == (2, f"{ERROR}--out: '{out}' is a file, not a folder\n")
    assert out.read_text() == "mine"


def test_the_least_values_make_a_dataset(tmp_path, capsys):
    code, stdout, _ = run_main(["--out", str(tmp_path), *LEAST], capsys)
    assert code is None and stdout.startswith("wrote 3 frames in ")
    split = tmp_path / "splits" / "synthetic"
    assert (split / "train_files.txt").read_text() == "2011_01_01/2011_01_01_drive_0001_sync 1 l\n"
    drive = tmp_path / "2011_01_01" / "2011_01_01_drive_0001_sync"
    assert sorted(p.name for p in (drive / "image_02" / "data").iterdir()) == [
        f"{k:010d}.png" for k in range(3)
    ]


LIBRARY_BAD = {  # generate's arguments, then its message
    "frames": ({"frames": 0}, "generate: argument 'frames' must be >= 3, got 0"),
    "sequences": ({"sequences": -1}, "generate: argument 'sequences' must be >= 1, got -1"),
    "width": ({"width": 0}, "generate: argument 'width' must be >= 1, got 0"),
    "moving": ({"moving": -2}, "generate: argument 'moving' must be >= 0, got -2"),
    "not an integer": ({"frames": 3.5}, "generate: argument 'frames' must be an integer, got 3.5"),
    "layout": ({"layout": "grid"}, "generate: argument 'layout' must be one of"),
    "cars": ({"static": 256}, "generate: argument 'static' + argument 'moving' must be <= 255"),
}


@pytest.mark.parametrize("case", list(LIBRARY_BAD))
def test_generate_raises_naming_the_argument_before_writing(case, tmp_path):
    changes, message = LIBRARY_BAD[case]
    arguments = {"sequences": 1, "frames": 3, "width": 1, "height": 1, "progress": False}
    out = tmp_path / "data"
    with pytest.raises(ValueError) as error:
        scene_writer.generate(str(out), **{**arguments, **changes})
    assert str(error.value).startswith(message) and "\n" not in str(error.value)
    assert not out.exists()


def test_command_line_width_0(tmp_path):
    """``python -m mfdgeo.cli.synthetic --width 0`` as a user runs it (it
    was a traceback from inverting a singular K, after the calibration was written)."""
    out = tmp_path / "data"
    command = [sys.executable, "-m", "mfdgeo.cli.synthetic", "--out", str(out), "--width", "0"]
    done = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True, timeout=120)
    assert (done.returncode, done.stdout) == (2, "")
    assert done.stderr == f"{ERROR}--width must be >= 1, got 0\n"
    assert not out.exists()
