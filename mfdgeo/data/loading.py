"""The data of every tool in one place: datasets by kind (with their image
extension and intrinsics), the split folders, the check that a split's images
exist, and the data's own motion masks (``dynamic_mask/image_0X``)."""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, UnidentifiedImageError
from tqdm import tqdm

from mfdgeo.data.choices import plain
from mfdgeo.data.cityscapes import CityscapesEvalDataset, CityscapesTripletDataset
from mfdgeo.data.folder import FolderDataset
from mfdgeo.data.kinds import KIND_TABLE, KINDS, KITTI_KINDS, TRAIN_FILES, DatasetKind
from mfdgeo.data.kitti import (
    SIDE_TO_CAMERA,
    KITTIRawDataset,
    load_dense_depth,
    read_split,
    velodyne_path,
)
from mfdgeo.data.kitti_format import (
    camera_calibration,
    check_velodyne_size,
    frame_name,
    generate_depth_map,
    velo_to_camera,
)

# Relative to the working directory, as ManyDepth runs from its clone.
SPLITS_ROOT = Path("splits")
# KINDS and KITTI_KINDS (mfdgeo.data.kinds' table, imported above): the KITTI-
# layout kinds (KITTI raw and the synthetic data), ManyDepth's preprocessed
# Cityscapes training triplets, and the Cityscapes test set.


def image_format(kind: str, png: bool = False) -> tuple[str, str]:
    """(image extension, KITTIRawDataset's ``intrinsics``) of KITTI-layout
    data: ".png" when ``png`` or synthetic, else KITTI's ".jpg"; ManyDepth's
    fixed intrinsics for KITTI (parity with its numbers), the calibration
    files for the synthetic data."""
    kind = plain(kind)  # a DatasetKind member: its value
    if kind not in KITTI_KINDS:
        raise ValueError(f"image_format: 'kind' must be one of {KITTI_KINDS}, got {kind!r}")
    return KIND_TABLE[kind].image_format(png)


def build_dataset(
    kind: str,
    data_path,
    lines,
    height: int,
    width: int,
    *,
    frames=(0, -1, 1),
    is_train: bool = False,
    load_depth: bool = False,
    png: bool = False,
    seed: int = 0,
    inconsistency_masks=None,
    num_scales: int | None = None,
    load_true_poses: bool = False,
    frame_stride: int = 1,
    intrinsics_json=None,
):
    """The dataset of ``kind`` (one of KINDS) for split ``lines`` (a split
    file or its parsed lines) at ``height`` x ``width``.

    KITTI-layout kinds load ``frames``, with :func:`image_format`'s extension
    and intrinsics, ``load_depth`` (the velodyne ground truth) and stage 3's
    ``inconsistency_masks`` (a :class:`mfdgeo.data.mask_store.MaskStore`)
    and, for the synthetic kind, ``load_true_poses`` (("true_pose", i) from
    each drive's poses.txt, :mod:`mfdgeo.data.true_poses`); the folder kind
    (:class:`mfdgeo.data.folder.FolderDataset`) takes every
    ``frame_stride``-th frame and ``intrinsics_json`` for every sequence;
    Cityscapes' triplets hold frames -1, 0, 1 and its test set 0 and -1.
    ``num_scales`` defaults to the dataset class's own (4, the test set's 1)."""
    kind = plain(kind)  # a DatasetKind member: its value
    if kind not in KINDS:
        raise ValueError(f"build_dataset: 'kind' must be one of {KINDS}, got {kind!r}")
    scales = {} if num_scales is None else {"num_scales": num_scales}
    if kind == DatasetKind.FOLDER:
        if load_depth or load_true_poses:
            raise ValueError("build_dataset: a folder of sequences has no depth nor poses")
        return FolderDataset(
            data_path,
            lines,
            height,
            width,
            frames,
            frame_stride=frame_stride,
            intrinsics_json=intrinsics_json,
            is_train=is_train,
            seed=seed,
            inconsistency_masks=inconsistency_masks,
            **scales,
        )
    if KIND_TABLE[kind].kitti_layout:
        img_ext, intrinsics = image_format(kind, png)
        return KITTIRawDataset(
            data_path,
            lines,
            height,
            width,
            frame_idxs=frames,
            is_train=is_train,
            img_ext=img_ext,
            intrinsics=intrinsics,
            load_depth=load_depth,
            seed=seed,
            inconsistency_masks=inconsistency_masks,
            load_true_poses=load_true_poses,
            **scales,
        )
    if inconsistency_masks is not None:
        raise ValueError(f"build_dataset: kind {kind!r} has no inconsistency-mask loader")
    if load_true_poses:
        raise ValueError(f"build_dataset: kind {kind!r} has no true poses (poses.txt)")
    if KIND_TABLE[kind].triplets:
        return CityscapesTripletDataset(
            data_path, lines, height, width, is_train=is_train, seed=seed, **scales
        )
    return CityscapesEvalDataset(data_path, lines, height, width, **scales)


