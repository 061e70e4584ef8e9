"""What a training run logs, and how depth is shown.

``RunLogger(run_dir)`` writes, for the rank that logs (``enabled=True``)::

    run_dir/metrics.jsonl            one JSON object a line: {"step", "epoch", "time", **scalars}
    run_dir/tensorboard/events.*     the same scalars, and images, for TensorBoard,
                                     tagged in groups: train/, val/, lr/, depth_range/
    run_dir/previews/epoch_NNN.png   a panel per epoch (a fixed val frame): image, depths, masks

``plot_frames`` draws the pipeline report's panel of several test frames.

``metrics.jsonl`` is appended to (a resumed run continues it) and flushed
after every line, so a killed run keeps every line it wrote; ``read_metrics``
reads it back and skips a last line that the kill cut short. Non-finite
values are written as JSON's ``NaN`` / ``Infinity`` extensions, which
Python's ``json`` reads back. Without TensorBoard (or without matplotlib,
which colours the previews) the logger warns once and goes on with the rest.

Depth is shown as Monodepth2 shows it: the inverse depth, normalised from
its minimum to its 95th percentile, through matplotlib's ``magma`` (near is
bright, far is dark; pixels without depth are black).
"""

from __future__ import annotations

import io
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageDraw
from tqdm import tqdm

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


def _to_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu")
        if x.dtype in (torch.float16, torch.bfloat16):
            x = x.float()
        return x.numpy()
    return np.asarray(x)


def _squeeze_to(x: np.ndarray, ndim: int, name: str) -> np.ndarray:
    """Drops leading size-1 dimensions down to ``ndim``."""
    while x.ndim > ndim and x.shape[0] == 1:
        x = x[0]
    if x.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions (leading 1s allowed), got {x.shape}")
    return x


def disparity_range(depth) -> tuple[float, float] | None:
    """(vmin, vmax) of :func:`colorize_depth`: the disparity's minimum and
    95th percentile over the valid pixels of ``depth``; None without any."""
    depth = _squeeze_to(_to_numpy(depth).astype(np.float64), 2, "disparity_range: 'depth'")
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return None
    disp = 1.0 / depth[valid]
    return float(disp.min()), float(np.percentile(disp, 95))


def colorize_depth(depth, cmap: str = "magma", scale: tuple[float, float] | None = None):
    """Depth [H, W] (tensor or array, leading size-1 dimensions allowed; metres;
    0, negative or non-finite = no depth) -> uint8 [H, W, 3].

    As Monodepth2 shows it: the disparity 1 / depth normalised with vmin its
    minimum and vmax its 95th percentile (nearer pixels saturate), through
    matplotlib's colormap ``cmap``; ``scale`` (vmin, vmax) gives several maps
    one colour scale. Pixels without depth are black; an image without any
    depth is all black.
    """
    from matplotlib import colormaps  # imported here: only previews need it

    depth = _squeeze_to(_to_numpy(depth).astype(np.float64), 2, "colorize_depth: 'depth'")
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if not valid.any():
        return out
    disp = 1.0 / depth[valid]
    vmin, vmax = scale if scale is not None else disparity_range(depth)
    if vmax > vmin:
        normalised = np.clip((disp - vmin) / (vmax - vmin), 0.0, 1.0)
    else:  # one depth everywhere: the middle of the colour map
        normalised = np.full_like(disp, 0.5)
    rgba = colormaps[cmap](normalised)
    out[valid] = np.round(rgba[:, :3] * 255).astype(np.uint8)
    return out


def colorize_mask(mask) -> np.ndarray:
    """Mask [H, W] (bool; numbers count as set above 0.5) -> uint8 [H, W, 3]:
    white where set, black elsewhere."""
    mask = _squeeze_to(_to_numpy(mask), 2, "colorize_mask: 'mask'")
    mask = mask if mask.dtype == bool else mask > 0.5
    return np.repeat((mask.astype(np.uint8) * 255)[..., None], 3, axis=2)


def _resize_nearest(tile: np.ndarray, H: int, W: int) -> np.ndarray:
    """uint8 [h, w, 3] -> [H, W, 3], nearest neighbour."""
    if tile.shape[:2] == (H, W):
        return tile
    x = torch.from_numpy(np.ascontiguousarray(tile)).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(H, W), mode="nearest")
    return x[0].permute(1, 2, 0).round().to(torch.uint8).numpy()


def _image_tile(image) -> np.ndarray:
    """[3, H, W] float in [0, 1] (tensor or array, leading 1s allowed) -> uint8 [H, W, 3]."""
    image = _squeeze_to(_to_numpy(image), 3, "preview_panel: 'image'")
    if image.shape[0] != 3:
        raise ValueError(f"preview_panel: 'image' must be [3, H, W], got {image.shape}")
    image = np.nan_to_num(image.astype(np.float64), nan=0.0)
    return np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8).transpose(1, 2, 0)


def _draw_title(tile: np.ndarray, title: str) -> np.ndarray:
    """The title in white on a black box in the tile's top-left corner
    (only where the tile is tall enough to keep most of it visible)."""
    if not title or tile.shape[0] < 48:
        return tile
    picture = Image.fromarray(tile)
    draw = ImageDraw.Draw(picture)
    left, top, right, bottom = draw.textbbox((2, 1), title)
    draw.rectangle((0, 0, right + 2, bottom + 2), fill=(0, 0, 0))
    draw.text((2, 1), title, fill=(255, 255, 255))
    return np.asarray(picture)


