"""Stage 3's stored masks in one place: the packed format (1 bit per pixel,
both cameras of a drive in one ``.npz``), the layout of a mask folder
(:func:`mask_path` and its companions) and the training loader's reader
(:class:`MaskStore`). The paper names mask storage as its limitation."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from mfdgeo.io import write_atomic

SUMMARY = "masks.json"  # a mask folder's sizes and settings
MANYDEPTH_DIR, SEQUENCES_DIR = "manydepth", "sequences"

SIDES = ("l", "r")  # ManyDepth's split files: l = image_02, r = image_03


def _mask_key(key, name: str) -> tuple[str, str, int]:
    """(folder, side, frame) checked and normalised; ValueError naming ``name``."""
    try:
        folder, side, frame = key
        frame = int(frame) if isinstance(frame, np.integer) else frame
        ok = isinstance(folder, str) and side in SIDES and type(frame) is int
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(
            f"{name} must be a (folder: str, side: 'l' | 'r', frame: int) tuple, got {key!r}"
        )
    return folder, side, frame


def save_packed_masks(path, masks, keys) -> None:
    """Writes bool masks to ``path`` (.npz) at 1 bit per pixel: masks
    [N, H, W] (or [N, 1, H, W]), ``keys`` N distinct (folder, side, frame)
    tuples as in ManyDepth's split files (side 'l' or 'r'), so that both
    cameras of a drive share one file. The file holds only numeric and
    unicode arrays (no pickle); it appears under its name only when complete."""
    masks = torch.as_tensor(masks).bool()
    if masks.dim() == 4 and masks.shape[1] == 1:
        masks = masks[:, 0]
    keys = [_mask_key(k, f"save_packed_masks: 'keys'[{i}]") for i, k in enumerate(keys)]
    if masks.dim() != 3 or masks.shape[0] != len(keys):
        raise ValueError(
            f"save_packed_masks: 'masks' must be [N, H, W] with N = len(keys) = "
            f"{len(keys)}, got {list(masks.shape)}"
        )
    if len(set(keys)) != len(keys):
        raise ValueError("save_packed_masks: 'keys' must be distinct, got repeated keys")
    N, H, W = masks.shape
    bits = np.packbits(masks.reshape(N, H * W).cpu().numpy(), axis=1)
    folders, sides, frames = zip(*keys, strict=True) if keys else ((), (), ())
    arrays = {
        "bits": bits,
        "shape": np.array([H, W]),
        "folders": np.array(folders, dtype=str),
        "sides": np.array(sides, dtype=str),
        "frames": np.array(frames, dtype=np.int64),
    }
    write_atomic(path, lambda handle: np.savez_compressed(handle, **arrays))


class PackedMasks:
    """Masks written by :func:`save_packed_masks`: ``masks[folder, side,
    frame]`` is a bool [H, W] tensor, unpacked on access; ``keys()`` lists
    the (folder, side, frame) tuples in file order."""

    def __init__(self, path):
        with np.load(path, allow_pickle=False) as data:
            self._bits = data["bits"]
            self.height, self.width = (int(x) for x in data["shape"])
            keys = zip(data["folders"], data["sides"], data["frames"], strict=True)
            self._index = {(str(f), str(s), int(k)): i for i, (f, s, k) in enumerate(keys)}

    def keys(self) -> list[tuple[str, str, int]]:
        return list(self._index)

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, key) -> bool:
        return _mask_key(key, "PackedMasks: key") in self._index

    def __getitem__(self, key) -> torch.Tensor:
        key = _mask_key(key, "PackedMasks: key")
        if key not in self._index:
            raise KeyError(f"no mask for {key}")
        flat = np.unpackbits(self._bits[self._index[key]], count=self.height * self.width)
        return torch.from_numpy(flat.reshape(self.height, self.width).astype(bool))


# --- a mask folder's layout ------------------------------------------------------


def file_stem(folder: str) -> str:
    """A drive's folder as a file name: ``/`` becomes ``__``."""
    return folder.strip("/").replace("/", "__")


def mask_path(out_dir, folder: str) -> Path:
    """The M_i file of a drive: ``<out_dir>/<folder, "/" -> "__">.npz``
    (KITTI's ``2011_09_26/2011_09_26_drive_0001_sync`` ->
    ``2011_09_26__2011_09_26_drive_0001_sync.npz``); both cameras share it."""
    return Path(out_dir) / f"{file_stem(folder)}.npz"


def manydepth_mask_path(out_dir, folder: str) -> Path:
    """ManyDepth's inconsistency mask of a drive, keys as :func:`mask_path`'s."""
    return Path(out_dir) / MANYDEPTH_DIR / f"{file_stem(folder)}.npz"


def sequence_record_path(out_dir, folder: str) -> Path:
    return Path(out_dir) / SEQUENCES_DIR / f"{file_stem(folder)}.json"


def check_file_stems(folders) -> None:
    """ValueError when two drives would share one mask file."""
    stems = {}
    for folder in sorted(set(folders)):
        other = stems.setdefault(file_stem(folder), folder)
        if other != folder:
            raise ValueError(f"drives {other!r} and {folder!r} would share one mask file")


# --- the reader ------------------------------------------------------------------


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


def open_for_split(out_dir, entries, flag: str = "--inconsistency_masks") -> MaskStore:
    """The :class:`MaskStore` of ``out_dir`` for training on ``entries``
    ((folder, frame, side) split lines); ValueError naming ``flag`` and the
    first frame without a mask."""
    store = MaskStore(out_dir)
    keys = [(folder, side, frame) for folder, frame, side in entries]
    missing = store.missing(keys)
    if missing:
        raise ValueError(
            f"{flag} {out_dir}: no mask for {len(missing)} of {len(keys)} training frames, "
            f"e.g. {missing[0]} (run mfdgeo.cli.make_masks on this split)"
        )
    return store


# --- storage, compared ------------------------------------------------------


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
