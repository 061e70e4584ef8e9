"""Files of a run, written so that a fault never leaves half of one behind and
read so that a damaged one is named.

Every write is atomic (a temporary file beside the target, flushed, fsynced,
then renamed): a reader, or a run killed mid-write, never sees half a file
under the real name, and a failed write (a full disk) leaves the file before
it in place. Every tensor file is read with ``weights_only=True``.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import re
import shutil
import socket
import time
import traceback
from pathlib import Path

import torch

# A full disk, or a full quota (common on shared clusters).
FULL = (errno.ENOSPC, errno.EDQUOT)
# ".<name>.tmp<pid>": the temporary file (or folder) a writer with that pid
# renames to <name> when it is complete.
TEMPORARY = re.compile(r"^\..+\.tmp(\d+)$")


class NoSpaceError(OSError):
    """A write failed for want of space (ENOSPC, EDQUOT); names the file and
    the space it needed."""

    def __init__(self, path, needed_bytes: int | None = None):
        size = "" if needed_bytes is None else f" (needs about {_megabytes(needed_bytes)} MB)"
        super().__init__(errno.ENOSPC, f"no space left on device: {path}{size}")

    def __str__(self) -> str:
        return self.strerror


def _megabytes(size: int) -> str:
    return f"{size / 1e6:.1f}" if size < 1e7 else f"{size / 1e6:.0f}"


def temporary_path(path) -> Path:
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


class _Recorder:
    """A binary file that remembers the first OSError of its writes: torch's
    serialiser turns a failed write into its own ``RuntimeError: ...
    unexpected pos``, which hides the ENOSPC."""

    def __init__(self, handle):
        self.handle, self.error = handle, None

    def write(self, data) -> int:
        try:
            return self.handle.write(data)
        except OSError as error:
            self.error = self.error or error
            raise

    def __getattr__(self, name):  # read, seek, tell, ...: numpy and zipfile use them
        return getattr(self.handle, name)


def write_atomic(
    path, write, previous=None, size_hint: int | None = None, before_rename=None
) -> None:
    """Calls ``write(handle)`` on a binary temporary file beside ``path``,
    flushes and fsyncs it, then renames it to ``path``; the temporary file is
    removed if ``write`` fails. ``previous``: the file ``path`` becomes once
    the new one is complete (so a failed write keeps both). ``before_rename``:
    called with the complete temporary file's path before any rename (to
    record its checksum). A full disk raises :class:`NoSpaceError` naming
    ``path`` and ``size_hint`` bytes."""
    path = Path(path)
    tmp = temporary_path(path)
    handle = None
    try:
        with open(tmp, "wb") as raw:
            handle = _Recorder(raw)
            write(handle)
            raw.flush()
            os.fsync(raw.fileno())
        if before_rename is not None:
            before_rename(tmp)
        if previous is not None and path.exists():
            os.replace(path, previous)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as error:
        cause = (handle.error if handle is not None else None) or error
        if isinstance(cause, OSError) and cause.errno in FULL:
            raise NoSpaceError(path, size_hint) from cause
        if isinstance(cause, OSError) and cause.filename is None:  # a failed write names no file
            raise type(cause)(cause.errno, cause.strerror, str(path)) from cause
        if cause is not error:
            raise cause from error
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def tensor_bytes(obj) -> int:
    """The bytes of the tensors in a nested dict / list (a save's size, near enough)."""
    if isinstance(obj, torch.Tensor):
        return obj.element_size() * obj.nelement()
    if isinstance(obj, dict):
        return sum(tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v) for v in obj)
    return 0


def save_atomic(obj, path, previous=None, before_rename=None) -> None:
    """``torch.save(obj)`` to ``path``, atomically (:func:`write_atomic`)."""
    write_atomic(
        path,
        lambda handle: torch.save(obj, handle),
        previous,
        size_hint=tensor_bytes(obj),
        before_rename=before_rename,
    )