def preview_panel(image, depths: dict, masks: dict | None = None, shared_scale=False):
    """One picture of a sample: uint8 [rows * H, W, 3], its tiles stacked top
    to bottom in this order: ``image`` [3, H, W] (float in [0, 1]), each of
    ``depths`` {title: [H, W] or [1, H, W]} coloured by ``colorize_depth``
    (``shared_scale``: all with the first depth's colour scale), each of
    ``masks`` {title: bool [H, W] or [1, H, W]} white on black.
    Depths and masks of another resolution are resized (nearest) to H, W.
    Each tile but the image carries its title in its top-left corner when
    it is at least 48 pixels tall."""
    first = _image_tile(image)
    H, W = first.shape[:2]
    tiles = [first]
    scale = disparity_range(next(iter(depths.values()))) if shared_scale and depths else None
    for title, depth in depths.items():
        tile = colorize_depth(depth, scale=scale)
        tiles.append(_draw_title(_resize_nearest(tile, H, W), title))
    for title, mask in (masks or {}).items():
        tiles.append(_draw_title(_resize_nearest(colorize_mask(mask), H, W), title))
    return np.concatenate(tiles, axis=0)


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
            array = _to_numpy(image)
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


def mask_stats(mask, truth=None) -> dict:
    """{"coverage": share of pixels set, "iou": IoU with ``truth`` (None
    without it, or when both are empty)} of a bool [H, W] mask."""
    mask = _squeeze_to(_to_numpy(mask), 2, "mask_stats: 'mask'").astype(bool)
    stats = {"coverage": float(mask.mean()), "iou": None}
    if truth is not None:
        truth = _squeeze_to(_to_numpy(truth), 2, "mask_stats: 'truth'").astype(bool)
        union = np.logical_or(mask, truth).sum()
        if union:
            stats["iou"] = float(np.logical_and(mask, truth).sum() / union)
    return stats


def _mask_title(title: str, stats: dict) -> str:
    text = f"{title}\ncov {100 * stats['coverage']:.0f} %"
    return text if stats.get("iou") is None else f"{text}, IoU {stats['iou']:.2f}"


def plot_frames(frames: list[dict], path, max_error: float = 0.5):
    """The report's per-frame panel: one row per frame of ``frames``, each
    {"name": str, "image": [3, H, W] in [0, 1], "gt": [H, W] depth (0: none),
    "depths": {title: [H, W]} (D_c first; all on D_c's disparity scale, one
    colour bar), "error": [H, W] AbsRel of the final depth (NaN: no ground
    truth), "masks": {title: bool [H, W]}, "mask_stats": {title:
    :func:`mask_stats`}}. Columns: image, ground truth, the depths, the error
    (0 to ``max_error``, its own colour bar), the masks (coverage and IoU in
    their titles). Saved as a small PNG at ``path``; returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not frames:
        raise ValueError("plot_frames: no frames")
    names = ["image", "ground truth", *frames[0]["depths"], "AbsRel error", *frames[0]["masks"]]
    H, W = _to_numpy(frames[0]["gt"]).shape[-2:]
    cols, rows = len(names), len(frames)
    cell = 1.7  # inches a column; a row: the frame's height at that width, and its titles
    figure, axes = plt.subplots(
        rows, cols, figsize=(cols * cell, rows * (cell * H / W + 0.4)), squeeze=False
    )
    for r, frame in enumerate(frames):
        row = axes[r]
        row[0].imshow(_image_tile(frame["image"]))
        row[0].set_title(f"image\n{frame.get('name', '')}", fontsize=5)
        depths = {"ground truth": frame["gt"], **frame["depths"]}
        first = next(iter(frame["depths"].values()))
        scale = disparity_range(first) or (0.0, 1.0)
        image = None
        for c, (title, depth) in enumerate(depths.items(), start=1):
            d = _squeeze_to(_to_numpy(depth).astype(np.float64), 2, "plot_frames: depth")
            disp = np.where(np.isfinite(d) & (d > 0), 1.0 / np.where(d > 0, d, 1.0), np.nan)
            image = row[c].imshow(disp, cmap="magma", vmin=scale[0], vmax=scale[1])
            row[c].set_facecolor("black")
            row[c].set_title(title, fontsize=5)
        bar = figure.colorbar(image, ax=row[len(depths)], fraction=0.05, pad=0.02)
        bar.ax.tick_params(labelsize=4)
        bar.set_label("1 / depth", fontsize=4, labelpad=1)
        c = len(depths) + 1
        error = _squeeze_to(_to_numpy(frame["error"]).astype(np.float64), 2, "plot_frames: error")
        shown = row[c].imshow(error, cmap="viridis", vmin=0.0, vmax=max_error)
        row[c].set_facecolor("black")
        valid = np.isfinite(error)
        mean = float(error[valid].mean()) if valid.any() else float("nan")
        row[c].set_title(f"AbsRel error\nmean {mean:.3f}", fontsize=5)
        bar = figure.colorbar(shown, ax=row[c], fraction=0.05, pad=0.02)
        bar.ax.tick_params(labelsize=4)
        for k, (title, mask) in enumerate(frame["masks"].items(), start=c + 1):
            m = _squeeze_to(_to_numpy(mask), 2, "plot_frames: mask").astype(bool)
            row[k].imshow(m, cmap="gray", vmin=0, vmax=1)
            row[k].set_title(_mask_title(title, frame["mask_stats"][title]), fontsize=5)
        for axis in row:
            axis.set_xticks([])
            axis.set_yticks([])
    figure.tight_layout(pad=0.3, w_pad=0.2, h_pad=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    buffer.seek(0)
    # 256 colours (an adaptive palette): a third of the RGB file's size.
    with Image.open(buffer) as picture:
        small = picture.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)
    write_atomic(path, lambda handle: small.save(handle, format="PNG", optimize=True))
    return path
