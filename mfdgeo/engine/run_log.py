"""What a training run logs.

``RunLogger(run_dir)`` writes, for the rank that logs (``enabled=True``)::

    run_dir/metrics.jsonl            one JSON object a line: {"step", "epoch", "time", **scalars}
    run_dir/tensorboard/events.*     the same scalars, and images, for TensorBoard,
                                     tagged in groups: train/, val/, lr/, depth_range/
    run_dir/previews/epoch_NNN.png   a panel per epoch (a fixed val frame): image, depths, masks

``metrics.jsonl`` is appended to (a resumed run continues it) and flushed
after every line, so a killed run keeps every line it wrote; ``read_metrics``
reads it back and skips a last line that the kill cut short. Non-finite
values are written as JSON's ``NaN`` / ``Infinity`` extensions, which
Python's ``json`` reads back. Without TensorBoard (or without matplotlib,
which colours the previews) the logger warns once and goes on with the rest.
The previews are drawn by :mod:`mfdgeo.engine.drawing`.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from mfdgeo.engine.drawing import preview_panel, to_numpy
from mfdgeo.io import write_atomic

METRICS_FILE = "metrics.jsonl"
RESERVED_KEYS = ("step", "epoch", "time")
# TensorBoard's tag groups (metrics.jsonl keeps the plain names): a name that
# starts with a group keeps it; the learning rate goes to lr/, the cost
# volume's depth bins to depth_range/, everything else to train/.
TAG_GROUPS = ("train", "val", "lr", "depth_range")
DEPTH_RANGE_KEYS = ("min_depth_bin", "max_depth_bin")


def tensorboard_tag(name: str) -> str:
    """The TensorBoard tag of a logged scalar: ``val/abs_rel`` stays,
    ``lr`` -> ``lr/lr``, ``min_depth_bin`` -> ``depth_range/min_depth_bin``,
    ``loss`` -> ``train/loss``."""
    if name.split("/", 1)[0] in TAG_GROUPS and "/" in name:
        return name
    if name == "lr":
        return "lr/lr"
    if name in DEPTH_RANGE_KEYS:
        return f"depth_range/{name}"
    return f"train/{name}"


def _float(name: str, value) -> float:
    try:
        return float(value.detach().float().item() if isinstance(value, torch.Tensor) else value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"log_scalars: value of {name!r} is not a number: {value!r}") from error


def _repair_last_line(path: Path) -> None:
    """Cuts a last line that lacks its newline (a run killed mid-write), so
    that the next line appended starts on a line of its own."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as handle:
        end = handle.seek(0, 2)
        start, tail = end, b""
        while start > 0 and b"\n" not in tail:  # read back to the last newline
            start = max(0, start - 65536)
            handle.seek(start)
            tail = handle.read(end - start)
        if tail.endswith(b"\n"):
            return
        cut = tail.rfind(b"\n") + 1
        try:  # a whole record that only lacks its newline is kept
            json.loads(tail[cut:])
        except ValueError:
            handle.truncate(start + cut)
        else:
            handle.seek(end)
            handle.write(b"\n")


