"""The one way a command line ends on an error: :func:`run_command` runs the
command's library call and turns an exception into one line on stderr,
``<prog>: error: <message>``, and an exit code:

- 2 (argparse's code for a bad option): a file or an option that does not
  fit (:func:`is_bad_input`: ValueError, FileNotFoundError, NotADirectoryError,
  IsADirectoryError, PermissionError, mfdgeo.io's FolderInUseError, a path
  that cannot be opened as given), unless the command says otherwise;
- 1: a failed run (any other Exception);
- 128 + the signal's number: an exception that carries one (an integer
  attribute ``signal_number``), which the library raises once it has
  stopped cleanly and said what it did; nothing more is written.

argparse's own errors (``parser.error``: SystemExit) pass through as they
are, as do KeyboardInterrupt and other BaseExceptions. Only the standard
library is imported here: ``--help`` and a bad option never import torch.
"""

from __future__ import annotations

import errno
import sys
from collections.abc import Callable
from os import PathLike
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")
EXIT_FAILED, EXIT_BAD_INPUT = 1, 2
EXIT_SIGNAL_BASE = 128  # a signal n: 128 + n, as a shell reports it
# A file or an option that does not fit (exit 2); mfdgeo.io's FolderInUseError
# too, checked in is_bad_input (mfdgeo.io imports torch).
BAD_INPUT = (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)
# Paths that cannot be opened as given: a symlink loop, a name too long.
BAD_PATH_ERRNOS = (errno.ELOOP, errno.ENAMETOOLONG)

# What a command counts as bad input: a predicate, or exception types (() for none).
BadInput = Callable[[BaseException], bool] | tuple[type[BaseException], ...]
# Writes the traceback of the error being handled; returns where (None: not written).
TracebackWriter = Callable[[BaseException], str | PathLike | None]


def one_line(error: BaseException) -> str:
    """An error's message as one line: its first, or, for an error raised in a
    DataLoader worker (which carries the worker's traceback), its last."""
    lines = [line for line in str(error).splitlines() if line.strip()] or [repr(error)]
    return lines[-1 if "Original Traceback" in str(error) else 0]


def joined_lines(error: BaseException) -> str:
    """An error's message on one line, every line of it: torch's
    load_state_dict report, for one, puts each mismatch on a line of its own."""
    return " ".join(line.strip() for line in str(error).splitlines() if line.strip())


def is_bad_input(error: BaseException) -> bool:
    """A file or an option that does not fit (exit 2), not a failed run."""
    if isinstance(error, BAD_INPUT):
        return True
    io = sys.modules.get("mfdgeo.io")  # not imported: the error cannot be its FolderInUseError
    if io is not None and isinstance(error, io.FolderInUseError):
        return True
    return isinstance(error, OSError) and error.errno in BAD_PATH_ERRNOS


def signal_number(error: BaseException) -> int | None:
    """The signal that stopped the run, for an exception that carries one
    (an integer attribute ``signal_number``); else None."""
    number = getattr(error, "signal_number", None)
    if isinstance(number, int) and not isinstance(number, bool):
        return number
    return None


def exit_code(error: BaseException, bad_input: BadInput = is_bad_input) -> int:
    """The exit code of a command that ``error`` ended: 128 + the signal's
    number, 2 for bad input (``bad_input``), else 1."""
    number = signal_number(error)
    if number is not None:
        return EXIT_SIGNAL_BASE + number
    bad = isinstance(error, bad_input) if isinstance(bad_input, tuple) else bad_input(error)
    return EXIT_BAD_INPUT if bad else EXIT_FAILED


def run_command(
    prog: str,
    call: Callable[[], T],
    *,
    bad_input: BadInput = is_bad_input,
    debug: bool = False,
    message: Callable[[BaseException], str] = one_line,
    traceback_to: TracebackWriter | None = None,
) -> T:
    """Returns ``call()``; an Exception it raises ends the program (SystemExit)
    with ``<prog>: error: <message(error)>`` on stderr and :func:`exit_code`'s
    code. ``bad_input`` is what counts as a file or an option that does not
    fit (exit 2): a predicate or exception types. ``debug`` re-raises the
    error instead (its traceback on the terminal). ``traceback_to(error)`` is
    called while the error is handled to write its traceback somewhere
    (:func:`traceback_file`); the line then ends with ``" (traceback:
    <path>)"``, or with nothing when it returns None or fails. A signal's
    exception exits with its code and writes nothing, with or without
    ``debug``."""
    try:
        return call()
    except Exception as error:
        number = signal_number(error)
        if number is not None:
            raise SystemExit(EXIT_SIGNAL_BASE + number) from None
        if debug:
            raise
        code = exit_code(error, bad_input)
        where = ""
        if traceback_to is not None:
            try:
                path = traceback_to(error)
            except Exception:  # the error's line matters more than its traceback
                path = None
            where = "" if path is None else f" (traceback: {path})"
        print(f"{prog}: error: {message(error)}{where}", file=sys.stderr)
        raise SystemExit(code) from None


def traceback_file(path, unless: tuple[type[BaseException], ...] = ()) -> TracebackWriter:
    """A ``traceback_to`` for :func:`run_command`: writes the error's
    traceback to ``path`` when its folder exists and returns ``path``; None
    (nothing written) when the folder is missing, the file cannot be written
    (a full disk) or the error is one of ``unless``."""
    path = Path(path)

    def write(error: BaseException) -> Path | None:
        if isinstance(error, unless):
            return None
        from mfdgeo.io import write_traceback  # torch only once there is an error

        return write_traceback(path, error)

    return write
