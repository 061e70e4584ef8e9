"""Stage 3 of the paper, the library behind ``python -m mfdgeo.cli.make_masks``:
the depth inconsistency masks M_i of every training frame
(:func:`make_masks`), stored at 1 bit per pixel (``mfdgeo.data.mask_store``).

For each training line, un-augmented and un-flipped, at the inconsistent
network's training resolution (or the given size):

- D_c: the stage-1 teacher (single frame);
- D_i: the stage-2 multi-frame network, matching frame -1 with the poses of
  its own pose net (a missing frame -1 is a black frame, as ManyDepth loads
  it, and is counted);
- M_i = (M_o or M_u) and M_g (``mfdgeo.masks.depth_inconsistency_mask``,
  alpha 2, beta 0.85). The road plane is fitted to D_c per frame; where a
  frame shows no plausible road, the last plane fitted in the same sequence
  and camera (the nearest earlier frame with a fit) is used, else the
  nominal level road;
- for comparison, ManyDepth's inconsistency mask on the same frames: the
  complement of ``manydepth_consistency_mask(lowest-cost depth, D_c,
  confidence)``, the cost volume's outputs upsampled (nearest) from 1/4 to
  full resolution. ManyDepth compares against its own jointly trained
  teacher; here the mono depth is D_c, so that both masks see the same
  single-frame depth.

Output folder (``/`` in a drive's folder name becomes ``__``)::

    masks.json                    sizes, settings, storage comparison
    <date>__<drive>.npz           M_i of one drive, both cameras (save_packed_masks)
    manydepth/<date>__<drive>.npz ManyDepth's inconsistency mask, the same keys
    sequences/<date>__<drive>.json  per frame: the ground plane and its source,
                                  whether frame -1 was missing; PNG sizes
    mask_quality.json             precision / recall / IoU against the data's
                                  motion masks (only when it has them)

Resumable: a drive is finished when its M_i file, written last and
atomically, holds every frame the split asks for (with its companions
beside it); a rerun skips finished drives and redoes the others. A folder
made with other settings (size, alpha, beta, networks) is refused.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mfdgeo.data.kitti import read_split
from mfdgeo.data.loading import (
    build_dataset,
    check_images,
    image_format,
    motion_mask_paths,
    read_motion_mask,
)
from mfdgeo.data.mask_store import (
    MANYDEPTH_DIR,
    SEQUENCES_DIR,
    SUMMARY,
    MaskStore,
    PackedMasks,
    check_file_stems,
    manydepth_mask_path,
    mask_path,
    png_bytes,
    save_packed_masks,
    sequence_record_path,
)
from mfdgeo.data.motion_truth import PooledQuality, has_instances, kind_map
from mfdgeo.engine.checkpoint import load_networks
from mfdgeo.engine.networks import Networks, batch_depth, iter_depth
from mfdgeo.io import write_text_atomic
from mfdgeo.masks import depth_inconsistency_mask, manydepth_consistency_mask, mask_quality

QUALITY = "mask_quality.json"
# masks.json entries that must match for a rerun to reuse a folder's masks.
SETTINGS = (
    "height",
    "width",
    "alpha",
    "beta",
    "intrinsics",
    "teacher_folder",
    "inconsistent_folder",
    "alignment",
    "inconsistent_depth",
)
# Where D_i comes from: the stage-2 network's depth, or its cost volume's
# lowest-cost depth on confident pixels (D_c elsewhere, i.e. consistent).
INCONSISTENT_DEPTHS = ("network", "lowest_cost")


# --- checks ------------------------------------------------------------------


def check_networks(teacher_nets: Networks, inconsistent_nets: Networks, names=("", "")) -> None:
    """ValueError naming the folder when a run lacks the network it must give."""
    if teacher_nets.teacher is None:
        raise ValueError(
            f"--teacher_folder {names[0]}holds no teacher (mono_encoder.pth, mono_depth.pth)"
        )
    if inconsistent_nets.depth is None or inconsistent_nets.pose is None:
        raise ValueError(
            f"--inconsistent_folder {names[1]}holds no multi-frame network and pose net "
            "(encoder.pth, depth.pth, pose_encoder.pth, pose.pth)"
        )


def check_entries(data_path, entries, img_ext: str) -> None:
    """FileNotFoundError naming the first missing target image; ValueError
    when two drives would share one mask file."""
    check_images(data_path, entries, img_ext)
    check_file_stems(e[0] for e in entries)


def _finished(out_dir, folder: str, keys, height: int, width: int) -> bool:
    """The drive's three files exist and its M_i file holds ``keys`` at this size."""
    paths = (
        mask_path(out_dir, folder),
        manydepth_mask_path(out_dir, folder),
        sequence_record_path(out_dir, folder),
    )
    if not all(p.is_file() for p in paths):
        return False
    try:
        packed = PackedMasks(paths[0])
    except (OSError, ValueError, KeyError):
        return False  # unreadable: made again
    return (packed.height, packed.width) == (height, width) and all(k in packed for k in keys)


