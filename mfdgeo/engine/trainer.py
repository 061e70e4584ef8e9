"""The training of every recipe: data, one step, the freeze schedule, one
optimiser, resume and distributed data parallelism; around the step, the
hooks of :mod:`mfdgeo.engine.hooks` (log, validation, previews, checkpoints,
signals). The run's options arrive as a :class:`~mfdgeo.engine.config.TrainConfig`;
what differs between recipes comes from its :class:`~mfdgeo.engine.recipes.Recipe`.

What a step computes is ManyDepth's (docs/design.md, "The data flow of one
training step"): loss poses from the colour-augmented frames, the cost
volume's poses from a second pose pass without gradients, per-sample matching
augmentation, the teacher's depth for the adaptive depth range, and the
recipe's loss (``mfdgeo.engine.objectives``).
"""

from __future__ import annotations

import contextlib
import copy
import errno
import hashlib
import json
import math
import os
import random
import shutil
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from mfdgeo.data.kitti import read_split
from mfdgeo.data.loading import (
    build_dataset,
    check_dataset_images,
    check_image_sizes,
    data_motion_masks,
    find_split_folder,
)
from mfdgeo.data.mask_store import open_for_split
from mfdgeo.engine import checkpoint, hooks
from mfdgeo.engine.checkpoint import NonFiniteError
from mfdgeo.engine.config import TrainConfig, describe_changes, resume_changes
from mfdgeo.engine.networks import (
    Networks,
    batch_depth,
    broken_chains,
    build_networks,
    disparity_to_depth,
    initialise_encoders,
    iter_depth,
    matching_chain,
    matching_poses,
    truth_in_network_unit,
)
from mfdgeo.engine.objectives import StepOutputs, identity_errors, upsample_nearest
from mfdgeo.engine.options import matching_offsets, one_line
from mfdgeo.engine.recipes import ALWAYS, SCHEDULE
from mfdgeo.engine.run_log import RunLogger, colorize_depth, colorize_mask, read_metrics
from mfdgeo.geometry import AdaptiveDepthRange
from mfdgeo.io import (
    FolderInUseError,
    FolderLock,
    file_sha256,
    remove_stale_temporaries,
    write_text_atomic,
)
from mfdgeo.metrics import evaluate_dataset
from mfdgeo.models import BFLOAT16_WARNING, cpu_has_bfloat16, use_bfloat16

# --models_to_load names -> (network, which half: its body or its decoder)
PARTS = {
    "encoder": ("depth", "body"), "depth": ("depth", "decoder"),
    "pose_encoder": ("pose", "body"), "pose": ("pose", "decoder"),
    "mono_encoder": ("teacher", "body"), "mono_depth": ("teacher", "decoder"),
}  # fmt: skip
MONO_MODELS = ("mono_encoder", "mono_depth", "pose_encoder", "pose")  # ManyDepth's load_mono_model
RANGE_INIT_BATCHES = 4  # batches of a pre-trained teacher's depth that start the depth range
PROGRAM = "python -m mfdgeo.cli.train"
# Exit codes of run_training (argparse's 2 for bad options too; a signal: 128 + its number).
EXIT_FAILED, EXIT_BAD_INPUT = 1, 2
# A file or an option that does not fit (exit 2); any other error is a failed run (exit 1).
BAD_INPUT = (
    ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError,
    FolderInUseError,
)  # fmt: skip
# Paths that cannot be opened as given: a symlink loop, a name too long.
BAD_PATH_ERRNOS = (errno.ELOOP, errno.ENAMETOOLONG)
TRAIN_FILES = "train_files.txt"
# What a run folder's earlier run leaves that a new run would overwrite
# (--overwrite removes them; without it or --resume the folder is refused).
FINISHED_WORK = ("models", checkpoint.RESUME, checkpoint.PREVIOUS_RESUME)
EARLIER_RUN = (
    *FINISHED_WORK, checkpoint.RESUME_CHECKSUMS, checkpoint.RESUME + ".damaged", "metrics.jsonl",
    "error.log", "tensorboard",
)  # fmt: skip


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


def _part_state(net: torch.nn.Module, half: str) -> dict:
    return {
        k: v for k, v in net.state_dict().items() if k.startswith("decoder.") == (half == "decoder")
    }


def _first_pose_frames(part: dict, expected: dict) -> dict:
    """A pose decoder that predicts more frames than ``expected``'s (ManyDepth's
    predicts two, 12 channels, and its loss reads the first only), cut to the
    first ones: a manydepth run folder warm-starts the 6-channel decoder
    training builds."""
    part = dict(part)
    for key in ("decoder.pose2.weight", "decoder.pose2.bias"):
        if key in part and key in expected:
            have, want = part[key].shape, expected[key].shape
            if have[1:] == want[1:] and have[0] > want[0] and have[0] % 6 == 0:
                part[key] = part[key][: want[0]]
    return part


def copy_parts(source: Networks, target: Networks, models, folder) -> list[str]:
    """Copies the ManyDepth-named parts ``models`` of ``source``'s networks
    into ``target``'s; returns the names copied. A part the folder lacks, or
    that does not fit, raises ValueError naming the folder."""
    copied = []
    for name in models:
        net_name, half = PARTS[name]
        src, dst = getattr(source, net_name), getattr(target, net_name)
        if dst is None:
            continue  # e.g. encoder / depth for the teacher recipe
        if src is None:
            raise ValueError(f"{folder}: has no {name}.pth to load")
        part, expected = _part_state(src, half), _part_state(dst, half)
        if name == "pose":
            part = _first_pose_frames(part, expected)
        wrong = sorted(set(part) ^ set(expected)) + [
            k for k in set(part) & set(expected) if part[k].shape != expected[k].shape
        ]
        if wrong:
            raise ValueError(
                f"{folder}: {name}.pth does not fit this run's network (keys or shapes differ: "
                f"{wrong[:5]}{' ...' if len(wrong) > 5 else ''})"
            )
        dst.load_state_dict({**dst.state_dict(), **part})
        copied.append(name)
    return copied


@dataclass
class StepResult:
    """What :meth:`Trainer.compute_loss` computed: the loss, its named terms,
    the masks it used (for the previews), the networks' outputs and whether
    the teacher trained this step."""

    loss: torch.Tensor
    terms: dict
    masks: dict
    outputs: StepOutputs
    teacher_trains: bool


