"""Your own footage as a dataset (``--dataset folder``): a root folder with
one sequence per subfolder of frames (any common image format, in natural
order: ``frame_2`` before ``frame_10``) or per video file (.mp4, .mov, .avi,
.mkv, decoded once into ``<root>/frame_cache/``, :mod:`mfdgeo.data.video`),
and the camera's intrinsics in ManyDepth's normalised JSON
(:mod:`mfdgeo.data.intrinsics_json`), found in this order:

    --intrinsics_json_path FILE          for every sequence
    <root>/<sequence>/intrinsics.json    a subfolder of frames
    <root>/<video stem>.intrinsics.json  a video file
    <root>/intrinsics.json               for the rest

The split files are ManyDepth's lines ``sequence frame side`` (side is
``l``: one camera), the frame counted after ``--frame_stride`` (every n-th
frame of a sequence taken, for high frame rates). Missing split files are
written by :func:`write_folder_split`: every frame whose neighbours at the
recipe's offsets exist, in sequence order (no draw: the sampler shuffles),
and an empty val split (no ground truth to score); ``folder_split.json``
beside them records the stride, so that a run with another stride is told
to use another split. Frames of any size are resized to the run's size, the
normalised intrinsics with them.
"""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from mfdgeo.data.intrinsics_json import read_intrinsics
from mfdgeo.data.kinds import TRAIN_FILES, VAL_FILES
from mfdgeo.data.kitti import KITTIRawDataset
from mfdgeo.data.video import VIDEO_SUFFIXES, cached_frames, is_video

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
ROOT_INTRINSICS = "intrinsics.json"
CACHE_FOLDER = "frame_cache"
# Folders of the root that hold no sequence: the split files, the video cache.
NOT_SEQUENCES = ("splits", CACHE_FOLDER)
SPLIT_RECORD = "folder_split.json"
SIDE = "l"


def natural_key(path: Path):
    """``frame_2`` before ``frame_10``: digit runs compare as numbers."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def frame_files(folder: Path) -> list[Path]:
    """A folder's images in natural order."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=natural_key)


