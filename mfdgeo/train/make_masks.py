"""Stage 3 of the paper: the depth inconsistency masks M_i of every training
frame, stored at 1 bit per pixel:
`python -m mfdgeo.train.make_masks --teacher_folder T --inconsistent_folder I --data_path D
--split S --out DIR`.

For each line of ``<split>/train_files.txt`` (``<data_path>/splits/<split>/``
first, else the repository's ``splits/<split>/``), un-augmented and
un-flipped, at the inconsistent network's training resolution (or
``--height`` / ``--width``):

- D_c: the stage-1 teacher of ``--teacher_folder`` (single frame);
- D_i: the stage-2 multi-frame network of ``--inconsistent_folder``, matching
  frame -1 with the poses of its own pose net (a missing frame -1 is a black
  frame, as ManyDepth loads it, and is counted);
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

Errors are one line: bad flags and missing inputs exit with code 2, a file
that cannot be read while the masks are made with code 1.
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from tqdm import tqdm

from mfdgeo.io import write_text_atomic
from mfdgeo.masks import (
    ALIGNMENTS,
    PackedMasks,
    depth_inconsistency_mask,
    manydepth_consistency_mask,
    mask_quality,
    save_packed_masks,
)

from .checkpoint import load_networks
from .datasets.kitti import SIDE_TO_CAMERA, KITTIRawDataset, read_split
from .kitti_format import frame_name
from .motion_truth import PooledQuality, has_instances, kind_map
from .networks import Networks, predict_depth
from .options import DEFAULT_DATA_PATH, SPLITS_ROOT, OneLineParser, one_line, split_folder

PROG = "python -m mfdgeo.train.make_masks"
SUMMARY, QUALITY = "masks.json", "mask_quality.json"
MANYDEPTH_DIR, SEQUENCES_DIR = "manydepth", "sequences"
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


# --- file layout -------------------------------------------------------------


def _file_stem(folder: str) -> str:
    return folder.strip("/").replace("/", "__")


def mask_path(out_dir, folder: str) -> Path:
    """The M_i file of a drive: ``<out_dir>/<folder, "/" -> "__">.npz``
    (KITTI's ``2011_09_26/2011_09_26_drive_0001_sync`` ->
    ``2011_09_26__2011_09_26_drive_0001_sync.npz``); both cameras share it."""
    return Path(out_dir) / f"{_file_stem(folder)}.npz"


def manydepth_mask_path(out_dir, folder: str) -> Path:
    """ManyDepth's inconsistency mask of a drive, keys as :func:`mask_path`'s."""
    return Path(out_dir) / MANYDEPTH_DIR / f"{_file_stem(folder)}.npz"


def sequence_record_path(out_dir, folder: str) -> Path:
    return Path(out_dir) / SEQUENCES_DIR / f"{_file_stem(folder)}.json"


def motion_mask_path(data_path, folder: str, side: str, frame: int) -> str:
    """The data's ground-truth motion mask (the synthetic data's, 255 = moving)."""
    camera = f"image_0{SIDE_TO_CAMERA[side]}"
    return os.path.join(data_path, folder, "dynamic_mask", camera, frame_name(frame))


class MaskStore:
    """The masks of a :func:`make_masks` output folder, for the training
    loader: ``store[folder, side, frame]`` is M_i, a bool [H, W] tensor
    (True = inconsistent, i.e. dynamic), at the resolution the masks were
    made at (``height`` / ``width``, from masks.json; None without it). The
    mask is of the un-flipped frame: a loader that flips the image flips
    the mask too.

    Lazy: a drive's file is opened on first access and kept (its packed bits,
    1 bit per pixel, in memory: KITTI's eigen_zhou at 640 x 192 is ~0.6 GB
    in all, per process), at most ``max_open`` files at a time if given
    (least recently used closed first). ``key in store`` is False for a frame
    without a mask; ``store[key]`` raises KeyError naming the key."""

    def __init__(self, out_dir, max_open: int | None = None):
        self.out_dir = Path(out_dir)
        if not self.out_dir.is_dir():
            raise FileNotFoundError(f"no mask folder {self.out_dir}")
        self.max_open = max_open
        self._open: dict[str, PackedMasks] = {}
        self.info = {}
        if (self.out_dir / SUMMARY).is_file():
            try:
                self.info = json.loads((self.out_dir / SUMMARY).read_text())
            except json.JSONDecodeError as error:
                raise ValueError(f"cannot read {self.out_dir / SUMMARY}: {error}") from error
        self.height, self.width = self.info.get("height"), self.info.get("width")

    def _packed(self, folder: str) -> PackedMasks | None:
        if folder in self._open:
            self._open[folder] = self._open.pop(folder)  # most recently used last
            return self._open[folder]
        path = mask_path(self.out_dir, folder)
        if not path.is_file():
            return None  # not cached: a drive finished later is found
        try:
            packed = PackedMasks(path)
        except (OSError, ValueError, KeyError) as error:
            raise ValueError(f"cannot read masks {path}: {error}") from error
        self._open[folder] = packed
        if self.max_open is not None and len(self._open) > self.max_open:
            self._open.pop(next(iter(self._open)))
        return packed

    @staticmethod
    def _folder(key) -> str:
        if not (isinstance(key, tuple) and len(key) == 3 and isinstance(key[0], str)):
            raise ValueError(
                f"MaskStore: key must be a (folder: str, side: 'l' | 'r', frame: int) tuple, "
                f"got {key!r}"
            )
        return key[0]

    def __contains__(self, key) -> bool:
        packed = self._packed(self._folder(key))
        return packed is not None and key in packed

    def missing(self, keys) -> list:
        """The (folder, side, frame) keys without a mask, e.g. to check a
        training split before the first step."""
        return [key for key in keys if key not in self]

    def __getitem__(self, key) -> torch.Tensor:
        folder = self._folder(key)
        packed = self._packed(folder)
        if packed is None or key not in packed:
            where = mask_path(self.out_dir, folder)
            why = "no such file" if packed is None else "not in it"
            raise KeyError(f"no inconsistency mask for {key!r} ({where}: {why})")
        return packed[key]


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
    probe = KITTIRawDataset(data_path, [], 32, 32, img_ext=img_ext)
    for entry in entries:
        path = probe.image_path(*entry)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"missing image {path}")
    stems = {}
    for folder in sorted({e[0] for e in entries}):
        other = stems.setdefault(_file_stem(folder), folder)
        if other != folder:
            raise ValueError(f"drives {other!r} and {folder!r} would share one mask file")


def _motion_mask_paths(data_path, entries) -> list[str] | None:
    """The ground-truth motion masks of every entry, or None when the data
    has none; FileNotFoundError when only some frames have one."""
    paths = [motion_mask_path(data_path, f, s, k) for f, k, s in entries]
    present = [os.path.isfile(p) for p in paths]
    if not any(present):
        return None
    if not all(present):
        raise FileNotFoundError(f"missing motion mask {paths[present.index(False)]}")
    return paths


def read_motion_mask(path: str, height: int, width: int) -> torch.Tensor:
    """A 0 / 255 motion mask PNG -> bool [height, width], resized nearest
    (torch's rule, as the training loader resizes it)."""
    with Image.open(path) as image:
        mask = torch.from_numpy(np.asarray(image.convert("L")) > 127)
    resized = F.interpolate(mask[None, None].float(), size=(height, width), mode="nearest")
    return resized[0, 0] > 0.5


# --- storage -----------------------------------------------------------------


def png_bytes(mask: np.ndarray, mode: str = "L") -> int:
    """Size of a bool [H, W] mask as a PNG written by PIL (default settings):
    ``"L"`` 8-bit grayscale 0 / 255, ``"1"`` 1-bit. Encoded in memory; the
    bytes are those a file would hold."""
    image = Image.fromarray(mask.astype(np.uint8) * 255, mode="L")
    if mode == "1":
        image = image.convert("1")
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.tell()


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


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GB"


def storage_report(summary: dict) -> str:
    n, b = max(summary["frames"], 1), summary["bytes"]
    ratio = summary["png_bytes"] / b if b else float("nan")
    return (
        f"-> {summary['frames']} masks of {summary['height']} x {summary['width']} in "
        f"{summary['sequences']} drives:\n"
        f"   1-bit packed .npz (this folder)  {_human(b):>10}  ({_human(b / n)} a frame)\n"
        f"   8-bit PNG, measured              {_human(summary['png_bytes']):>10}  "
        f"({ratio:.1f}x the .npz)\n"
        f"   1-bit PNG, measured              {_human(summary['png_1bit_bytes']):>10}\n"
        f"   uncompressed bool (1 byte/pixel) {_human(summary['raw_bytes']):>10}"
    )


# --- quality -----------------------------------------------------------------


def measure_quality(out_dir, data_path, entries, truth_paths, height: int, width: int) -> dict:
    """M_i and ManyDepth's mask against the data's motion masks: per frame
    (``mask_quality``) and overall, pooled over all pixels of all frames
    (true / false positives and false negatives summed, then the scores),
    with ``by_kind`` of motion where the data has instance masks
    (mfdgeo.train.motion_truth.PooledQuality)."""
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


# --- the stage -----------------------------------------------------------------


def _settings(
    height,
    width,
    alpha,
    beta,
    intrinsics,
    teacher_folder,
    inconsistent_folder,
    alignment="mode",
    inconsistent_depth="network",
):
    def folder(path):
        return None if path is None else str(Path(path).resolve())

    return {
        "height": height, "width": width, "alpha": alpha, "beta": beta,
        "intrinsics": intrinsics, "teacher_folder": folder(teacher_folder),
        "inconsistent_folder": folder(inconsistent_folder), "alignment": alignment,
        "inconsistent_depth": inconsistent_depth,
    }  # fmt: skip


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
        self.frames.append({
            "side": side, "frame": frame, "previous_missing": previous_missing,
            "plane": {"source": plane.source, "height": plane.height,
                      "normal": [float(x) for x in plane.normal], "inliers": plane.inliers},
            "mi_pixels": int(masks.inconsistent.sum()), "manydepth_pixels": int(manydepth.sum()),
        })  # fmt: skip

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


def predict_mask_inputs(
    teacher_nets, inconsistent_nets, batch, device, size, inconsistent_depth="network"
):
    """(D_c, D_i, ManyDepth's inconsistency mask, K) of a batch, on the CPU.
    ``inconsistent_depth``: D_i is the network's depth, or ("lowest_cost")
    the cost volume's lowest-cost depth where it is confident and D_c
    elsewhere."""
    target = batch[("color", 0, 0)].to(device)
    K = batch[("K", 0)].to(device)
    previous = {-1: batch[("color", -1, 0)].to(device)}
    d_c = predict_depth(teacher_nets, target, K, mode="mono")["depth"]
    multi = predict_depth(inconsistent_nets, target, K, previous=previous, mode="multi")
    lowest = F.interpolate(multi["lowest_cost"], size=size, mode="nearest")
    confidence = F.interpolate(multi["confidence"].float(), size=size, mode="nearest") > 0.5
    manydepth = ~manydepth_consistency_mask(lowest, d_c, confidence)
    d_i = multi["depth"]
    if inconsistent_depth == "lowest_cost":
        d_i = torch.where(confidence, lowest, d_c)
    return d_c.cpu(), d_i.cpu(), manydepth.cpu(), K[:, :3, :3].cpu()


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
    teacher_nets: Networks, inconsistent_nets: Networks, data_path, entries, out_dir, *,
    height: int | None = None, width: int | None = None, alpha: float = 2.0,
    beta: float = 0.85, intrinsics: str = "calibration", img_ext: str = ".png",
    batch_size: int = 4, num_workers: int = 0, device="cpu", teacher_folder=None,
    inconsistent_folder=None, progress: bool = True, alignment: str = "mode",
    inconsistent_depth: str = "network",
) -> dict:  # fmt: skip
    """Writes the masks of ``entries`` ((folder, frame, side) split lines)
    to ``out_dir`` (layout in the module's docstring) and returns the
    summary written to masks.json, with ``"quality"`` (mask_quality.json's
    overall scores, when the data has motion masks), ``"computed"`` and
    ``"skipped"`` (drives) and ``"seconds"``.

    ``height`` / ``width`` default to the inconsistent network's training
    size; ``intrinsics`` is KITTIRawDataset's (``"manydepth"`` for KITTI,
    as the trainer); ``teacher_folder`` / ``inconsistent_folder`` are
    recorded (and compared on a rerun). The networks are put in eval mode
    on ``device``. ``alignment`` is depth_inconsistency_mask's,
    ``inconsistent_depth`` predict_mask_inputs'."""
    start = time.perf_counter()
    check_networks(teacher_nets, inconsistent_nets)
    height = int(height or inconsistent_nets.height)
    width = int(width or inconsistent_nets.width)
    entries = [(str(f), int(k), str(s)) for f, k, s in entries]
    if len(set(entries)) != len(entries):
        raise ValueError("make_masks: 'entries' holds repeated lines")
    check_entries(data_path, entries, img_ext)
    truth_paths = _motion_mask_paths(data_path, entries)
    out_dir = Path(out_dir)
    settings = _settings(height, width, alpha, beta, intrinsics, teacher_folder,
                         inconsistent_folder, alignment, inconsistent_depth)  # fmt: skip
    check_out_dir(out_dir, settings)
    for sub in (MANYDEPTH_DIR, SEQUENCES_DIR):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / SUMMARY, json.dumps({**settings, "complete": False}, indent=2))

    entries = sorted(entries, key=lambda e: (e[0], e[2], e[1]))  # drive, camera, frame
    by_folder: dict[str, list] = {}
    for folder, frame, side in entries:
        by_folder.setdefault(folder, []).append((folder, side, frame))
    done = {f for f, keys in by_folder.items() if _finished(out_dir, f, keys, height, width)}
    pending = [e for e in entries if e[0] not in done]

    for nets in (teacher_nets, inconsistent_nets):
        nets.eval().to(device)
    dataset = KITTIRawDataset(
        data_path, pending, height, width, frame_idxs=(0, -1), num_scales=1, is_train=False,
        img_ext=img_ext, intrinsics=intrinsics,
    )  # fmt: skip
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers,
        pin_memory=str(device).startswith("cuda"),
    )  # fmt: skip
    lines = iter(pending)
    drive = None
    with tqdm(total=len(entries), initial=len(entries) - len(pending), unit="frame",
              desc="masks", disable=not progress) as bar:  # fmt: skip
        for batch in loader:
            d_c, d_i, manydepth, K = predict_mask_inputs(
                teacher_nets, inconsistent_nets, batch, device, (height, width), inconsistent_depth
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

    summary = _summary(out_dir, entries, list(by_folder), settings)
    write_text_atomic(out_dir / SUMMARY, json.dumps(summary, indent=2) + "\n")
    result = {**summary, "computed": len(by_folder) - len(done), "skipped": len(done)}
    if truth_paths is not None:
        quality = measure_quality(out_dir, data_path, entries, truth_paths, height, width)
        write_text_atomic(out_dir / QUALITY, json.dumps(quality, indent=1) + "\n")
        result["quality"] = {k: quality[k] for k in ("mi", "manydepth")}
    result["seconds"] = time.perf_counter() - start
    return result


# --- command line ----------------------------------------------------------------


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description="Stage 3: depth inconsistency masks M_i.")
    add = p.add_argument
    add("--teacher_folder", required=True, help="weights of the stage-1 teacher run (D_c)")
    add(
        "--inconsistent_folder",
        required=True,
        help="weights of the stage-2 inconsistent run (D_i, with its pose net)",
    )
    add("--data_path", default=DEFAULT_DATA_PATH, help="the training data")
    add(
        "--split",
        default="eigen_zhou",
        help="<data_path>/splits/<split>/train_files.txt, else the repository's splits/<split>/",
    )
    add(
        "--dataset",
        default="kitti",
        choices=["kitti", "synthetic"],
        help="kitti: ManyDepth's fixed intrinsics, as the trainer; synthetic: its calibration",
    )
    add("--png", action="store_true", help="the KITTI images are .png (else .jpg)")
    add("--out", required=True, help="output folder (resumable)")
    add("--height", type=int, default=None, help="default: the inconsistent run's")
    add("--width", type=int, default=None, help="default: the inconsistent run's")
    add("--alpha", type=float, default=2.0, help="M_o: D_i* > alpha D_c")
    add("--beta", type=float, default=0.85, help="M_u: D_i* < beta D_c")
    add(
        "--alignment",
        choices=ALIGNMENTS,
        default="mode",
        help="D_i scaled onto D_c by the mode of their log ratio (robust to many moving "
        "pixels; default) or by the medians (the paper's)",
    )
    add(
        "--inconsistent_depth",
        choices=INCONSISTENT_DEPTHS,
        default="network",
        help="D_i: the stage-2 network's depth, or its cost volume's lowest-cost depth on "
        "confident pixels (D_c elsewhere)",
    )
    add("--batch_size", type=int, default=4)
    add("--num_workers", type=int, default=2)
    add("--device", choices=["cpu", "cuda"], default=None, help="default: cuda when available")
    add("--no_progress", action="store_true", help="no progress bar")
    return p


