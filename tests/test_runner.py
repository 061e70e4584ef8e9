"""mfdgeo.cli.runner: how a command line ends on an error. One line
``<prog>: error: <message>`` on stderr and exit code 2 (a file or an option
that does not fit), 1 (a failed run) or 128 + n (a signal n); --debug
re-raises; a traceback callback adds where the traceback went."""

from __future__ import annotations

import errno
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from mfdgeo.cli import runner
from mfdgeo.cli.runner import joined_lines, one_line, run_command, traceback_file

PROG = "python -m mfdgeo.cli.something"
ROOT = Path(__file__).resolve().parents[1]


class Stopped(Exception):
    """What the library raises once a signal stopped a run cleanly."""

    def __init__(self, signal_number):
        super().__init__(f"stopped by signal {signal_number}")
        self.signal_number = signal_number


def raising(error: BaseException):
    def call():
        raise error

    return call


def ends(capsys, call, **options) -> tuple[int, str]:
    """run_command's exit code and stderr; it must write nothing on stdout."""
    with pytest.raises(SystemExit) as stop:
        run_command(PROG, call, **options)
    out, err = capsys.readouterr()
    assert out == ""
    return stop.value.code, err


def test_the_call_s_result_is_returned_and_nothing_written(capsys):
    assert run_command(PROG, lambda: {"abs_rel": 0.1}) == {"abs_rel": 0.1}
    assert capsys.readouterr() == ("", "")


@pytest.mark.parametrize(
    "error",
    [
        ValueError("--frames must be >= 3, got 2"),
        FileNotFoundError("no such file x.npy"),
        NotADirectoryError("x is not a folder"),
        IsADirectoryError("x is a folder"),
        PermissionError("x: permission denied"),
        OSError(errno.ELOOP, "Too many levels of symbolic links"),
        OSError(errno.ENAMETOOLONG, "File name too long"),
    ],
    ids=lambda error: type(error).__name__ + f"-{getattr(error, 'errno', None)}",
)
def test_bad_input_exits_2_in_one_line(error, capsys):
    code, err = ends(capsys, raising(error))
    assert (code, err) == (2, f"{PROG}: error: {error}\n")


def test_a_subclass_of_value_error_is_bad_input(capsys):
    class BadInputError(ValueError):
        pass

    assert ends(capsys, raising(BadInputError("--ext_disp_to_eval: 3 maps, 4 lines"))) == (
        2,
        f"{PROG}: error: --ext_disp_to_eval: 3 maps, 4 lines\n",
    )


def test_a_folder_in_use_is_bad_input(capsys):
    from mfdgeo.io import FolderInUseError

    error = FolderInUseError("run: the run folder is in use by process 1")
    assert ends(capsys, raising(error)) == (2, f"{PROG}: error: {error}\n")


@pytest.mark.parametrize(
    "error",
    [
        RuntimeError("the loss is not finite at step 3"),
        OSError(errno.ENOSPC, "No space left on device"),
        KeyError("depth"),
        ZeroDivisionError("division by zero"),
    ],
    ids=lambda error: type(error).__name__,
)
def test_any_other_error_is_a_failed_run_exit_1(error, capsys):
    code, err = ends(capsys, raising(error))
    assert (code, err) == (1, f"{PROG}: error: {error}\n")


def test_an_error_without_a_message_is_named(capsys):
    assert ends(capsys, raising(RuntimeError())) == (1, f"{PROG}: error: RuntimeError()\n")


def test_what_counts_as_bad_input_is_the_command_s(capsys):
    # Types: only those; () none (every error a failed run).
    assert ends(capsys, raising(ValueError("v")), bad_input=())[0] == 1
    assert ends(capsys, raising(ValueError("v")), bad_input=(KeyError,))[0] == 1
    assert ends(capsys, raising(KeyError("k")), bad_input=(KeyError,))[0] == 2
    assert ends(capsys, raising(OSError(errno.EIO, "I/O")), bad_input=(OSError,))[0] == 2
    # A predicate.
    assert ends(capsys, raising(RuntimeError("r")), bad_input=lambda error: True)[0] == 2
    assert ends(capsys, raising(ValueError("v")), bad_input=lambda error: False)[0] == 1


@pytest.mark.parametrize("number", [signal.SIGINT, signal.SIGTERM, 1])
def test_a_signal_exits_128_plus_its_number_and_writes_nothing(number, capsys):
    calls = []
    code, err = ends(capsys, raising(Stopped(number)), traceback_to=calls.append)
    assert (code, err, calls) == (128 + number, "", [])
    # With --debug too: a signal is no error to debug.
    assert ends(capsys, raising(Stopped(number)), debug=True) == (128 + number, "")


def test_only_an_integer_signal_number_is_a_signal(capsys):
    assert ends(capsys, raising(Stopped("2")))[0] == 1
    assert ends(capsys, raising(Stopped(None)))[0] == 1
    assert ends(capsys, raising(Stopped(True)))[0] == 1