def sequence_names(root) -> list[str]:
    """The sequences of ``root``: its subfolders that hold images and its
    video files, sorted; ValueError when there are none, or for a name
    with white space (a split line's fields are separated by it)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--data_path: no such folder '{root}'")
    names = []
    for path in sorted(root.iterdir()):
        if path.name.startswith(".") or path.name in NOT_SEQUENCES:
            continue
        if (path.is_dir() and frame_files(path)) or (path.is_file() and is_video(path)):
            if any(character.isspace() for character in path.name):
                raise ValueError(f"'{path}': a sequence's name may not hold white space "
                                 "(split lines are separated by it): rename it")  # fmt: skip
            names.append(path.name)
    if not names:
        raise ValueError(
            f"'{root}' holds no sequence: give it subfolders of frames "
            f"({', '.join(IMAGE_SUFFIXES)}) or video files ({', '.join(VIDEO_SUFFIXES)})"
        )
    return names


def intrinsics_file(root, name: str, intrinsics_json=None) -> Path:
    """Where the intrinsics of sequence ``name`` are (the module's order);
    ValueError listing the places looked at."""
    root = Path(root)
    if intrinsics_json is not None:
        return Path(intrinsics_json)
    source = root / name
    own = source / ROOT_INTRINSICS if source.is_dir() else root / f"{source.stem}.intrinsics.json"
    for candidate in (own, root / ROOT_INTRINSICS):
        if candidate.is_file():
            return candidate
    raise ValueError(
        f"no intrinsics for the sequence '{source}': write ManyDepth's normalised 3x3 matrix "
        f"[[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]] as JSON into {own} or "
        f"{root / ROOT_INTRINSICS}, or give --intrinsics_json_path"
    )


@dataclass
class Sequence:
    """One sequence: its frames (after the stride) and its normalised 3 x 3
    intrinsics."""

    name: str
    source: Path
    frames: list[Path]
    K: np.ndarray

    def frame_path(self, index: int) -> str:
        """Frame ``index``'s file; a path that does not exist outside the
        sequence (a missing neighbour, loaded as zeros as in ManyDepth)."""
        if 0 <= index < len(self.frames):
            return str(self.frames[index])
        return str(self.source / f"(no frame {index})")


def open_sequence(root, name: str, stride: int = 1, intrinsics_json=None, progress=True):
    """The :class:`Sequence` ``name`` of ``root``: a video's frames come
    from its cache (decoded on first use)."""
    if stride < 1:
        raise ValueError(f"--frame_stride must be >= 1, got {stride}")
    root, source = Path(root), Path(root) / name
    if source.is_dir():
        frames = frame_files(source)[::stride]
    elif source.is_file() and is_video(source):
        frames = cached_frames(source, root / CACHE_FOLDER / name / f"stride_{stride}", stride,
                               progress)  # fmt: skip
    else:
        raise ValueError(f"no sequence '{source}' (a folder of frames or a video file)")
    path = intrinsics_file(root, name, intrinsics_json)
    try:
        K = read_intrinsics(path)
    except ValueError as error:
        raise ValueError(f"the intrinsics of '{source}': {error}") from None
    return Sequence(name, source, frames, K.astype(np.float32))


def usable_frames(count: int, offsets) -> range:
    """The frames of a sequence of ``count`` whose neighbours at every
    offset exist."""
    return range(max(0, -min(offsets)), count - max(0, max(offsets)))


def write_folder_split(root, split: str, offsets, stride: int = 1, intrinsics_json=None,
                       progress: bool = True) -> Path:  # fmt: skip
    """Writes ``<root>/splits/<split>/`` (train_files.txt, an empty
    val_files.txt, folder_split.json) for frames at ``offsets`` (the
    recipe's, 0 among them) and returns the folder; ValueError naming a
    sequence too short for one line."""
    offsets = sorted(set(offsets) | {0})
    lines, counts = [], {}
    for name in sequence_names(root):
        sequence = open_sequence(root, name, stride, intrinsics_json, progress)
        usable = usable_frames(len(sequence.frames), offsets)
        if not len(usable):
            needed = max(offsets) - min(offsets) + 1
            raise ValueError(
                f"the sequence '{sequence.source}' has {len(sequence.frames)} frames"
                + (f" at --frame_stride {stride}" if stride > 1 else "")
                + f", fewer than the {needed} that a line needs (frame offsets {offsets})"
            )
        counts[name] = len(sequence.frames)
        lines += [f"{name} {index} {SIDE}" for index in usable]
    folder = Path(root) / "splits" / split
    folder.mkdir(parents=True, exist_ok=True)
    (folder / TRAIN_FILES).write_text("\n".join(lines) + "\n")
    (folder / VAL_FILES).write_text("")
    record = {"frame_stride": stride, "offsets": offsets, "frames": counts}
    (folder / SPLIT_RECORD).write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote the split {folder} ({len(lines)} lines from {len(counts)} sequences)",
          file=sys.stderr)  # fmt: skip
    return folder


def check_split_stride(folder, stride: int) -> None:
    """ValueError when the split in ``folder`` was written for another
    ``--frame_stride`` (its lines count frames after that stride)."""
    path = Path(folder) / SPLIT_RECORD
    if not path.is_file():
        return
    written = json.loads(path.read_text()).get("frame_stride", 1)
    if written != stride:
        raise ValueError(
            f"--frame_stride {stride}: the split {folder} was written for --frame_stride "
            f"{written} (its frame numbers count every {written}th frame): give another "
            "--split, or delete that folder to write it again"
        )


class FolderDataset(KITTIRawDataset):
    """The frames of a folder split: :class:`KITTIRawDataset`'s items
    (ManyDepth's keys, augmentation, stage 3's masks) with each sequence's
    frames and intrinsics as this module finds them. Every sequence of
    the split is opened (a video decoded into its cache) when the dataset
    is made, before any loader worker starts."""

    INTRINSICS_SOURCES = ("json",)

    def __init__(self, data_path, split, height=192, width=640, frame_idxs=(0, -1, 1), *,
                 frame_stride: int = 1, intrinsics_json=None, progress: bool = True,
                 **options):  # fmt: skip
        super().__init__(data_path, split, height, width, frame_idxs, intrinsics="json",
                         img_ext="", **options)  # fmt: skip
        if isinstance(split, (str, os.PathLike)):
            check_split_stride(Path(split).parent, frame_stride)
        self.sequences = {
            name: open_sequence(data_path, name, frame_stride, intrinsics_json, progress)
            for name in sorted({folder for folder, _, _ in self.entries})
        }
        self._frame_size = {}
        where = f" of {split}" if isinstance(split, (str, os.PathLike)) else ""
        for number, (name, frame, _) in enumerate(self.entries, start=1):
            if not 0 <= frame < len(self.sequences[name].frames):
                raise ValueError(
                    f"line {number}{where}: frame {frame} of '{self.sequences[name].source}', "
                    f"which has {len(self.sequences[name].frames)} frames"
                    + (f" at --frame_stride {frame_stride}" if frame_stride > 1 else "")
                )

    def image_path(self, folder: str, frame: int, side: str) -> str:
        return self.sequences[folder].frame_path(frame)

    def normalized_intrinsics(self, folder: str, side: str) -> np.ndarray:
        return self.sequences[folder].K

    def frame_size(self, folder: str) -> tuple[int, int]:
        """(H, W) of the sequence's first frame."""
        if folder not in self._frame_size:
            self._frame_size[folder] = read_size(self.sequences[folder].frames[0])
        return self._frame_size[folder]

    def check_image_size(self, folder: str, side: str, size, path) -> None:
        """ValueError naming ``path`` when its (H, W) ``size`` is not its
        sequence's first frame's: one camera, one size."""
        first = self.frame_size(folder)
        if tuple(size) != first:
            raise ValueError(
                f"{path} is {size[1]} x {size[0]}, but the first frame of its sequence "
                f"({self.sequences[folder].frames[0]}) is {first[1]} x {first[0]}: "
                "the frames of one sequence must have one size"
            )

    def check_frame_sizes(self) -> None:
        """Before training: every frame of the split's sequences opens (its
        header) and has its sequence's size; ValueError naming the file."""
        for name, sequence in self.sequences.items():
            for path in sequence.frames:
                self.check_image_size(name, SIDE, read_size(path), path)


def read_size(path) -> tuple[int, int]:
    """(H, W) of an image from its header; ValueError naming an unreadable one."""
    try:
        with Image.open(path) as image:
            width, height = image.size
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"cannot read the frame {path}: {error}") from error
    return height, width