def problems(args) -> list[str]:
    """What is wrong with the flags, each a line naming the flag or file."""
    found = []
    for name in ("teacher_folder", "inconsistent_folder", "data_path"):
        if not Path(getattr(args, name)).is_dir():
            found.append(f"--{name}: no such folder {getattr(args, name)}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        found.append(f"--out: {args.out} exists and is not a folder")
    for name in ("height", "width"):
        value = getattr(args, name)
        if value is not None and (value <= 0 or value % 32):
            found.append(f"--{name} must be a positive multiple of 32, got {value}")
    if args.batch_size < 1 or args.num_workers < 0:
        found.append(
            f"--batch_size must be >= 1 and --num_workers >= 0, got {args.batch_size} "
            f"and {args.num_workers}"
        )
    if not (args.alpha > 0 and args.beta > 0):
        found.append(f"--alpha and --beta must be positive, got {args.alpha} and {args.beta}")
    if args.device == "cuda" and not torch.cuda.is_available():
        found.append("--device cuda was requested but torch sees no CUDA device")
    if Path(args.data_path).is_dir() and split_folder(args) is None:
        found.append(
            f"--split {args.split}: no train_files.txt in "
            f"{Path(args.data_path) / 'splits' / args.split} or "
            f"{SPLITS_ROOT / args.split}"
        )
    return found


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_checked(argv, problems)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    img_ext = ".png" if args.png or args.dataset == "synthetic" else ".jpg"
    intrinsics = "manydepth" if args.dataset == "kitti" else "calibration"
    lines = split_folder(args) / "train_files.txt"
    try:  # everything checkable before predicting: exit 2
        teacher = load_networks(args.teacher_folder, device)
        inconsistent = load_networks(args.inconsistent_folder, device)
        check_networks(
            teacher, inconsistent, (f"{args.teacher_folder} ", f"{args.inconsistent_folder} ")
        )
        entries = read_split(lines)
        check_entries(args.data_path, entries, img_ext)
        height = args.height or inconsistent.height
        width = args.width or inconsistent.width
        check_out_dir(
            args.out,
            _settings(
                height,
                width,
                args.alpha,
                args.beta,
                intrinsics,
                args.teacher_folder,
                args.inconsistent_folder,
                args.alignment,
                args.inconsistent_depth,
            ),
        )
    except (FileNotFoundError, ValueError, OSError) as error:
        parser.error(one_line(error))
    print(
        f"-> {len(entries)} frames of {lines} at {height} x {width}: D_c from "
        f"{args.teacher_folder}, D_i from {args.inconsistent_folder}"
    )
    try:
        summary = make_masks(
            teacher,
            inconsistent,
            args.data_path,
            entries,
            args.out,
            height=height,
            width=width,
            alpha=args.alpha,
            beta=args.beta,
            intrinsics=intrinsics,
            img_ext=img_ext,
            batch_size=args.batch_size,
            num_workers=args.num_workers,
            device=device,
            teacher_folder=args.teacher_folder,
            inconsistent_folder=args.inconsistent_folder,
            progress=not args.no_progress,
            alignment=args.alignment,
            inconsistent_depth=args.inconsistent_depth,
        )
    except (FileNotFoundError, ValueError, OSError) as error:
        parser.exit(1, f"{PROG}: error: {one_line(error)}\n")
    print(
        f"-> {summary['computed']} drives made, {summary['skipped']} already done; "
        f"planes: {summary['planes']}; frame -1 missing: {summary['previous_missing']}"
    )
    print(storage_report(summary))
    if "quality" in summary:
        for name, label in (("mi", "M_i"), ("manydepth", "ManyDepth")):
            q = summary["quality"][name]
            print(
                f"   {label:>9} vs motion masks (pooled): precision {q['precision']:.3f} "
                f"recall {q['recall']:.3f} IoU {q['iou']:.3f}"
            )
    print(f"-> Wrote {Path(args.out) / SUMMARY}")
    return summary


if __name__ == "__main__":
    main()