class Trainer:
    """``Trainer(config).train()``: one run of a recipe, resumable, on one
    process or under ``torchrun`` (gloo on CPU, NCCL on CUDA). ``config``: a
    TrainConfig, or parsed options (``mfdgeo.engine.options.parse_options``)."""

    def __init__(self, config, load_data: bool = True, hooks_: list | None = None):
        self.config = opt = TrainConfig.from_options(config)
        self.recipe = opt.spec
        self.rank, self.world = self._init_distributed()
        if opt.threads:
            torch.set_num_threads(opt.threads)
        self.device = torch.device(
            f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if opt.device == "cuda" else "cpu"
        )
        self.seed = 0 if opt.pytorch_random_seed is None else opt.pytorch_random_seed
        torch.manual_seed(self.seed)
        np.random.seed(self.seed)
        random.seed(self.seed)
        self.run_dir = Path(opt.log_dir) / opt.model_name
        self.options = opt.as_dict()
        self.nets = build_networks(opt)
        if not opt.resume:  # a resumed run's state replaces every weight
            initialised = initialise_encoders(self.nets, opt.weights_init, opt.encoder_weights)
            if opt.weights_init == "pretrained" and self.rank == 0:
                for name, source in initialised.items():
                    print(f"{name}: {source}", file=sys.stderr)
        if opt.sync_bn:
            for name, net in self.nets.modules().items():
                setattr(self.nets, name, torch.nn.SyncBatchNorm.convert_sync_batchnorm(net))
        self.nets.to(self.device)
        if opt.precision == "bfloat16" and self.device.type == "cpu" and not cpu_has_bfloat16():
            if self.rank == 0:
                print(f"warning: --precision bfloat16: {BFLOAT16_WARNING}", file=sys.stderr)
        for net in self.nets.modules().values():
            use_bfloat16(net, opt.precision == "bfloat16")
            if opt.channels_last:
                net.to(memory_format=torch.channels_last)
        self.multi_frame = self.recipe.multi_frame
        self.matching_ids = opt.matching_ids
        # --matching_poses truth: the cost volume matches with the synthetic
        # data's poses (an oracle), scaled to the pose net's unit.
        self.true_matching_poses = self.recipe.multi_frame and opt.matching_poses == "truth"
        # The cost volume's pose of frame +-1 is the loss pass's (ManyDepth
        # runs the pose net again on the same frames): False runs it again.
        self.reuse_loss_poses = True
        self._reused_poses = {}
        # Validation and the previews match the previous frame, and the next
        # one with --use_future_frame, as ManyDepth's evaluate_depth.
        self.val_offsets = matching_offsets([-1], opt.use_future_frame)
        self.loss_ids = opt.loss_ids
        self.depth_range = AdaptiveDepthRange(floor=opt.min_depth)
        # The matching augmentation's draws and the automask's noise.
        self.generator = torch.Generator(self.device).manual_seed(self.seed)
        self.params = [p for net in self.nets.modules().values() for p in net.parameters()]
        adam = {"fused": {"fused": True}, "foreach": {"foreach": True}, "loop": {"foreach": False}}
        self.optimizer = torch.optim.Adam(self.params, opt.learning_rate, **adam[opt.adam])
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, opt.scheduler_step_size, 0.1
        )
        self.epoch, self.step, self.batch_in_epoch = 0, 0, 0
        # True from an epoch's last batch (its schedule stepped) until the epoch
        # counter moves: a resume file written then resumes at the epoch's end.
        self.epoch_trained = False
        # True in a resume file written when step `step`'s validation failed: a
        # run resumed from it validates and checkpoints that step again first.
        self.step_hooks_pending = False
        self.pretrained_teacher = False
        self._load_initial_weights()
        self.val_motion_masks = None
        self._sizes_noted = False
        # load_data=False: networks, optimiser and step only (benchmarks/train_step.py).
        self.train_set, self.val_set, self.sampler = None, None, None
        # The train split the run trains on and its SHA-256, read once (None
        # without data): the resume file records it, a resumed run compares it.
        self.split_file, self.split_sha256 = None, None
        if load_data:
            self.train_set, self.val_set = self._datasets()
            self.split_file = find_split_folder(opt.data_path, opt.split) / TRAIN_FILES
            self.split_sha256 = file_sha256(self.split_file)
            self.sampler = SkippingSampler(self.train_set, self.world, self.rank, self.seed)
        self.logger = None  # made when training starts, after a resume has trimmed the log
        self.hooks = hooks.default_hooks() if hooks_ is None else hooks_
        self.preview = None
        self._saved_at = None
        self._saved_file = checkpoint.RESUME  # the resume file of the last good position
        self.last = {}  # the last step's terms
        self.skipped_steps = 0  # --non_finite skip: steps whose update was undone
        self.batches_per_epoch = 0
        self._bar = None

    @property
    def opt(self) -> TrainConfig:
        """The run's configuration under ManyDepth's name for it."""
        return self.config

    # --- set-up ------------------------------------------------------------

    def _init_distributed(self):
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world > 1 and not dist.is_initialized():
            backend = "nccl" if self.opt.device == "cuda" else "gloo"
            if backend == "nccl":
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
            dist.init_process_group(backend)
        if world > 1:
            return dist.get_rank(), dist.get_world_size()
        return 0, 1

    def _load_initial_weights(self) -> None:
        opt = self.opt
        if opt.mono_weights_folder:
            loaded = checkpoint.load_networks(opt.mono_weights_folder)
            copy_parts(loaded, self.nets, MONO_MODELS, opt.mono_weights_folder)
            self.pretrained_teacher = True
        if opt.load_weights_folder:
            loaded = checkpoint.load_networks(opt.load_weights_folder)
            requested = opt.models_to_load or self._parts_held(loaded)
            copied = copy_parts(loaded, self.nets, requested, opt.load_weights_folder)
            if self.rank == 0:
                lacking = [name for name in requested if name not in copied]
                note = (
                    f"; not {' '.join(lacking)}: --recipe {opt.recipe} has no such network"
                    if lacking
                    else ""
                )
                print(
                    f"--load_weights_folder: loaded {' '.join(copied) or 'nothing'} from "
                    f"{opt.load_weights_folder}{note}",
                    file=sys.stderr,
                )
            if any(PARTS[name][0] == "teacher" for name in copied):
                self.pretrained_teacher = True
            if loaded.depth is not None and self.nets.depth is not None:
                self.depth_range.min_depth_bin = loaded.min_depth_bin
                self.depth_range.max_depth_bin = loaded.max_depth_bin
        self.nets.to(self.device)

    def _parts_held(self, loaded: Networks) -> list[str]:
        """The default --models_to_load: every part ``loaded`` holds that this
        recipe trains, less the teacher's when --mono_weights_folder gave it."""
        return [
            name
            for name, (net, _) in PARTS.items()
            if getattr(loaded, net) is not None
            and getattr(self.nets, net) is not None
            and not (net == "teacher" and self.opt.mono_weights_folder)
        ]

    def _dataset(self, lines: str, is_train: bool, load_depth: bool = False):
        opt = self.opt
        masks = None
        if is_train and opt.uses_masks:
            masks = open_for_split(opt.inconsistency_masks, read_split(lines))
        frames = sorted(set(opt.frame_ids) | set(self.matching_ids), reverse=True)
        return build_dataset(
            opt.dataset,
            opt.data_path,
            lines,
            opt.height,
            opt.width,
            frames=frames,
            is_train=is_train,
            load_depth=load_depth,
            png=opt.png,
            seed=self.seed,
            inconsistency_masks=masks,
            load_true_poses=self.true_matching_poses,
        )

    def _datasets(self):
        folder = find_split_folder(self.opt.data_path, self.opt.split)
        train = self._dataset(folder / TRAIN_FILES, is_train=True)
        if self.true_matching_poses:
            for drive in sorted({entry[0] for entry in train.entries}):
                path = Path(self.opt.data_path) / drive / "poses.txt"
                if not path.is_file():
                    raise FileNotFoundError(
                        f"--matching_poses truth: no true poses {path} (synthetic data from "
                        "mfdgeo.cli.synthetic writes one per drive)"
                    )
        if not self.opt.no_image_check:
            self._check_images(train, folder / TRAIN_FILES)
        if len(train) < self.opt.batch_size * self.world:
            raise ValueError(
                f"{folder / TRAIN_FILES}: {len(train)} samples, fewer than one batch "
                f"(--batch_size {self.opt.batch_size} x {self.world} processes)"
            )
        has_gt = self.opt.dataset != "cityscapes_preprocessed"
        val = self._dataset(folder / "val_files.txt", is_train=False, load_depth=has_gt)
        if has_gt and not len(val) and self.opt.num_val_images and self.rank == 0:
            print(
                f"{PROGRAM}: warning: {folder / 'val_files.txt'} is empty: the run trains without "
                "validation (no val/ metrics; --num_val_images 0 says so without this warning)",
                file=sys.stderr,
            )
        val = val if has_gt and len(val) else None
        if val is not None and not self.opt.no_image_check:
            self._check_images(val, folder / "val_files.txt")
        if val is not None and self.opt.dataset in ("kitti", "synthetic"):
            self.val_motion_masks = data_motion_masks(self.opt.data_path, val.entries)
        return train, val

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

    def loader(self, epoch: int, skip_batches: int = 0):
        self.sampler.set_epoch(epoch)
        self.sampler.skip = skip_batches * self.opt.batch_size
        self.train_set.set_epoch(epoch)
        return torch.utils.data.DataLoader(
            self.train_set,
            self.opt.batch_size,
            sampler=self.sampler,
            num_workers=self.opt.num_workers,
            drop_last=True,
            worker_init_fn=worker_init_fn,
            generator=torch.Generator().manual_seed(self.seed * 1000 + epoch),
            pin_memory=self.device.type == "cuda",
            persistent_workers=False,
        )

    # --- the freeze schedule -------------------------------------------------

    def schedule_active(self) -> bool:
        """The freeze schedule lets teacher and pose train (ManyDepth's
        ``train_teacher_and_pose``): until --freeze_teacher_epoch /
        --freeze_teacher_step, and again from --unfreeze_teacher_epoch."""
        opt = self.opt
        if opt.unfreeze_teacher_epoch is not None and self.epoch >= opt.unfreeze_teacher_epoch:
            return True
        frozen_by_epoch = 0 <= opt.freeze_teacher_epoch <= self.epoch
        frozen_by_step = 0 <= opt.freeze_teacher_step <= self.step
        return not (frozen_by_epoch or frozen_by_step)

    def apply_schedule(self) -> tuple[bool, bool]:
        """Sets requires_grad and the BatchNorm mode of teacher and pose net
        (the optimiser is never rebuilt, so the LR schedule goes on);
        returns (teacher_trains, pose_trains)."""
        active = self.schedule_active()

        def trains(policy: str) -> bool:
            return policy == ALWAYS or (policy == SCHEDULE and active)

        teacher_trains, pose_trains = trains(self.recipe.teacher), trains(self.recipe.pose)
        for net, trains in ((self.nets.teacher, teacher_trains), (self.nets.pose, pose_trains)):
            net.train(trains)
            net.requires_grad_(trains)
        if self.nets.depth is not None:
            self.nets.depth.train()
        # The bins follow the teacher: fixed while it is frozen.
        if teacher_trains:
            self.depth_range.unfreeze()
        else:
            self.depth_range.freeze()
        return teacher_trains, pose_trains

    # --- one step -------------------------------------------------------------

    def _to_device(self, batch: dict) -> dict:
        return {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}

    def forward(self, batch: dict, teacher_trains: bool, pose_trains: bool) -> StepOutputs:
        opt = self.opt
        color_aug = {
            f: batch[("color_aug", f, 0)] for f in set(self.loss_ids) | set(self.matching_ids) | {0}
        }
        K = batch[("K", 0)]
        reusable = set(self.loss_ids) & set(self.matching_ids) if self.reuse_loss_poses else set()
        self._reused_poses = {}
        with torch.set_grad_enabled(pose_trains):
            poses = {}
            for f in self.loss_ids:
                recorder = _BatchNormUpdates(self.nets.pose) if f in reusable else None
                poses[f] = self.nets.pose(color_aug[0], color_aug[f], f)
                if recorder is not None and recorder.replayable:
                    key = (id(color_aug[0]), id(color_aug[f]), f)
                    self._reused_poses[key] = (poses[f].detach(), recorder.finish())
        with torch.set_grad_enabled(teacher_trains):
            teacher = self.nets.teacher(color_aug[0])
        size = (opt.height, opt.width)
        teacher_disps = {s: teacher[("disp", s)] for s in opt.scales if ("disp", s) in teacher}
        out = StepOutputs(
            target=batch[("color", 0, 0)],
            colors={s: batch[("color", 0, s)] for s in opt.scales},
            sources={f: batch[("color", f, 0)] for f in self.loss_ids},
            poses=poses,
            K=K,
            teacher_disps=teacher_disps,
            teacher_depths={
                s: disparity_to_depth(d, size, opt.min_depth, opt.max_depth)
                for s, d in teacher_disps.items()
            },
            identity=None,
            teacher_trains=teacher_trains,
            pose_trains=pose_trains,
            inconsistency_mask=batch.get("inconsistency_mask"),
            **vars(opt.loss),
        )
        if not opt.disable_automasking:
            out.identity = identity_errors(
                out.target, out.sources, self.generator, no_ssim=self.opt.loss.no_ssim
            )
        if self.multi_frame:
            self._multi_frame(batch, color_aug, out)
        return out

    def _multi_frame(self, batch: dict, color_aug: dict, out: StepOutputs) -> None:
        opt = self.opt
        B = out.target.shape[0]
        with torch.no_grad():  # the cost volume's poses: a second pass, no gradients
            pose = _ReusingPoseNet(self.nets.pose, self._reused_poses)
            T = matching_poses(pose, color_aug, self.matching_ids)
            if self.true_matching_poses:
                truth = torch.stack([batch[("true_pose", f)] for f in self.matching_ids], dim=1)
                T = truth_in_network_unit(truth.to(T), T)
        # A missing neighbour (zeros from the loader) gets a zero pose: no
        # match; so does a pose composed through one.
        chain = matching_chain(self.matching_ids)
        broken = broken_chains({f: batch[("missing", f)] for f in chain}, self.matching_ids)
        T = T * (~broken).to(T.dtype)[..., None, None]
        lookups = torch.stack([color_aug[f] for f in self.matching_ids], dim=1)
        augmented = torch.zeros(B, dtype=torch.bool, device=self.device)
        if not opt.no_matching_augmentation:
            lookups, T, augmented = matching_augmentation(lookups, T, out.target, self.generator)
        outputs = self.nets.depth(
            color_aug[0],
            lookups,
            out.K[:, :3, :3],
            T,
            self.depth_range.min_depth_bin,
            self.depth_range.max_depth_bin,
        )
        size = (opt.height, opt.width)
        out.disps = {s: outputs[("disp", s)] for s in opt.scales}
        out.depths = {
            s: disparity_to_depth(d, size, opt.min_depth, opt.max_depth)
            for s, d in out.disps.items()
        }
        out.augmented = augmented
        out.lowest_cost = upsample_nearest(outputs["lowest_cost"], size)
        out.confidence = upsample_nearest(outputs["confidence"], size)

    def _average_across_ranks(self) -> None:
        """Data parallelism: gradients of the trainable parameters, and the
        BatchNorm statistics, averaged over ranks, so that every rank keeps the
        same weights. (DDP's wrapper cannot follow the freeze schedule: it fixes
        the set of trainable parameters when it is built.)"""
        if self.world == 1:
            return
        trainable = [p for p in self.params if p.requires_grad]
        for p in trainable:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        buffers = [
            b
            for net in self.nets.modules().values()
            for b in net.buffers()
            if b.is_floating_point()
        ]
        tensors = [p.grad for p in trainable] + buffers
        if not tensors:
            return
        flat = torch.cat([t.reshape(-1) for t in tensors])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for t in tensors:
            t.copy_(flat[offset : offset + t.numel()].view_as(t))
            offset += t.numel()

    def compute_loss(self, batch: dict) -> StepResult:
        """The step's forward and the recipe's loss."""
        batch = self._to_device(batch)
        teacher_trains, pose_trains = self.apply_schedule()
        # A (disabled) autocast region around the whole forward keeps autocast's
        # cache of bfloat16 weights across the networks' own regions: one cast
        # per network per step, not one per call (the pose net runs 3 times).
        with torch.autocast(self.device.type, enabled=False):
            out = self.forward(batch, teacher_trains, pose_trains)
        loss, terms, masks = self.recipe.objective_fn()(out)
        return StepResult(loss, terms, masks, out, teacher_trains)

    def backward(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._average_across_ranks()

    def optimizer_step(self, out: StepOutputs, teacher_trains: bool) -> None:
        self.optimizer.step()
        if teacher_trains:  # after the step, as ManyDepth: this step used the old range
            self.depth_range.update(out.teacher_depths[0])

    def train_step(self, batch: dict) -> dict:
        """One update, unless the loss or the update is not finite: then the
        run stops (NonFiniteError) before anything is saved, or, with
        --non_finite skip, the step leaves the networks, the optimiser and the
        depth range as they were and is counted in ``skipped_steps``."""
        # Taken before the forward pass: it changes the BatchNorm layers'
        # running statistics, which a skipped step must not keep either.
        snapshot = self._snapshot() if self.opt.non_finite == "skip" else None
        try:
            result = self.compute_loss(batch)
        except ValueError:
            # A non-finite pose reaches the ops' input checks first.
            bad = self.first_non_finite()
            if bad is None:
                raise
            return self._non_finite(f"{bad} is not finite", {"loss": float("nan")}, snapshot)
        loss = float(result.loss.detach())
        terms = {"loss": loss, **{k: float(v) for k, v in result.terms.items()}}
        if not self._all_ranks(math.isfinite(loss)):
            return self._non_finite(f"the loss is {loss}", terms, snapshot)
        self.backward(result.loss)
        self.optimizer_step(result.outputs, result.teacher_trains)
        # Checked after every update only when it can be undone (0.45 s a step
        # for the final recipe's 38 M parameters at 192 x 64, 1 thread); without
        # --non_finite skip, the next step's loss and inputs and every save catch it.
        if snapshot is not None and not self._all_ranks(self._finite()):
            bad = self.first_non_finite()
            return self._non_finite(f"{bad} is not finite after the update", terms, snapshot)
        self.preview = (result.outputs, result.masks)
        if self.opt.non_finite == "skip":
            terms["skipped_steps"] = self.skipped_steps
        return terms

    # --- non-finite values --------------------------------------------------------

    def _all_ranks(self, ok: bool) -> bool:
        """``ok`` on every rank (one rank's NaN must not leave the others
        waiting in the gradients' all-reduce)."""
        if self.world == 1:
            return ok
        flag = torch.tensor([1.0 if ok else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        return bool(flag.item())

    def _state_tensors(self) -> list:
        tensors = [t for net in self.nets.modules().values() for t in net.state_dict().values()]
        tensors += [v for state in self.optimizer.state.values() for v in state.values()]
        return [t for t in tensors if torch.is_tensor(t) and t.is_floating_point() and t.numel()]

    def _finite(self) -> bool:
        """Every parameter, buffer and optimiser state finite: one max-abs norm
        per tensor (NaN and inf survive it), one synchronisation."""
        tensors = self._state_tensors()
        if not tensors:
            return True
        norms = torch._foreach_norm(tensors, float("inf"))
        bounds = (self.depth_range.min_depth_bin, self.depth_range.max_depth_bin)
        return bool(torch.stack(norms).isfinite().all()) and all(map(math.isfinite, bounds))

    def first_non_finite(self) -> str | None:
        """The first parameter, buffer, optimiser state or depth-range bound
        that is not finite, by name; None when all are."""
        names = {}
        for net_name, net in self.nets.modules().items():
            for name, tensor in [*net.named_parameters(), *net.named_buffers()]:
                names[id(tensor)] = f"{net_name}.{name}"
                if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                    return f"parameter {net_name}.{name}"
        for param, state in self.optimizer.state.items():
            for key, value in state.items():
                if torch.is_tensor(value) and value.is_floating_point():
                    if not bool(torch.isfinite(value).all()):
                        return f"Adam's {key} of {names.get(id(param), 'a parameter')}"
        bounds = (self.depth_range.min_depth_bin, self.depth_range.max_depth_bin)
        if not all(math.isfinite(b) for b in bounds):
            return f"the depth range {bounds}"
        return None

    def require_finite(self) -> None:
        """NonFiniteError naming the step and the first non-finite tensor: a
        save never writes a broken model over a good one."""
        bad = self.first_non_finite()
        if bad is not None:
            raise NonFiniteError(
                f"step {self.step}: {bad} is not finite; nothing saved, the last good "
                f"checkpoint stays ({self._last_good()})"
            )

    def _last_good(self) -> str:
        if self._saved_at is None:
            return "none yet"
        return f"{self.run_dir / self._saved_file}, step {self._saved_at[1]}"

    def _non_finite(self, what: str, terms: dict, snapshot: dict | None = None) -> dict:
        if snapshot is not None:
            self._restore(snapshot)
        if self.opt.non_finite != "skip":
            raise NonFiniteError(
                f"step {self.step + 1}: {what}; nothing saved, the last good checkpoint "
                f"stays ({self._last_good()}); --non_finite skip goes on without the step"
            )
        self.skipped_steps += 1
        self.optimizer.zero_grad(set_to_none=True)
        return {**terms, "skipped_steps": self.skipped_steps}

    def _snapshot(self) -> dict:
        return {
            "models": {
                n: copy.deepcopy(net.state_dict()) for n, net in self.nets.modules().items()
            },
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "depth_range": self.depth_range.state_dict(),
        }

    def _restore(self, snapshot: dict) -> None:
        for name, net in self.nets.modules().items():
            net.load_state_dict(snapshot["models"][name])
        self.optimizer.load_state_dict(snapshot["optimizer"])
        self.depth_range.load_state_dict(snapshot["depth_range"])

    # --- checkpoints and resume ----------------------------------------------

    def save_weights(self, name: str) -> None:
        """ManyDepth's layout under models/: ``weights_{epoch}`` at the end of
        an epoch (or at --max_steps), ``weights_step_{step}`` every
        --checkpoint_steps."""
        self.require_finite()
        if self.rank:
            return
        self.nets.min_depth_bin = self.depth_range.min_depth_bin
        self.nets.max_depth_bin = self.depth_range.max_depth_bin
        models = self.run_dir / "models"
        optimizer = self.optimizer if self.opt.save_optimizer else None
        checkpoint.save_weights(models / name, self.nets, self.options, optimizer)
        keep = self.opt.keep_step_checkpoints
        if keep is not None and name.startswith(checkpoint.STEP_PREFIX):
            folders = checkpoint.numbered_folders(models, checkpoint.STEP_PREFIX)
            for step in sorted(folders)[:-keep]:
                shutil.rmtree(folders[step], ignore_errors=True)

    def resume_state(self) -> dict:
        return {
            "models": {name: net.state_dict() for name, net in self.nets.modules().items()},
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "batch_in_epoch": self.batch_in_epoch,
            "depth_range": self.depth_range.state_dict(),
            "rng": checkpoint.capture_rng(self.generator, self.seed),
            "skipped_steps": self.skipped_steps,
            "epoch_trained": self.epoch_trained,
            "step_hooks_pending": self.step_hooks_pending,
            "split_sha256": self.split_sha256,
            "options": {k: v for k, v in self.options.items() if _plain(v)},
        }

    def save_resume(self) -> None:
        # Once per position: a second save would make resume.prev.pt a copy of resume.pt.
        position = (self.epoch, self.step, self.epoch_trained, self.step_hooks_pending)
        self.require_finite()
        if self.rank == 0 and position != self._saved_at:
            checkpoint.save_resume(self.run_dir, self.resume_state())
            self._saved_file = checkpoint.RESUME
        self._saved_at = position

    def load_resume(self) -> None:
        state = checkpoint.load_resume(self.run_dir)
        self._compare_split(state.get("split_sha256"))
        self._compare_options(state.get("options", {}))
        if state["loaded_from"] != checkpoint.RESUME and self.rank == 0:
            damaged = checkpoint.set_aside_damaged(self.run_dir)
            note = f"; the damaged file is now {damaged}" if damaged else ""
            print(
                f"resume: from {self.run_dir / state['loaded_from']} (step {state['step']}), the "
                f"previous resume file{note}",
                file=sys.stderr,
            )
        self._saved_file = state["loaded_from"]
        for name, net in self.nets.modules().items():
            net.load_state_dict(state["models"][name])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self._apply_learning_rate()
        self.epoch, self.step = state["epoch"], state["step"]
        self.batch_in_epoch = state["batch_in_epoch"]
        self.epoch_trained = state.get("epoch_trained", False)
        self.step_hooks_pending = state.get("step_hooks_pending", False)
        self._saved_at = (self.epoch, self.step, self.epoch_trained, self.step_hooks_pending)
        self.skipped_steps = state.get("skipped_steps", 0)
        self.depth_range.load_state_dict(state["depth_range"])
        # Lines a killed run logged after its resume file are logged again now,
        # and so is the validation of an epoch that resumes at its end.
        metrics = self.run_dir / "metrics.jsonl"
        if self.rank == 0 and metrics.is_file():
            kept = [line for line in read_metrics(metrics) if self._logged_before(line)]
            write_text_atomic(metrics, "".join(json.dumps(line) + "\n" for line in kept))
        checkpoint.restore_rng(state["rng"], self.generator)

    def _compare_split(self, saved: str | None) -> None:
        """A resumed run trains on the split it began with: the order of the
        samples, and which were trained on, are functions of its lines."""
        current = self.split_sha256
        if saved is None or current is None or saved == current:
            return  # a resume file of before the digest, or no data
        raise ValueError(
            f"--resume: {self.split_file} changed since the run began (SHA-256 {saved[:12]}... "
            f"then, {current[:12]}... now): restore it, or train on it as a new run (a new "
            "--model_name)"
        )

    def _logged_before(self, line: dict) -> bool:
        step = line.get("step", 0)
        if self.epoch_trained and step == self.step:
            return not any(key.startswith("val/") for key in line)
        return step <= self.step

    def _compare_options(self, saved: dict) -> None:
        """A resume file continues the run it was written by: options that
        cannot change raise one ValueError naming them all; those that may
        (config.RESUMABLE) are applied, and said so."""
        fixed, applied = resume_changes(saved, self.config)
        if fixed:
            raise ValueError(
                f"--resume: {self.run_dir / checkpoint.RESUME} continues a run with other "
                f"options, which cannot change: {describe_changes(fixed)} (give the run's "
                "values, or a new --model_name for a new run)"
            )
        applied.pop("resume", None)
        if applied and self.rank == 0:
            print(f"resume: applying {describe_changes(applied)}", file=sys.stderr)

    def _apply_learning_rate(self) -> None:
        """A changed --learning_rate or --scheduler_step_size (the loaded
        schedule holds the run's own): the rate StepLR would have reached by
        the epoch it resumes at, multiplied as StepLR multiplies. Unchanged
        options leave the loaded rate alone, to the last bit."""
        scheduler, opt = self.scheduler, self.opt
        if (scheduler.base_lrs[0], scheduler.step_size) == (
            opt.learning_rate,
            opt.scheduler_step_size,
        ):
            return
        scheduler.step_size = opt.scheduler_step_size
        scheduler.base_lrs = [opt.learning_rate] * len(self.optimizer.param_groups)
        rate = opt.learning_rate
        for _ in range(scheduler.last_epoch // scheduler.step_size):
            rate *= scheduler.gamma
        for group in self.optimizer.param_groups:
            group["initial_lr"], group["lr"] = opt.learning_rate, rate
        scheduler._last_lr = [rate] * len(self.optimizer.param_groups)

    # --- the depth range of a pre-trained teacher ------------------------------

    @torch.no_grad()
    def init_depth_range(self) -> None:
        """Starts the bins from a pre-trained teacher's own depth on the first
        training images (un-augmented, eval mode) instead of ManyDepth's 0.1-10,
        which is far off for a trained teacher (manydepth #25)."""
        was_training = self.nets.teacher.training
        self.nets.teacher.eval()
        n = min(len(self.train_set), RANGE_INIT_BATCHES * self.opt.batch_size)
        images = torch.utils.data.Subset(
            _unaugmented(self.train_set), range(self.rank, n, self.world)
        )
        loader = torch.utils.data.DataLoader(images, batch_size=1)
        depths = [
            out["depth"] for _, out in iter_depth(self.nets, loader, "teacher", device=self.device)
        ]
        start = AdaptiveDepthRange(floor=self.opt.min_depth, momentum=0.0)
        start.update(torch.cat(depths) if depths else torch.empty(0, 1))
        self.depth_range.min_depth_bin, self.depth_range.max_depth_bin = (
            start.min_depth_bin,
            start.max_depth_bin,
        )
        self.nets.teacher.train(was_training)

    # --- validation and previews -----------------------------------------------

    @contextlib.contextmanager
    def _evaluating(self):
        """The networks in eval mode with the run's current bins, as in
        validation and the previews; their modes restored afterwards."""
        modes = {name: net.training for name, net in self.nets.modules().items()}
        self.nets.eval()
        self.nets.min_depth_bin = self.depth_range.min_depth_bin
        self.nets.max_depth_bin = self.depth_range.max_depth_bin
        try:
            yield
        finally:
            for name, net in self.nets.modules().items():
                net.train(modes[name])

    @torch.no_grad()
    def validate(self) -> dict:
        """Eigen metrics (median scaling) of the run's main network on the first
        --num_val_images of the val split; the test split is never used here."""
        if self.val_set is None or self.opt.num_val_images == 0 or self.rank:
            return {}
        gts, preds = [], []
        images = torch.utils.data.Subset(
            self.val_set, range(min(len(self.val_set), self.opt.num_val_images))
        )
        # One image a batch: the metrics stay those of the unbatched networks.
        loader = torch.utils.data.DataLoader(images, batch_size=1)
        mode = "multi_frame" if self.multi_frame else "teacher"
        with self._evaluating():
            batches = iter_depth(
                self.nets, loader, mode, device=self.device, offsets=self.val_offsets
            )
            for batch, out in batches:
                gts.append(batch["depth_gt"][0, 0].numpy())
                preds.append(out["depth"][0, 0].cpu().numpy())
        crop = "eigen" if self.opt.dataset == "kitti" else None
        masks = self.val_motion_masks
        if masks is not None:  # the synthetic data's motion: static and dynamic regions too
            masks = [masks[i] for i in range(len(gts))]
        if not any((gt > 0).any() for gt in gts):
            return {}  # e.g. a val split without ground truth
        metrics = evaluate_dataset(gts, preds, masks, crop=crop, max_depth=80.0)
        return {f"val/{k}": v for k, v in metrics.items() if isinstance(v, float)}

    # The preview's frame: the first val frame, un-augmented (the val set never
    # augments), read without any random draw, so the data order and every
    # generator stay as they were (bitwise resume).
    PREVIEW_INDEX = 0

    def preview_batch(self) -> dict | None:
        """The preview's frame as a batch of one: val frame PREVIEW_INDEX (the
        same every epoch); None without a val split."""
        if self.val_set is None or len(self.val_set) == 0:
            return None
        return torch.utils.data.default_collate([self.val_set[self.PREVIEW_INDEX]])

    @torch.no_grad()
    def _preview_outputs(self, batch: dict) -> tuple[dict, dict]:
        """(depths, masks) of the preview's val frame, the networks in eval mode
        as in validation (their modes are restored)."""
        with self._evaluating():
            teacher = batch_depth(self.nets, batch, "teacher", device=self.device)
            depths = {"teacher": teacher["depth"][0, 0].cpu()}
            masks = {}
            if self.multi_frame:
                multi = batch_depth(
                    self.nets, batch, "multi_frame", device=self.device, offsets=self.val_offsets
                )
                depths = {
                    "depth": multi["depth"][0, 0].cpu(),
                    **depths,
                    "lowest cost": multi["lowest_cost"][0, 0].cpu(),
                }
                masks["confident"] = multi["confidence"][0, 0].cpu().float() > 0.5
        if self.val_motion_masks is not None:
            masks["motion (truth)"] = torch.as_tensor(
                np.asarray(self.val_motion_masks[self.PREVIEW_INDEX])
            )
        return depths, masks

    def write_preview(self) -> None:
        """The epoch's panel: the fixed val frame (:meth:`preview_batch`); the
        last training sample only for a run without a val split."""
        if self.rank:
            return
        batch = self.preview_batch()
        if batch is not None:
            image = batch[("color", 0, 0)][0]
            depths, shown = self._preview_outputs(batch)
        elif self.preview is not None:
            out, masks = self.preview
            image = out.target[0].cpu()
            depths = {"teacher": out.teacher_depths[0][0, 0].detach()}
            if out.depths:
                depths = {
                    "depth": out.depths[0][0, 0].detach(),
                    **depths,
                    "lowest cost": out.lowest_cost[0, 0],
                }
            shown = {name: m[0, 0] for name, m in masks.items()}
        else:
            return
        self.logger.write_preview(self.epoch, image, depths, shown)
        images = {"preview/input": image}
        images.update({f"preview/depth/{k}": colorize_depth(v.cpu()) for k, v in depths.items()})
        images.update({f"preview/mask/{k}": colorize_mask(v.cpu()) for k, v in shown.items()})
        self.logger.log_images(self.step, images)

    # --- the loop ---------------------------------------------------------------

    def reached_max_steps(self) -> bool:
        return self.opt.max_steps is not None and self.step >= self.opt.max_steps

    def close_progress(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _call(self, event: str) -> None:
        for hook in self.hooks:
            getattr(hook, event)(self)

    def train(self) -> dict:
        """Runs to --num_epochs (or --max_steps), holding the run folder's lock
        (rank 0: under torchrun the ranks share one folder); returns the last
        log line."""
        lock = FolderLock(self.run_dir, "run folder")
        with lock if self.rank == 0 else contextlib.nullcontext():
            self._claim_run_folder()
            return self._train()

    def _claim_run_folder(self) -> None:
        """Refuses a folder that holds an earlier run's weights or resume file,
        unless --resume continues it or --overwrite removes it (said aloud)."""
        if self.opt.resume or self.rank:
            return
        found = [name for name in FINISHED_WORK if (self.run_dir / name).exists()]
        if not found:
            return
        if not self.opt.overwrite:
            raise ValueError(
                f"--model_name {self.opt.model_name}: {self.run_dir} already holds a run "
                f"({', '.join(found)}); --resume continues it, --overwrite replaces it, or give "
                "another --model_name"
            )
        for name in EARLIER_RUN:
            path = self.run_dir / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
        print(
            f"overwrite: removed the earlier run's {', '.join(found)} from {self.run_dir}",
            file=sys.stderr,
        )

    def _train(self) -> dict:
        opt = self.opt
        if opt.resume:
            self.load_resume()
        elif self.pretrained_teacher and self.multi_frame:
            self.init_depth_range()
        self.logger = RunLogger(self.run_dir, enabled=self.rank == 0)
        if self.rank == 0:
            remove_stale_temporaries(self.run_dir)
            text = json.dumps(self.options, indent=2, default=str)
            write_text_atomic(self.run_dir / "opt.json", text)
        signals = [h for h in self.hooks if isinstance(h, hooks.SignalHook)]
        for hook in signals:
            hook.install()
        try:
            self._loop()
        finally:
            for hook in signals:
                hook.uninstall()
            self.close_progress()
            self.logger.close()
        if self.world > 1:
            self._write_rank_digest()
        return self.last

    def _loop(self) -> None:
        """Steps and the hooks' events (module mfdgeo.engine.hooks)."""
        opt = self.opt
        if self.step_hooks_pending:  # resumed where a step's validation failed
            self.step_hooks_pending = False
            self._call("resume_step")
        while self.epoch < opt.num_epochs:
            if self.reached_max_steps():  # resumed at --max_steps
                break
            if not self.epoch_trained:
                if self._train_epoch():
                    self._call("end_train")
                    return
                self.scheduler.step()
                self.epoch_trained = True
                self.save_resume()  # before validation: a failing one loses nothing
            self._call("end_epoch")
            self.epoch += 1
            self.batch_in_epoch = 0
            self.epoch_trained = False
            self._call("new_epoch")
        self._call("end_train")

    def _train_epoch(self) -> bool:
        """The epoch's remaining batches; True when the run stops at --max_steps."""
        opt = self.opt
        loader = self.loader(self.epoch, self.batch_in_epoch)
        self.batches_per_epoch = len(loader) + self.batch_in_epoch
        self._bar = self.logger.progress(
            total=self.batches_per_epoch,
            initial=self.batch_in_epoch,
            desc=f"epoch {self.epoch}",
        )
        tick = time.perf_counter()
        for batch in loader:
            terms = self.train_step(batch)
            self.step += 1
            self.batch_in_epoch += 1
            rate = opt.batch_size * self.world / max(time.perf_counter() - tick, 1e-9)
            self._bar.set_postfix(loss=f"{terms['loss']:.4f}", samples_s=f"{rate:.1f}")
            self._bar.update(1)
            self.last = {
                **terms,
                "lr": self.optimizer.param_groups[0]["lr"],
                "min_depth_bin": self.depth_range.min_depth_bin,
                "max_depth_bin": self.depth_range.max_depth_bin,
                "samples_per_s": rate,
            }
            self._call("after_step")
            if self.reached_max_steps():
                self.close_progress()
                return True
            tick = time.perf_counter()  # the next rate without the hooks' time
        self.close_progress()
        return False

    def _write_rank_digest(self) -> None:
        """Each rank writes a digest of its weights and its depth range, so that
        anyone can check that the ranks agree (they must, bitwise)."""
        digest = hashlib.sha256()
        for _, net in sorted(self.nets.modules().items()):
            for key, value in sorted(net.state_dict().items()):
                digest.update(key.encode())
                digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        folder = self.run_dir / "ranks"
        folder.mkdir(parents=True, exist_ok=True)
        record = {
            "rank": self.rank,
            "step": self.step,
            "weights_sha256": digest.hexdigest(),
            "min_depth_bin": self.depth_range.min_depth_bin,
            "max_depth_bin": self.depth_range.max_depth_bin,
        }
        write_text_atomic(folder / f"rank{self.rank}.json", json.dumps(record))


def run_training(config) -> dict:
    """Trains one run (a TrainConfig, or parsed options); returns its last log
    line. An error ends it with one line, ``python -m mfdgeo.cli.train:
    error: <file or option>: <what>``, and exit code 2 for a file or an
    option that does not fit (BAD_INPUT), 1 for a failed run (a non-finite
    model, a full disk, any other error); the traceback goes to the run's
    ``error.log``, or to the terminal with --debug."""
    config = TrainConfig.from_options(config)
    try:
        return Trainer(config).train()
    except Exception as error:
        if config.debug:
            raise
        code = EXIT_BAD_INPUT if is_bad_input(error) else EXIT_FAILED
        # Not in a folder another process holds: its error.log is its own.
        in_use = isinstance(error, FolderInUseError)
        where = "" if in_use else _write_traceback(Path(config.log_dir) / config.model_name)
        print(f"{PROGRAM}: error: {one_line(error)}{where}", file=sys.stderr)
        raise SystemExit(code) from None


def is_bad_input(error: BaseException) -> bool:
    """A file or an option that does not fit (exit 2), not a failed run."""
    if isinstance(error, BAD_INPUT):
        return True
    return isinstance(error, OSError) and error.errno in BAD_PATH_ERRNOS


def _write_traceback(run_dir: Path) -> str:
    """Writes the error being handled to ``run_dir/error.log``; returns the
    note that says where (nothing when it cannot be written: a full disk)."""
    rank = os.environ.get("RANK", "0")  # under torchrun, each rank its own
    path = run_dir / ("error.log" if rank == "0" else f"error.rank{rank}.log")
    try:
        if run_dir.is_dir():
            path.write_text(traceback.format_exc())
            return f" (traceback: {path})"
    except OSError:
        pass
    return ""


class _BatchNormUpdates:
    """What one forward pass of ``net`` does to its BatchNorm layers'
    running statistics, recorded around the pass (the state before and
    after), so that :meth:`replay` can make the same update again later
    without the pass: ManyDepth's second pose pass over the same frames
    updates them a second time. Each update is linear, r <- (1 - m) r + m s
    with the batch's statistics s, so replaying it needs only the before and
    after states: r <- (1 - m) r + (after - (1 - m) before). Not replayable
    for a layer with ``momentum=None`` (a cumulative average)."""

    def __init__(self, net: torch.nn.Module):
        self.layers = [
            m
            for m in net.modules()
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
            and m.training
            and m.track_running_stats
        ]
        self.replayable = all(m.momentum is not None for m in self.layers)
        self.before = [(m.running_mean.clone(), m.running_var.clone()) for m in self.layers]

    def finish(self) -> _BatchNormUpdates:
        """Call right after the pass."""
        self.after = [(m.running_mean.clone(), m.running_var.clone()) for m in self.layers]
        return self

    @torch.no_grad()
    def replay(self) -> None:
        for m, before, after in zip(self.layers, self.before, self.after, strict=True):
            keep = 1.0 - m.momentum
            for running, r0, r1 in zip((m.running_mean, m.running_var), before, after, strict=True):
                update = keep * running.double() + (r1.double() - keep * r0.double())
                # Through .data, as the pass's own update: the backward of the
                # loss pass saved these buffers, and a version bump would
                # make it refuse to run.
                running.data.copy_(update)
            m.num_batches_tracked.data.add_(1)


class _ReusingPoseNet:
    """The pose net as :func:`matching_poses` calls it, answering the passes
    that the loss already made (the same frame tensors and offset) with their
    poses, and replaying their BatchNorm updates in the pass's place."""

    def __init__(self, pose: torch.nn.Module, reused: dict):
        self.pose, self.reused = pose, reused

    def __call__(self, target, source, offset):
        hit = self.reused.get((id(target), id(source), offset))
        if hit is None:
            return self.pose(target, source, offset)
        T, updates = hit
        updates.replay()
        return T


def matching_augmentation(lookups, T, target, generator, probability: float = 0.25):
    """ManyDepth's per-sample augmentation of the cost volume, each with
    ``probability``, mutually exclusive: *static camera* (every lookup frame
    becomes the un-augmented ``target``, the pose stays) and *zero cost
    volume* (the poses become zero: no valid match anywhere).

    lookups [B, S, 3, H, W], T [B, S, 4, 4], target [B, 3, H, W] ->
    (lookups, T, augmented [B] bool)."""
    B = lookups.shape[0]
    draw = torch.rand(B, generator=generator, device=generator.device).to(lookups.device)
    static = draw < probability
    zero = (draw >= probability) & (draw < 2 * probability)
    lookups = torch.where(static[:, None, None, None, None], target[:, None], lookups)
    T = T * (~zero).to(T.dtype)[:, None, None, None]
    return lookups, T, static | zero


def _unaugmented(dataset):
    """A shallow copy of a training dataset that does not augment."""
    copy = object.__new__(type(dataset))
    copy.__dict__.update(dataset.__dict__)
    copy.is_train = False
    return copy


def _plain(value) -> bool:
    return value is None or isinstance(value, (bool, int, float, str, list, tuple))