def read_metrics(path) -> list[dict]:
    """The records of a ``metrics.jsonl`` (a file, or the run folder holding
    it), in order. A last line cut short by a killed run is skipped; any
    other line that is not JSON raises ValueError naming the file and line."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    lines = path.read_text(encoding="utf-8").split("\n")
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            if number == len(lines):  # no newline after it: the write was cut short
                break
            raise ValueError(f"{path}:{number}: not a JSON line: {error}") from error
    return records


class RunLogger:
    """The run's log: ``metrics.jsonl``, TensorBoard events and PNG previews
    under ``run_dir`` (see the module's docstring). ``enabled=False`` (the
    ranks that do not log) makes every method a no-op that writes nothing;
    ``tensorboard=False`` leaves TensorBoard out. When TensorBoard or
    matplotlib cannot be imported, the logger warns once, when it is made,
    and goes on without them (previews need matplotlib)."""

    def __init__(self, run_dir, enabled: bool = True, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self.writer = None
        self._metrics = None
        self._can_preview = False
        if not enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / METRICS_FILE
        _repair_last_line(path)
        self._metrics = open(path, "a", buffering=1, encoding="utf-8")
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as error:
                warnings.warn(
                    f"RunLogger: TensorBoard is not available ({error}); logging to {path} only",
                    stacklevel=2,
                )
            else:
                self.writer = SummaryWriter(log_dir=str(self.run_dir / "tensorboard"))
        try:
            import matplotlib  # noqa: F401
        except ImportError as error:
            warnings.warn(
                f"RunLogger: matplotlib is not available ({error}); no depth previews",
                stacklevel=2,
            )
        else:
            self._can_preview = True

    def progress(self, iterable=None, total: int | None = None, desc: str = "", initial: int = 0):
        """A tqdm bar on stderr, disabled (a silent stand-in with the same
        methods) when the logger is; use ``set_postfix`` and ``update``."""
        return tqdm(
            iterable,
            total=total,
            desc=desc,
            initial=initial,
            disable=not self.enabled,
            dynamic_ncols=True,
            file=sys.stderr,
        )

    def log_scalars(
        self, step: int, scalars: dict, epoch: int | None = None, tensorboard_skip=()
    ) -> None:
        """Appends {"step", "epoch", "time" (unix seconds), **scalars} to
        ``metrics.jsonl`` (values as floats: one-element tensors and numpy
        numbers are converted) and adds each but those named in
        ``tensorboard_skip`` to TensorBoard under :func:`tensorboard_tag`."""
        if not self.enabled:
            return
        clash = [key for key in scalars if key in RESERVED_KEYS]
        if clash:
            raise ValueError(f"log_scalars: {clash} are the record's own keys, rename them")
        values = {str(name): _float(name, value) for name, value in scalars.items()}
        now = time.time()
        record = {"step": int(step), "epoch": None if epoch is None else int(epoch), "time": now}
        self._metrics.write(json.dumps({**record, **values}) + "\n")
        self._metrics.flush()
        if self.writer is not None:
            for name, value in values.items():
                if name in tensorboard_skip:
                    continue
                tag = tensorboard_tag(name)
                self.writer.add_scalar(tag, value, global_step=int(step), walltime=now)

    def log_images(self, step: int, images: dict) -> None:
        """Adds each {name: uint8 [H, W, 3] array or float [3, H, W] tensor in
        [0, 1]} to TensorBoard (a no-op without TensorBoard)."""
        if not self.enabled or self.writer is None:
            return
        for name, image in images.items():
            is_tensor = isinstance(image, torch.Tensor)
            array = to_numpy(image)
            if array.ndim != 3:
                raise ValueError(f"log_images: {name!r} must be [H, W, 3] or [3, H, W]")
            hwc = array.shape[-1] in (1, 3, 4) and not (is_tensor and array.shape[0] in (1, 3, 4))
            if array.dtype != np.uint8:
                array = np.clip(np.nan_to_num(array.astype(np.float32)), 0.0, 1.0)
            self.writer.add_image(
                name, array, global_step=int(step), dataformats="HWC" if hwc else "CHW"
            )

    def write_preview(self, epoch: int, image, depths: dict, masks: dict | None = None):
        """Saves ``preview_panel(image, depths, masks)`` as
        ``run_dir/previews/epoch_{epoch:03d}.png`` and returns its path; None
        when the logger is disabled or matplotlib is missing."""
        if not self.enabled or not self._can_preview:
            return None
        panel = preview_panel(image, depths, masks)
        folder = self.run_dir / "previews"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"epoch_{int(epoch):03d}.png"
        write_atomic(path, lambda handle: Image.fromarray(panel).save(handle, format="PNG"))
        return path

    def write_line(self, text: str) -> None:
        """One line on stderr that does not break a tqdm bar (tqdm.write)."""
        if self.enabled:
            tqdm.write(text, file=sys.stderr)

    def flush(self) -> None:
        if self._metrics is not None:
            self._metrics.flush()
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        """Closes the files; the logger then ignores further calls."""
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        self.enabled = False

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