# --- split folders --------------------------------------------------------------


def split_candidates(data_path, split: str) -> tuple[Path, Path]:
    """Where a split's files may be, in order: ``<data_path>/splits/<split>/``
    (the synthetic generator writes them there), then the repository's
    ``splits/<split>/`` (ManyDepth's place)."""
    return Path(data_path) / "splits" / split, SPLITS_ROOT / split


def find_split_folder(data_path, split: str, file: str = TRAIN_FILES) -> Path | None:
    """The first of :func:`split_candidates` that holds ``file``; None when neither does."""
    return next((f for f in split_candidates(data_path, split) if (f / file).is_file()), None)


# --- the split's files ----------------------------------------------------------


def check_images(data_path, entries, img_ext: str, lines=None) -> None:
    """FileNotFoundError naming the first target image of ``entries``
    ((folder, frame, side) lines) that does not exist, and the split file
    ``lines`` when given: before predicting, not in a loader worker."""
    probe = KITTIRawDataset(data_path, [], 32, 32, img_ext=img_ext)
    for entry in entries:
        path = probe.image_path(*entry)
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"missing image {path}" + ("" if lines is None else f" of {lines}")
            )


def _sample_files(dataset, index: int) -> list[tuple[str, bool]]:
    """(path, required) of every file that item ``index`` of a training
    dataset reads: a KITTI-layout neighbour may be missing (ManyDepth puts
    zeros in its place), the target frame and Cityscapes' files may not."""
    if isinstance(dataset, KITTIRawDataset):
        folder, frame, side = dataset.entries[index]
        files = [(dataset.image_path(folder, frame + i, side), i == 0) for i in dataset.frame_idxs]
        if dataset.load_depth:
            files.append((dataset.velodyne_path(folder, frame), True))
        return files
    if isinstance(dataset, CityscapesTripletDataset):
        city, name = dataset.entries[index]
        stem = os.path.join(dataset.data_path, city, name)
        return [(stem + dataset.img_ext, True), (stem + "_cam.txt", True)]
    raise ValueError(f"check_dataset_images: no file list for {type(dataset).__name__}")


def check_dataset_images(dataset, lines=None, progress: bool = False) -> tuple[int, str | None]:
    """Before training, not mid-epoch in a loader worker: FileNotFoundError
    naming the first file of ``dataset`` (and its split file ``lines``) that
    is missing, ValueError for one of 0 bytes or a calibration file that
    does not parse (kitti_format's checks). One ``os.stat`` a file (about
    1 s for 100,000 files), shared neighbours once. Returns (number of missing neighbour images, the
    first one's path): ManyDepth loads zeros in their place."""
    where = "" if lines is None else f" (of {lines})"
    missing, first = 0, None
    if isinstance(dataset, KITTIRawDataset):  # each drive's calibration, read once
        for drive, side in {(folder.split("/")[0], side) for folder, _, side in dataset.entries}:
            dataset.normalized_intrinsics(drive, side)
            if dataset.load_depth:  # the velodyne ground truth's projection
                camera_calibration(os.path.join(dataset.data_path, drive), SIDE_TO_CAMERA[side])
                velo_to_camera(os.path.join(dataset.data_path, drive))
    present = set()  # a neighbour is another line's target: each file is checked once
    for index in tqdm(range(len(dataset)), desc="checking images", disable=not progress):
        for path, required in _sample_files(dataset, index):
            if path in present:
                continue
            try:
                size = os.stat(path).st_size
            except FileNotFoundError:
                if required:
                    raise FileNotFoundError(f"missing file {path}{where}") from None
                missing += 1
                first = first or path
                continue
            if size == 0:
                raise ValueError(f"empty file (0 bytes) {path}{where}")
            if path.endswith(".bin"):
                check_velodyne_size(path, size)
            present.add(path)
    return missing, first