def file_sha256(path) -> str:
    """The SHA-256 of a file's bytes, in hex (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# A weights folder's checksums, in ``sha256sum`` format (``sha256sum -c
# checksums.sha256`` checks them in the folder).
CHECKSUMS = "checksums.sha256"


def write_checksums(folder) -> None:
    """Writes ``folder/checksums.sha256`` for its tensor files (``*.pth``;
    not ``opt.json``, which people edit and whose damage does not parse)."""
    folder = Path(folder)
    lines = [
        f"{file_sha256(path)}  {path.name}\n"
        for path in sorted(folder.glob("*.pth"))
        if path.is_file() and not TEMPORARY.match(path.name)
    ]
    write_text_atomic(folder / CHECKSUMS, "".join(lines))


def verify_checksums(folder, names=None) -> bool:
    """Checks the files of ``folder`` (those in ``names``, or all) against its
    ``checksums.sha256``: ValueError naming the first damaged or missing
    file. False when the folder has no checksums (written before them, or by
    ManyDepth), True when every file checked matches."""
    folder = Path(folder)
    listing = folder / CHECKSUMS
    if not listing.is_file():
        return False
    for number, line in enumerate(listing.read_text().splitlines(), 1):
        expected, _, name = line.partition("  ")
        if not name or len(expected) != 64:
            raise ValueError(f"{listing}: line {number} is not '<sha256>  <file>': {line!r}")
        if names is not None and name not in names:
            continue
        path = folder / name
        if not path.is_file():
            raise ValueError(f"{listing} lists {name}, which is missing from {folder}")
        if file_sha256(path) != expected:
            raise ValueError(
                f"{path} does not match its checksum in {listing}: the file is damaged "
                "(copy the weights folder again, or retrain the stage that wrote it)"
            )
    return True


def write_text_atomic(path, text: str) -> None:
    data = text.encode()
    write_atomic(path, lambda handle: handle.write(data), size_hint=len(data))


def write_traceback(path, error: BaseException) -> Path | None:
    """Writes ``error``'s traceback to ``path`` when its folder exists; returns
    ``path``, or None when nothing was written (no folder, a full disk): a
    traceback never hides the error it describes."""
    path = Path(path)
    if not path.parent.is_dir():
        return None
    try:
        path.write_text(
            "".join(traceback.format_exception(type(error), error, error.__traceback__))
        )
    except OSError:
        return None
    return path


def remove_stale_temporaries(folder, depth: int = 3) -> list[Path]:
    """Removes the ``.<name>.tmp<pid>`` files and folders under ``folder`` (to
    ``depth`` levels) that a killed writer left: those of processes that no
    longer run. Returns what it removed."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for level in range(depth):
        for path in folder.glob("/".join(["*"] * level + [".*.tmp*"])):
            match = TEMPORARY.match(path.name)
            if match is None or _running(int(match.group(1))):
                continue
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def load_tensors(path, what: str, remedy: str) -> object:
    """``torch.load(path, weights_only=True)`` on the CPU. A file that cannot
    be read raises one ValueError naming it, saying it should be ``what`` and
    how to get a good one (``remedy``); torch's own advice to retry with
    ``weights_only=False`` is not passed on: that would run code from a file
    nobody checked. FileNotFoundError when it is absent."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing {what} {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for damaged files
        text = str(error)
        if "Weights only load failed" in text or "weights_only" in text:
            problem = "it holds objects other than tensors and plain values, which are not loaded"
        elif path.stat().st_size == 0:
            problem = "it is empty (0 bytes)"
        else:
            problem = "it is truncated or not a torch file"
        raise ValueError(f"cannot read {path}: {problem}; it should be {what}: {remedy}") from error


class FolderInUseError(RuntimeError):
    """Another process holds the folder's lock (:class:`FolderLock`)."""


class FolderLock:
    """An exclusive lock on a folder, for as long as this process holds it
    (``with FolderLock(folder): ...``): ``flock`` on ``folder/.lock``, which
    records the holder's pid, host and start. The kernel drops the lock of a
    process that dies however it dies, so a dead process's lock file is
    simply taken over. A second holder gets FolderInUseError naming the
    first."""

    NAME = ".lock"

    def __init__(self, folder, what: str = "folder"):
        self.folder, self.what, self.fd = Path(folder), what, None

    def __enter__(self) -> FolderLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.folder / self.NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 512).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise FolderInUseError(
                f"{self.folder}: the {self.what} is in use by {holder}; wait for it to end "
                "(or stop it), or choose another folder"
            ) from None
        os.ftruncate(fd, 0)
        started = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"process {os.getpid()} on {socket.gethostname()} since {started}\n".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            # Emptied, not removed: removing it would let a third process lock a
            # new file while a second still waits on the old one's inode.
            os.ftruncate(self.fd, 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
