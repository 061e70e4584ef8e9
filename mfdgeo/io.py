"""Atomic file writes: a reader, or a run killed mid-write, never sees half a file
under the real name (write a temporary file beside it, fsync, rename)."""

from __future__ import annotations

import os
from pathlib import Path

import torch


def write_atomic(path, write) -> None:
    """Calls ``write(handle)`` on a binary temporary file beside ``path``,
    flushes and fsyncs it, then renames it to ``path``; the temporary file
    is removed if ``write`` fails."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_atomic(obj, path) -> None:
    """``torch.save(obj)`` to ``path``, atomically."""
    write_atomic(path, lambda handle: torch.save(obj, handle))


def write_text_atomic(path, text: str) -> None:
    write_atomic(path, lambda handle: handle.write(text.encode()))