def check_image_sizes(dataset) -> str | None:
    """Before training: each drive's first target image against its
    calibration's image size (KITTIRawDataset.check_image_size): ValueError
    for another aspect; a note (one for all drives) when images are another
    size of the same aspect, whose normalised intrinsics are scaled to them."""
    resized, seen = [], set()
    if isinstance(dataset, FolderDataset):  # one size a sequence, any size
        dataset.check_frame_sizes()
        return None
    if not isinstance(dataset, KITTIRawDataset) or dataset.intrinsics != "calibration":
        return None
    for folder, frame, side in dataset.entries:
        if (folder, side) in seen:
            continue
        seen.add((folder, side))
        path = dataset.image_path(folder, frame, side)
        try:
            with Image.open(path) as image:
                width, height = image.size
        except (OSError, UnidentifiedImageError) as error:
            raise ValueError(f"cannot read image {path}: {error}") from error
        calibrated = dataset.check_image_size(folder, side, (height, width), path)
        if calibrated is not None:
            resized.append(
                f"{path} is {width} x {height}, calibrated {calibrated[1]} x {calibrated[0]}"
            )
    if not resized:
        return None
    return (
        f"{len(resized)} of {len(seen)} sequences' images are another size than their "
        f"calibration's frame, of the same aspect (the first: {resized[0]}): the normalised "
        "intrinsics are scaled to the images"
    )


def kitti_file(data_path, kind: str, entry) -> str:
    """``<data_path>/<folder>/<kind>/image_0X/<frame>.png`` of a split line
    (folder, frame, side)."""
    folder, frame, side = entry
    camera = f"image_0{SIDE_TO_CAMERA[side]}"
    return os.path.join(data_path, folder, *kind.split("/"), camera, frame_name(frame))


class Lazy(Sequence):
    """``n`` items, item ``i`` loaded by ``load(i)`` on access (ground truth
    too large to hold at once); the last two are cached, so that a mask
    loader may read the ground truth's shape without a second load."""

    def __init__(self, n: int, load):
        self.n, self.load = n, functools.lru_cache(maxsize=2)(load)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int):
        if not 0 <= index < self.n:
            raise IndexError(index)
        return self.load(index)


# --- the data's motion masks ------------------------------------------------------


def motion_mask_paths(data_path, entries, label: str = "motion mask") -> list[str] | None:
    """The ground-truth motion masks (``dynamic_mask/image_0X``, 255 = moving)
    of every entry, or None when the data has none; FileNotFoundError
    ("missing <label> <path>") when only some frames have one."""
    paths = [kitti_file(data_path, "dynamic_mask", entry) for entry in entries]
    present = [os.path.isfile(p) for p in paths]
    if not any(present):
        return None
    if not all(present):
        raise FileNotFoundError(f"missing {label} {paths[present.index(False)]}")
    return paths


def read_mask_png(path) -> np.ndarray:
    """A 0 / 255 mask PNG -> bool [H, W], as the training loader reads it."""
    with Image.open(path) as image:
        return np.asarray(image.convert("L")) > 127


def read_motion_mask(path, height: int, width: int) -> torch.Tensor:
    """:func:`read_mask_png` resized nearest to bool [height, width] (torch's
    rule, as the training loader resizes it)."""
    mask = torch.from_numpy(read_mask_png(path))
    resized = F.interpolate(mask[None, None].float(), size=(height, width), mode="nearest")
    return resized[0, 0] > 0.5


def data_motion_masks(data_path, entries) -> Lazy | None:
    """The data's motion masks of ``entries`` at their own size, bool
    [H, W] each, when it has them (None when it has none)."""
    paths = motion_mask_paths(data_path, entries, "dynamic mask")
    if paths is None:
        return None
    return Lazy(len(paths), lambda i: read_mask_png(paths[i]))


# --- ground truth ----------------------------------------------------------------


def export_ground_truth(
    data_path, split: str, split_dir=None, dense: bool = False, progress: bool = True
) -> str:
    """Writes ``<split_dir>/<split>/gt_depths.npz`` (key "data", one [H, W]
    map per test line, as Monodepth2's export_gt_depth.py) from the velodyne
    points, or from the dense 16-bit PNG ground truth (``dense``); returns its path."""
    split_dir = split_dir or os.path.join(data_path, "splits")
    entries = read_split(os.path.join(split_dir, split, "test_files.txt"))
    depths = []
    for folder, frame, side in tqdm(entries, desc="ground truth", disable=not progress):
        camera = SIDE_TO_CAMERA[side]
        if dense:
            path = os.path.join(
                data_path,
                folder,
                "proj_depth",
                "groundtruth",
                f"image_0{camera}",
                frame_name(frame),
            )
            if not os.path.isfile(path):
                raise FileNotFoundError(f"missing dense ground truth {path}")
            depths.append(load_dense_depth(path))
        else:
            calib_dir = os.path.join(data_path, folder.split("/")[0])
            velo = velodyne_path(data_path, folder, frame)
            if not os.path.isfile(velo):
                raise FileNotFoundError(f"missing velodyne points {velo}")
            depths.append(generate_depth_map(calib_dir, velo, camera).astype(np.float32))
    out = os.path.join(split_dir, split, "gt_depths.npz")
    np.savez_compressed(out, data=np.array(depths))
    return out