# --- quality -----------------------------------------------------------------


def measure_quality(out_dir, data_path, entries, truth_paths, height: int, width: int) -> dict:
    """M_i and ManyDepth's mask against the data's motion masks: per frame
    (``mask_quality``) and overall, pooled over all pixels of all frames
    (true / false positives and false negatives summed, then the scores),
    with ``by_kind`` of motion where the data has instance masks
    (mfdgeo.data.motion_truth.PooledQuality)."""
    mi_store = MaskStore(out_dir)
    md_store = {}
    totals = {"mi": PooledQuality(), "manydepth": PooledQuality()}
    frames = []
    for (folder, frame, side), path in zip(entries, truth_paths, strict=True):
        if folder not in md_store:
            md_store[folder] = PackedMasks(manydepth_mask_path(out_dir, folder))
        truth = read_motion_mask(path, height, width)
        kinds = None
        if has_instances(data_path, folder):
            kinds = kind_map(data_path, folder, side, frame, height, width)
        row = {"folder": folder, "frame": frame, "side": side}
        for name, pred in (
            ("mi", mi_store[folder, side, frame]),
            ("manydepth", md_store[folder][folder, side, frame]),
        ):
            row[name] = mask_quality(pred, truth)
            totals[name].add(pred.numpy(), truth.numpy(), kinds)
        frames.append(row)
    return {
        "pooled": "overall scores from true / false positive and false negative counts "
        "summed over all pixels of all frames",
        "frames_scored": len(frames),
        **{name: total.result() for name, total in totals.items()},
        "frames": frames,
    }


def mask_settings(
    height,
    width,
    intrinsics,
    teacher_folder,
    inconsistent_folder,
    *,
    alpha,
    beta,
    alignment="mode",
    inconsistent_depth="network",
) -> dict:
    """masks.json's SETTINGS (the folders resolved)."""

    def folder(path):
        return None if path is None else str(Path(path).resolve())

    return {
        "height": height,
        "width": width,
        "alpha": alpha,
        "beta": beta,
        "intrinsics": intrinsics,
        "teacher_folder": folder(teacher_folder),
        "inconsistent_folder": folder(inconsistent_folder),
        "alignment": alignment,
        "inconsistent_depth": inconsistent_depth,
    }


def check_out_dir(out_dir, settings: dict) -> None:
    """ValueError naming masks.json when ``out_dir`` holds masks made with other settings."""
    path = Path(out_dir) / SUMMARY
    if not path.is_file():
        return
    try:
        previous = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"cannot read {path}: {error}") from error
    for name in SETTINGS:
        if previous.get(name) != settings[name]:
            raise ValueError(
                f"{path}: these masks were made with {name} {previous.get(name)!r}, not "
                f"{settings[name]!r}: use another --out (or remove the folder)"
            )


class _Drive:
    """The masks of one drive as they are made; ``fitted[side]`` is the last
    plane fitted to that camera's frames, the fallback of the next."""

    def __init__(self, folder: str):
        self.folder = folder
        self.keys, self.inconsistent, self.manydepth, self.frames = [], [], [], []
        self.fitted = {}

    def add(
        self, side, frame, d_i, d_c, K, manydepth, previous_missing, alpha, beta, alignment="mode"
    ):
        masks = depth_inconsistency_mask(
            d_i, d_c, K, alpha, beta, fallback=self.fitted.get(side), alignment=alignment
        )
        plane = masks.planes[0]
        if plane.source == "fit":
            self.fitted[side] = plane
        self.keys.append((self.folder, side, frame))
        self.inconsistent.append(masks.inconsistent[0, 0].numpy())
        self.manydepth.append(manydepth[0, 0].numpy())
        self.frames.append(
            {
                "side": side,
                "frame": frame,
                "previous_missing": previous_missing,
                "plane": {
                    "source": plane.source,
                    "height": plane.height,
                    "normal": [float(x) for x in plane.normal],
                    "inliers": plane.inliers,
                },
                "mi_pixels": int(masks.inconsistent.sum()),
                "manydepth_pixels": int(manydepth.sum()),
            }
        )

    def write(self, out_dir) -> None:
        """ManyDepth's masks and the record first, M_i last: the M_i file's
        presence marks the drive finished."""
        mi, md = np.stack(self.inconsistent), np.stack(self.manydepth)
        save_packed_masks(
            manydepth_mask_path(out_dir, self.folder), torch.from_numpy(md), self.keys
        )
        record = {
            "folder": self.folder,
            "png_bytes": sum(png_bytes(m) for m in mi),
            "png_1bit_bytes": sum(png_bytes(m, "1") for m in mi),
            "frames": self.frames,
        }
        text = json.dumps(record, indent=1) + "\n"
        write_text_atomic(sequence_record_path(out_dir, self.folder), text)
        save_packed_masks(mask_path(out_dir, self.folder), torch.from_numpy(mi), self.keys)