def test_debug_re_raises_the_error_itself(capsys):
    error = FileNotFoundError("no such file x.npy")
    calls = []
    with pytest.raises(FileNotFoundError) as raised:
        run_command(PROG, raising(error), debug=True, traceback_to=calls.append)
    assert raised.value is error and calls == []
    assert capsys.readouterr() == ("", "")


def test_system_exit_and_keyboard_interrupt_pass_through(capsys):
    with pytest.raises(SystemExit) as stop:
        run_command(PROG, raising(SystemExit(2)))
    assert stop.value.code == 2
    with pytest.raises(KeyboardInterrupt):
        run_command(PROG, raising(KeyboardInterrupt()))
    assert capsys.readouterr() == ("", "")


def test_the_traceback_callback_says_where(tmp_path, capsys):
    seen = []

    def write(error):
        seen.append((error, sys.exc_info()[1]))
        return tmp_path / "error.log"

    error = RuntimeError("the loss is not finite")
    code, err = ends(capsys, raising(error), traceback_to=write)
    assert code == 1
    assert err == f"{PROG}: error: the loss is not finite (traceback: {tmp_path / 'error.log'})\n"
    assert seen == [(error, error)]  # called while the error is being handled


def test_a_traceback_callback_that_writes_nothing_adds_nothing(capsys):
    def failing(error):
        raise OSError(errno.ENOSPC, "No space left on device")

    error = ValueError("--data_path: no such folder")
    assert ends(capsys, raising(error), traceback_to=lambda error: None) == (
        2,
        f"{PROG}: error: {error}\n",
    )
    assert ends(capsys, raising(error), traceback_to=failing) == (2, f"{PROG}: error: {error}\n")


def test_traceback_file_writes_the_traceback(tmp_path, capsys):
    def deep():
        raise RuntimeError("deep down")

    path = tmp_path / "run" / "error.log"
    path.parent.mkdir()
    code, err = ends(capsys, deep, traceback_to=traceback_file(path))
    assert (code, err) == (1, f"{PROG}: error: deep down (traceback: {path})\n")
    text = path.read_text()
    assert text.startswith("Traceback (most recent call last):")
    assert "in deep" in text and text.endswith("RuntimeError: deep down\n")


def test_traceback_file_without_its_folder_or_for_an_excluded_error(tmp_path, capsys):
    missing = tmp_path / "none" / "error.log"
    assert ends(capsys, raising(RuntimeError("r")), traceback_to=traceback_file(missing)) == (
        1,
        f"{PROG}: error: r\n",
    )
    assert not missing.parent.exists()
    path = tmp_path / "error.log"
    write = traceback_file(path, unless=(KeyError,))
    assert ends(capsys, raising(KeyError("k")), traceback_to=write) == (1, f"{PROG}: error: 'k'\n")
    assert not path.exists()


def test_the_message_is_the_first_line():
    assert one_line(ValueError("first\n\n  second\n")) == "first"
    assert one_line(ValueError("\n  \nonly\n")) == "only"
    assert one_line(ValueError("")) == "ValueError('')"


def test_a_dataloader_worker_s_error_is_its_last_line(capsys):
    # torch's ExceptionWrapper: the worker's traceback, the error itself last.
    text = (
        "Caught FileNotFoundError in DataLoader worker process 0.\n"
        "Original Traceback (most recent call last):\n"
        '  File "worker.py", line 308, in _worker_loop\n'
        "    data = fetcher.fetch(index)\n"
        "FileNotFoundError: data/2011_09_26/image_02/0000000005.png: no such file\n"
    )
    line = "FileNotFoundError: data/2011_09_26/image_02/0000000005.png: no such file"
    assert one_line(RuntimeError(text)) == line
    assert ends(capsys, raising(RuntimeError(text))) == (1, f"{PROG}: error: {line}\n")


def test_a_message_function_of_the_command_s(capsys):
    error = RuntimeError("Error(s) in loading state_dict:\n\tMissing key(s): a.\n\tUnexpected: b.")
    assert (
        joined_lines(error) == "Error(s) in loading state_dict: Missing key(s): a. Unexpected: b."
    )
    assert ends(capsys, raising(error), message=joined_lines) == (
        1,
        f"{PROG}: error: {joined_lines(error)}\n",
    )


def test_exit_code_alone():
    assert runner.exit_code(ValueError()) == 2
    assert runner.exit_code(RuntimeError()) == 1
    assert runner.exit_code(Stopped(15)) == 143


def test_the_runner_does_not_import_torch():
    code = "import sys, mfdgeo.cli.runner; print('torch' in sys.modules)"
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.stdout.strip() == "False", done.stderr


def test_a_command_line_ends_with_the_runner_s_line_and_code():
    """A real process: the line on stderr, no traceback, the exit code."""
    code = (
        "from mfdgeo.cli.runner import run_command\n"
        "def fail():\n"
        f"    raise OSError({errno.ELOOP}, 'Too many levels of symbolic links')\n"
        "run_command('prog', fail)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert (done.returncode, done.stdout) == (2, "")
    assert done.stderr == f"prog: error: [Errno {errno.ELOOP}] Too many levels of symbolic links\n"
