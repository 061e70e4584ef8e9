"""A run's data: the train and val splits as datasets (every file checked
before the first step), the sampler that resumes mid-epoch, the loader of an
epoch, the val split's motion masks, and the train split's digest."""

from __future__ import annotations

import random
import sys
from pathlib import Path

import numpy as np
import torch

from mfdgeo.data.folder import write_folder_split
from mfdgeo.data.kinds import TRAIN_FILES, VAL_FILES, DatasetKind, kind_of
from mfdgeo.data.kitti import read_split
from mfdgeo.data.loading import (
    build_dataset,
    check_dataset_images,
    check_image_sizes,
    data_motion_masks,
    find_split_folder,
)
from mfdgeo.data.mask_store import open_for_split
from mfdgeo.io import file_sha256

PROGRAM = "python -m mfdgeo.cli.train"


def frame_offsets(config) -> list[int]:
    """The frames a sample loads: the loss's and the cost volume's, latest first."""
    return sorted(set(config.frame_ids) | set(config.matching_ids), reverse=True)


class SkippingSampler(torch.utils.data.DistributedSampler):
    """torch's DistributedSampler (seed + epoch permutation, this rank's
    share) that can start mid-epoch: a resumed run skips the samples it
    had already trained on. One replica when not distributed."""

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int):
        super().__init__(dataset, num_replicas, rank, shuffle=True, seed=seed, drop_last=False)
        self.skip = 0

    def __iter__(self):
        return iter(list(super().__iter__())[self.skip :])

    def __len__(self) -> int:
        return super().__len__() - self.skip


def worker_init_fn(worker_id: int) -> None:
    """One intra-op thread per loader worker, so that workers do not compete
    with the main process's OpenMP kernels for the cores; seeds numpy and
    random from the worker's torch seed (itself from the epoch's generator)."""
    torch.set_num_threads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


class TrainData:
    """The splits of ``config`` for rank ``rank`` of ``world``: ``train``,
    ``val`` (None without ground truth or images), ``val_motion_masks``
    (synthetic and KITTI data with motion masks), ``split_file`` and its
    ``split_sha256``, read once (a resume file records it)."""

    def __init__(self, config, seed: int, rank: int, world: int, true_matching_poses: bool):
        self.config, self.seed, self.rank, self.world = config, seed, rank, world
        self.true_matching_poses = true_matching_poses
        self.val_motion_masks = None
        self._sizes_noted = False
        folder = find_split_folder(config.data_path, config.split)
        if folder is None and config.dataset == DatasetKind.FOLDER:
            folder = write_folder_split(
                config.data_path,
                config.split,
                frame_offsets(config),
                config.frame_stride,
                config.intrinsics_json_path,
                progress=rank == 0,
            )
        self.split_file = folder / TRAIN_FILES
        self.train = self._train(folder)
        self.val = self._val(folder)
        self.split_sha256 = file_sha256(self.split_file)
        self.sampler = SkippingSampler(self.train, world, rank, seed)

    def _dataset(self, lines: Path, is_train: bool, load_depth: bool = False):
        opt = self.config
        masks = None
        if is_train and opt.uses_masks:
            masks = open_for_split(opt.inconsistency_masks, read_split(lines))
        return build_dataset(
            opt.dataset,
            opt.data_path,
            lines,
            opt.height,
            opt.width,
            frames=frame_offsets(opt),
            is_train=is_train,
            load_depth=load_depth,
            png=opt.png,
            seed=self.seed,
            inconsistency_masks=masks,
            load_true_poses=self.true_matching_poses,
            frame_stride=opt.frame_stride,
            intrinsics_json=opt.intrinsics_json_path,
        )

    def _train(self, folder: Path):
        opt = self.config
        train = self._dataset(folder / TRAIN_FILES, is_train=True)
        if self.true_matching_poses:
            for drive in sorted({entry[0] for entry in train.entries}):
                path = Path(opt.data_path) / drive / "poses.txt"
                if not path.is_file():
                    raise FileNotFoundError(
                        f"--matching_poses truth: no true poses {path} (synthetic data from "
                        "mfdgeo.cli.synthetic writes one per drive)"
                    )
        if not opt.no_image_check:
            self._check_images(train, folder / TRAIN_FILES)
        if len(train) < opt.batch_size * self.world:
            raise ValueError(
                f"{folder / TRAIN_FILES}: {len(train)} samples, fewer than one batch "
                f"(--batch_size {opt.batch_size} x {self.world} processes)"
            )
        return train

    def _val(self, folder: Path):
        opt = self.config
        has_gt = kind_of(opt.dataset).has_ground_truth
        val = self._dataset(folder / VAL_FILES, is_train=False, load_depth=has_gt)
        if has_gt and not len(val) and opt.num_val_images and self.rank == 0:
            print(
                f"{PROGRAM}: warning: {folder / VAL_FILES} is empty: the run trains without "
                "validation (no val/ metrics; --num_val_images 0 says so without this warning)",
                file=sys.stderr,
            )
        val = val if has_gt and len(val) else None
        if val is not None and not opt.no_image_check:
            self._check_images(val, folder / VAL_FILES)
        if val is not None and kind_of(opt.dataset).has_motion_masks:
            self.val_motion_masks = data_motion_masks(opt.data_path, val.entries)
        return val

    def _check_images(self, dataset, lines: Path) -> None:
        """Every file of the split before the first step (a missing one
        would otherwise end the run mid-epoch); missing neighbours, which
        load as zeros as in ManyDepth, are counted and named once."""
        progress = self.rank == 0 and len(dataset) > 5000
        missing, first = check_dataset_images(dataset, lines, progress=progress)
        note = check_image_sizes(dataset)
        if note is not None and self.rank == 0 and not self._sizes_noted:
            print(f"{PROGRAM}: note: {note}", file=sys.stderr)
            self._sizes_noted = True  # once, for the train and the val split
        if missing and self.rank == 0:
            print(
                f"{PROGRAM}: warning: {lines}: {missing} neighbour images are missing and load "
                f"as zeros, as in ManyDepth; the first: {first}",
                file=sys.stderr,
            )

    def loader(self, epoch: int, skip_batches: int, pin_memory: bool):
        """The epoch's batches from ``skip_batches`` on (a resumed epoch)."""
        self.sampler.set_epoch(epoch)
        self.sampler.skip = skip_batches * self.config.batch_size
        self.train.set_epoch(epoch)
        return torch.utils.data.DataLoader(
            self.train,
            self.config.batch_size,
            sampler=self.sampler,
            num_workers=self.config.num_workers,
            drop_last=True,
            worker_init_fn=worker_init_fn,
            generator=torch.Generator().manual_seed(self.seed * 1000 + epoch),
            pin_memory=pin_memory,
            persistent_workers=False,
        )

    def unaugmented_train(self):
        """A shallow copy of the train set that does not augment."""
        copy = object.__new__(type(self.train))
        copy.__dict__.update(self.train.__dict__)
        copy.is_train = False
        return copy