@torch.no_grad()
def mask_inputs(
    teacher_nets: Networks, batch: dict, multi: dict, *, device, inconsistent_depth: str = "network"
):
    """(D_c, D_i, ManyDepth's inconsistency mask, K [B, 3, 3]) of a batch, on
    the CPU: ``multi`` is the inconsistent network's
    :func:`mfdgeo.engine.networks.batch_depth` of ``batch`` (mode
    "multi_frame", e.g. as :func:`mfdgeo.engine.networks.iter_depth` yields
    it), D_c the teacher's depth of the same batch. The cost volume's
    lowest-cost depth and confidence are upsampled nearest to the target's
    size. ``inconsistent_depth``: D_i is the network's depth, or
    ("lowest_cost") the lowest-cost depth where the cost volume is confident
    and D_c elsewhere."""
    d_c = batch_depth(teacher_nets, batch, "teacher", device=device)["depth"]
    size = d_c.shape[-2:]
    lowest = F.interpolate(multi["lowest_cost"], size=size, mode="nearest")
    confidence = F.interpolate(multi["confidence"].float(), size=size, mode="nearest") > 0.5
    manydepth = ~manydepth_consistency_mask(lowest, d_c, confidence)
    d_i = multi["depth"]
    if inconsistent_depth == "lowest_cost":
        d_i = torch.where(confidence, lowest, d_c)
    return d_c.cpu(), d_i.cpu(), manydepth.cpu(), batch[("K", 0)][:, :3, :3].cpu()


def _summary(out_dir, entries, folders, settings) -> dict:
    """masks.json's content, from the drives' files and records."""
    records = [json.loads(sequence_record_path(out_dir, f).read_text()) for f in folders]
    rows = [row for record in records for row in record["frames"]]
    pixels = max(len(rows) * settings["height"] * settings["width"], 1)
    return {
        **settings,
        "frames": len(entries),
        "sequences": len(folders),
        "bytes": sum(mask_path(out_dir, f).stat().st_size for f in folders),
        "png_bytes": sum(r["png_bytes"] for r in records),
        "png_bytes_how": "measured: every mask encoded as an 8-bit grayscale (0 / 255) PNG "
        "with PIL's default settings",
        "png_1bit_bytes": sum(r["png_1bit_bytes"] for r in records),
        "raw_bytes": pixels if rows else 0,
        "manydepth_bytes": sum(manydepth_mask_path(out_dir, f).stat().st_size for f in folders),
        "planes": {
            s: sum(r["plane"]["source"] == s for r in rows) for s in ("fit", "fallback", "nominal")
        },
        "previous_missing": sum(r["previous_missing"] for r in rows),
        "mi_fraction": sum(r["mi_pixels"] for r in rows) / pixels,
        "manydepth_fraction": sum(r["manydepth_pixels"] for r in rows) / pixels,
        "mask_file": "<folder with '/' replaced by '__'>.npz",
        "complete": True,
    }


