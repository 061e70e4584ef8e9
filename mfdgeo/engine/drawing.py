"""How depth and masks are shown: Monodepth2's way for depth, the inverse
depth normalised from its minimum to its 95th percentile through
matplotlib's ``magma`` (near is bright, far is dark; pixels without depth
are black); the training previews' panel (:func:`preview_panel`) and the
pipeline report's panel of several test frames (:func:`plot_frames`)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageDraw

from mfdgeo.io import write_atomic


def to_numpy(x) -> np.ndarray:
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
    depth = _squeeze_to(to_numpy(depth).astype(np.float64), 2, "disparity_range: 'depth'")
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

    depth = _squeeze_to(to_numpy(depth).astype(np.float64), 2, "colorize_depth: 'depth'")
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
    mask = _squeeze_to(to_numpy(mask), 2, "colorize_mask: 'mask'")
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
    image = _squeeze_to(to_numpy(image), 3, "preview_panel: 'image'")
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


def mask_stats(mask, truth=None) -> dict:
    """{"coverage": share of pixels set, "iou": IoU with ``truth`` (None
    without it, or when both are empty)} of a bool [H, W] mask."""
    mask = _squeeze_to(to_numpy(mask), 2, "mask_stats: 'mask'").astype(bool)
    stats = {"coverage": float(mask.mean()), "iou": None}
    if truth is not None:
        truth = _squeeze_to(to_numpy(truth), 2, "mask_stats: 'truth'").astype(bool)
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
    H, W = to_numpy(frames[0]["gt"]).shape[-2:]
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
            d = _squeeze_to(to_numpy(depth).astype(np.float64), 2, "plot_frames: depth")
            disp = np.where(np.isfinite(d) & (d > 0), 1.0 / np.where(d > 0, d, 1.0), np.nan)
            image = row[c].imshow(disp, cmap="magma", vmin=scale[0], vmax=scale[1])
            row[c].set_facecolor("black")
            row[c].set_title(title, fontsize=5)
        bar = figure.colorbar(image, ax=row[len(depths)], fraction=0.05, pad=0.02)
        bar.ax.tick_params(labelsize=4)
        bar.set_label("1 / depth", fontsize=4, labelpad=1)
        c = len(depths) + 1
        error = _squeeze_to(to_numpy(frame["error"]).astype(np.float64), 2, "plot_frames: error")
        shown = row[c].imshow(error, cmap="viridis", vmin=0.0, vmax=max_error)
        row[c].set_facecolor("black")
        valid = np.isfinite(error)
        mean = float(error[valid].mean()) if valid.any() else float("nan")
        row[c].set_title(f"AbsRel error\nmean {mean:.3f}", fontsize=5)
        bar = figure.colorbar(shown, ax=row[c], fraction=0.05, pad=0.02)
        bar.ax.tick_params(labelsize=4)
        for k, (title, mask) in enumerate(frame["masks"].items(), start=c + 1):
            m = _squeeze_to(to_numpy(mask), 2, "plot_frames: mask").astype(bool)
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