@torch.no_grad()
def make_masks(
    teacher_nets: Networks,
    inconsistent_nets: Networks,
    data_path,
    entries,
    out_dir,
    *,
    height: int | None = None,
    width: int | None = None,
    alpha: float = 2.0,
    beta: float = 0.85,
    kind: str = "synthetic",
    png: bool = False,
    batch_size: int = 4,
    num_workers: int = 0,
    device="cpu",
    teacher_folder=None,
    inconsistent_folder=None,
    progress: bool = True,
    alignment: str = "mode",
    inconsistent_depth: str = "network",
) -> dict:
    """Writes the masks of ``entries`` ((folder, frame, side) split lines)
    to ``out_dir`` (layout in the module's docstring) and returns the
    summary written to masks.json, with ``"quality"`` (mask_quality.json's
    overall scores, when the data has motion masks), ``"computed"`` and
    ``"skipped"`` (drives) and ``"seconds"``.

    ``height`` / ``width`` default to the inconsistent network's training
    size; ``kind`` and ``png`` are the data's (``mfdgeo.data.loading.image_format``:
    ManyDepth's fixed intrinsics for KITTI, as the trainer, the calibration
    for the synthetic data); ``teacher_folder`` / ``inconsistent_folder`` are
    recorded (and compared on a rerun). The networks are put in eval mode
    on ``device``. ``alignment`` is depth_inconsistency_mask's,
    ``inconsistent_depth`` mask_inputs'."""
    start = time.perf_counter()
    check_networks(teacher_nets, inconsistent_nets)
    height = int(height or inconsistent_nets.height)
    width = int(width or inconsistent_nets.width)
    entries, intrinsics = _checked_entries(data_path, entries, kind, png)
    truth_paths = motion_mask_paths(data_path, entries)
    out_dir = Path(out_dir)
    chosen = dict(
        alpha=alpha, beta=beta, alignment=alignment, inconsistent_depth=inconsistent_depth
    )
    settings = mask_settings(
        height, width, intrinsics, teacher_folder, inconsistent_folder, **chosen
    )
    _start_folder(out_dir, settings)
    entries, by_folder, done, pending = _by_drive(out_dir, entries, height, width)
    for nets in (teacher_nets, inconsistent_nets):
        nets.eval().to(device)
    dataset = build_dataset(
        kind, data_path, pending, height, width, frames=(0, -1), num_scales=1, png=png
    )
    loader = _loader(dataset, batch_size, num_workers, device)
    batches = iter_depth(inconsistent_nets, loader, "multi_frame", device=device)
    options = {"device": device, "progress": progress, **chosen}
    _write_drives(teacher_nets, batches, pending, out_dir, len(entries), options)

    summary = _summary(out_dir, entries, list(by_folder), settings)
    write_text_atomic(out_dir / SUMMARY, json.dumps(summary, indent=2) + "\n")
    result = {**summary, "computed": len(by_folder) - len(done), "skipped": len(done)}
    if truth_paths is not None:
        result["quality"] = _write_quality(out_dir, data_path, entries, truth_paths, height, width)
    result["seconds"] = time.perf_counter() - start
    return result


def _checked_entries(data_path, entries, kind: str, png: bool) -> tuple[list, str]:
    """(``entries`` as (folder, frame, side) of str, int, str; the data's
    intrinsics' name), each line's images checked; ValueError for a
    repeated line."""
    entries = [(str(f), int(k), str(s)) for f, k, s in entries]
    if len(set(entries)) != len(entries):
        raise ValueError("make_masks: 'entries' holds repeated lines")
    img_ext, intrinsics = image_format(kind, png)
    check_entries(data_path, entries, img_ext)
    return entries, intrinsics


def _loader(dataset, batch_size: int, num_workers: int, device):
    """The dataset's batches in order (pinned memory for a CUDA device)."""
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        num_workers=num_workers,
        pin_memory=str(device).startswith("cuda"),
    )


def _by_drive(out_dir: Path, entries: list, height: int, width: int) -> tuple:
    """(the lines sorted by drive, camera and frame; {drive: its mask keys};
    the drives already finished in ``out_dir``; the lines still to do)."""
    entries = sorted(entries, key=lambda e: (e[0], e[2], e[1]))
    by_folder: dict[str, list] = {}
    for folder, frame, side in entries:
        by_folder.setdefault(folder, []).append((folder, side, frame))
    done = {f for f, keys in by_folder.items() if _finished(out_dir, f, keys, height, width)}
    return entries, by_folder, done, [e for e in entries if e[0] not in done]


def _write_quality(out_dir: Path, data_path, entries, truth_paths, height: int, width: int):
    """Writes mask_quality.json; returns its overall scores of M_i and ManyDepth's mask."""
    quality = measure_quality(out_dir, data_path, entries, truth_paths, height, width)
    write_text_atomic(out_dir / QUALITY, json.dumps(quality, indent=1) + "\n")
    return {k: quality[k] for k in ("mi", "manydepth")}


def _start_folder(out_dir: Path, settings: dict) -> None:
    """Checks ``out_dir``'s earlier settings, makes its folders and marks
    its masks.json unfinished."""
    check_out_dir(out_dir, settings)
    for sub in (MANYDEPTH_DIR, SEQUENCES_DIR):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / SUMMARY, json.dumps({**settings, "complete": False}, indent=2))


def _write_drives(
    teacher_nets: Networks, batches, pending: list, out_dir: Path, total: int, options: dict
) -> None:
    """The masks of the ``pending`` lines (sorted by drive) from ``batches``,
    the inconsistent network's (batch, multi-frame depth) of them in order;
    each drive is written once its last frame is done. The progress bar
    counts the ``total`` lines, the finished drives' done already.
    ``options``: device, inconsistent_depth (of :func:`mask_inputs`),
    progress (the bar), alpha, beta and alignment (of :meth:`_Drive.add`)."""
    device, inconsistent_depth = options["device"], options["inconsistent_depth"]
    alpha, beta, alignment = options["alpha"], options["beta"], options["alignment"]
    lines = iter(pending)
    drive = None
    initial, disable = total - len(pending), not options["progress"]
    with tqdm(total=total, initial=initial, unit="frame", desc="masks", disable=disable) as bar:
        for batch, multi in batches:
            d_c, d_i, manydepth, K = mask_inputs(
                teacher_nets, batch, multi, device=device, inconsistent_depth=inconsistent_depth
            )
            for j in range(d_c.shape[0]):
                folder, frame, side = next(lines)
                if drive is None or drive.folder != folder:
                    if drive is not None:
                        drive.write(out_dir)
                    drive = _Drive(folder)
                one = slice(j, j + 1)
                missing = bool(batch[("missing", -1)][j])
                drive.add(
                    side,
                    frame,
                    d_i[one],
                    d_c[one],
                    K[one],
                    manydepth[one],
                    missing,
                    alpha,
                    beta,
                    alignment,
                )
                bar.update(1)
        if drive is not None:
            drive.write(out_dir)


# --- a run from weights folders ----------------------------------------------------


@dataclass
class MaskJob:
    """A stage-3 run with everything checked that can be before predicting
    (:func:`prepare`); :meth:`run` makes the masks."""

    teacher: Networks
    inconsistent: Networks
    data_path: str
    entries: list
    out_dir: Path
    height: int
    width: int
    options: dict = field(default_factory=dict)  # make_masks' settings

    def run(self, *, batch_size: int = 4, num_workers: int = 0, progress: bool = True) -> dict:
        """:func:`make_masks` of the job; returns its summary."""
        return make_masks(
            self.teacher,
            self.inconsistent,
            self.data_path,
            self.entries,
            self.out_dir,
            height=self.height,
            width=self.width,
            batch_size=batch_size,
            num_workers=num_workers,
            progress=progress,
            **self.options,
        )


def prepare(
    teacher_folder,
    inconsistent_folder,
    data_path,
    lines,
    out_dir,
    *,
    kind: str = "synthetic",
    png: bool = False,
    height: int | None = None,
    width: int | None = None,
    alpha: float = 2.0,
    beta: float = 0.85,
    alignment: str = "mode",
    inconsistent_depth: str = "network",
    device="cpu",
) -> MaskJob:
    """Loads both weights folders and checks the networks, the split file
    ``lines``, its images and ``out_dir``'s settings; FileNotFoundError /
    ValueError naming the folder or file."""
    teacher = load_networks(teacher_folder, device)
    inconsistent = load_networks(inconsistent_folder, device)
    check_networks(teacher, inconsistent, (f"{teacher_folder} ", f"{inconsistent_folder} "))
    entries = read_split(lines)
    img_ext, intrinsics = image_format(kind, png)
    check_entries(data_path, entries, img_ext)
    height = height or inconsistent.height
    width = width or inconsistent.width
    chosen = dict(
        alpha=alpha, beta=beta, alignment=alignment, inconsistent_depth=inconsistent_depth
    )
    check_out_dir(
        out_dir,
        mask_settings(height, width, intrinsics, teacher_folder, inconsistent_folder, **chosen),
    )
    folders = {"teacher_folder": teacher_folder, "inconsistent_folder": inconsistent_folder}
    options = {**chosen, "kind": kind, "png": png, "device": device, **folders}
    return MaskJob(teacher, inconsistent, data_path, entries, out_dir, height, width, options)
