"""The training of every recipe: ``Trainer(config).train()`` runs the loop of
one step (:mod:`mfdgeo.engine.step`), the freeze schedule and one optimiser,
and around it the hooks of :mod:`mfdgeo.engine.hooks` (log, validation,
previews, checkpoints, signals). The run's options arrive as a
:class:`~mfdgeo.engine.config.TrainConfig`; what differs between recipes
comes from its :class:`~mfdgeo.engine.recipes.Recipe`. Its parts: the data
(:mod:`~mfdgeo.engine.train_data`), the initial weights
(:mod:`~mfdgeo.engine.initial_weights`), the files of the run
(:mod:`~mfdgeo.engine.checkpointer`) and the non-finite guard
(:mod:`~mfdgeo.engine.guard`).

What a step computes is ManyDepth's (docs/design.md, "The data flow of one
training step"): loss poses from the colour-augmented frames, the cost
volume's poses (the loss pass's where it ran the same frames, composed frame
to frame), per-sample matching augmentation, the teacher's depth for the
adaptive depth range, and the recipe's loss (``mfdgeo.engine.objectives``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from mfdgeo.data.kinds import kind_of
from mfdgeo.engine import hooks
from mfdgeo.engine.checkpointer import Checkpointer
from mfdgeo.engine.config import TrainConfig
from mfdgeo.engine.guard import NonFiniteGuard
from mfdgeo.engine.inference import EvalSet, predict, score
from mfdgeo.engine.initial_weights import load_initial_weights
from mfdgeo.engine.networks import build_networks, initialise_encoders, iter_depth
from mfdgeo.engine.recipes import ALWAYS, SCHEDULE, matching_offsets
from mfdgeo.engine.run_log import RunLogger
from mfdgeo.engine.step import StepResult, TrainingStep, average_across_ranks
from mfdgeo.engine.train_data import TrainData
from mfdgeo.geometry import AdaptiveDepthRange
from mfdgeo.io import (
    FolderInUseError,
    FolderLock,
    remove_stale_temporaries,
    write_text_atomic,
    write_traceback,
)
from mfdgeo.models import BFLOAT16_WARNING, cpu_has_bfloat16, use_bfloat16

RANGE_INIT_BATCHES = 4  # batches of a pre-trained teacher's depth that start the depth range


class Trainer:
    """``Trainer(config).train()``: one run of a recipe, resumable, on one
    process or under ``torchrun`` (gloo on CPU, NCCL on CUDA). ``config``: a
    TrainConfig, or parsed options (``mfdgeo.engine.options.parse_options``).
    ``load_data=False``: networks, optimiser and step only
    (benchmarks/train_step.py)."""

    def __init__(self, config, load_data: bool = True, hooks_: list | None = None):
        self.config = opt = TrainConfig.from_options(config)
        self.recipe = opt.spec
        self.rank, self.world = self._init_distributed()
        if opt.threads:
            torch.set_num_threads(opt.threads)
        local = int(os.environ.get("LOCAL_RANK", 0))
        self.device = torch.device(f"cuda:{local}" if opt.device == "cuda" else "cpu")
        self.seed = 0 if opt.pytorch_random_seed is None else opt.pytorch_random_seed
        torch.manual_seed(self.seed)
        np.random.seed(self.seed)
        random.seed(self.seed)
        self.run_dir = Path(opt.log_dir) / opt.model_name
        self.options = opt.as_dict()
        self.nets = self._build_networks()
        self.multi_frame = self.recipe.multi_frame
        # Validation and the previews match the previous frame, and the next
        # one with --use_future_frame, as ManyDepth's evaluate_depth.
        self.val_offsets = matching_offsets([-1], opt.use_future_frame)
        # The bins' range: the networks' own, adapted to the teacher's depth.
        self.nets.bins = AdaptiveDepthRange(floor=opt.min_depth)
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
        self.pretrained_teacher = load_initial_weights(self.nets, opt, self.rank)
        self.nets.to(self.device)
        self.training_step = TrainingStep(self.nets, opt, self.generator, self.device)
        self.checkpointer = Checkpointer(self)
        self.guard = NonFiniteGuard(
            self.nets, self.optimizer, self.world, self.device, opt.non_finite == "skip",
            self.checkpointer.last_good,
        )  # fmt: skip
        truth = self.training_step.true_matching_poses
        self.data = TrainData(opt, self.seed, self.rank, self.world, truth) if load_data else None
        self.logger = None  # made when training starts, after a resume has trimmed the log
        self.hooks = hooks.default_hooks() if hooks_ is None else hooks_
        self.preview = None  # the last step's (outputs, masks), for a run without val
        self.last = {}  # the last step's terms
        self.batches_per_epoch = 0
        self._bar = None

    @property
    def opt(self) -> TrainConfig:
        """The run's configuration under ManyDepth's name for it."""
        return self.config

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

    def _build_networks(self):
        opt = self.opt
        nets = build_networks(opt)
        if not opt.resume:  # a resumed run's state replaces every weight
            initialised = initialise_encoders(nets, opt.weights_init, opt.encoder_weights)
            if opt.weights_init == "pretrained" and self.rank == 0:
                for name, source in initialised.items():
                    print(f"{name}: {source}", file=sys.stderr)
        if opt.sync_bn:
            for name, net in nets.modules().items():
                setattr(nets, name, torch.nn.SyncBatchNorm.convert_sync_batchnorm(net))
        nets.to(self.device)
        bfloat16 = opt.precision == "bfloat16"
        if bfloat16 and self.device.type == "cpu" and not cpu_has_bfloat16() and self.rank == 0:
            print(f"warning: --precision bfloat16: {BFLOAT16_WARNING}", file=sys.stderr)
        for net in nets.modules().values():
            use_bfloat16(net, bfloat16)
            if opt.channels_last:
                net.to(memory_format=torch.channels_last)
        return nets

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
            self.nets.bins.unfreeze()
        else:
            self.nets.bins.freeze()
        return teacher_trains, pose_trains

    # --- one step -------------------------------------------------------------

    def compute_loss(self, batch: dict) -> StepResult:
        """The step's forward and the recipe's loss."""
        batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        teacher_trains, pose_trains = self.apply_schedule()
        return self.training_step.compute_loss(batch, teacher_trains, pose_trains)

    def backward(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        average_across_ranks(self.nets, self.params, self.world)

    def optimizer_step(self, out, teacher_trains: bool) -> None:
        self.optimizer.step()
        if teacher_trains:  # after the step, as ManyDepth: this step used the old range
            self.nets.bins.update(out.teacher_depths[0])

    def train_step(self, batch: dict) -> dict:
        """One update, unless the loss or the update is not finite: then the
        run stops (NonFiniteError) before anything is saved, or, with
        --non_finite skip, the step leaves the networks, the optimiser and the
        depth range as they were and is counted in ``skipped_steps``."""
        guard, step = self.guard, self.step + 1
        # Taken before the forward pass: it changes the BatchNorm layers'
        # running statistics, which a skipped step must not keep either.
        snapshot = guard.snapshot()
        try:
            result = self.compute_loss(batch)
        except ValueError:
            # A non-finite pose reaches the ops' input checks first.
            bad = self.first_non_finite()
            if bad is None:
                raise
            return guard.non_finite(step, f"{bad} is not finite", {"loss": math.nan}, snapshot)
        loss = float(result.loss.detach())
        terms = {"loss": loss, **{k: float(v) for k, v in result.terms.items()}}
        if not guard.all_ranks(math.isfinite(loss)):
            return guard.non_finite(step, f"the loss is {loss}", terms, snapshot)
        self.backward(result.loss)
        self.optimizer_step(result.outputs, result.teacher_trains)
        # Checked after every update only when it can be undone (a pass over the
        # final recipe's 38 M parameters and their Adam states: about 0.06 s a
        # step on 1 thread); without --non_finite skip, the next step's loss and
        # inputs and every save catch it.
        if snapshot is not None and not guard.all_ranks(guard.finite()):
            what = f"{self.first_non_finite()} is not finite after the update"
            return guard.non_finite(step, what, terms, snapshot)
        self.preview = (result.outputs, result.masks)
        if guard.skip:
            terms["skipped_steps"] = guard.skipped_steps
        return terms

    def first_non_finite(self) -> str | None:
        return self.guard.first_non_finite()

    @property
    def skipped_steps(self) -> int:
        return self.guard.skipped_steps

    # --- the depth range of a pre-trained teacher ------------------------------

    @torch.no_grad()
    def init_depth_range(self) -> None:
        """Starts the bins from a pre-trained teacher's own depth on the first
        training images (un-augmented, eval mode) instead of ManyDepth's 0.1-10,
        which is far off for a trained teacher (manydepth #25)."""
        was_training = self.nets.teacher.training
        self.nets.teacher.eval()
        n = min(len(self.data.train), RANGE_INIT_BATCHES * self.opt.batch_size)
        images = torch.utils.data.Subset(
            self.data.unaugmented_train(), range(self.rank, n, self.world)
        )
        loader = torch.utils.data.DataLoader(images, batch_size=1)
        depths = [
            out["depth"] for _, out in iter_depth(self.nets, loader, "teacher", device=self.device)
        ]
        start = AdaptiveDepthRange(floor=self.opt.min_depth, momentum=0.0)
        start.update(torch.cat(depths) if depths else torch.empty(0, 1))
        self.nets.bins.min_depth_bin = start.min_depth_bin
        self.nets.bins.max_depth_bin = start.max_depth_bin
        self.nets.teacher.train(was_training)

    # --- validation -------------------------------------------------------------

    @torch.no_grad()
    def validate(self) -> dict:
        """Eigen metrics (median scaling) of the run's main network on the first
        --num_val_images of the val split, through the evaluation's scorer
        (:mod:`mfdgeo.engine.inference`); the test split is never used here."""
        val = self.data.val if self.data else None
        if val is None or self.opt.num_val_images == 0 or self.rank:
            return {}
        images = torch.utils.data.Subset(val, range(min(len(val), self.opt.num_val_images)))
        mode = "multi_frame" if self.multi_frame else "teacher"
        with hooks.evaluating(self.nets):
            # One image a batch: the metrics stay those of the unbatched networks.
            depths, _, gts = predict(
                self.nets, images, mode=mode, batch_size=1, device=self.device,
                progress=False, use_future_frame=self.opt.use_future_frame, ground_truth=True,
            )  # fmt: skip
        if not any((gt > 0).any() for gt in gts):
            return {}  # e.g. a val split without ground truth
        masks = self.data.val_motion_masks
        if masks is not None:  # the synthetic data's motion: static and dynamic regions too
            masks = [masks[i] for i in range(len(gts))]
        val_set = EvalSet("val", images, gts, masks, kind_of(self.opt.dataset).crop)
        metrics = score(val_set, depths, True, 1.0)
        return {f"val/{k}": v for k, v in metrics.items() if isinstance(v, float)}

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
            self.checkpointer.claim_run_folder()
            return self._train()

    def _train(self) -> dict:
        if self.opt.resume:
            self.checkpointer.load_resume()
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
            self.checkpointer.write_rank_digest()
        return self.last

    def _loop(self) -> None:
        """Steps and the hooks' events (module mfdgeo.engine.hooks)."""
        if self.step_hooks_pending:  # resumed where a step's validation failed
            self.step_hooks_pending = False
            self._call("resume_step")
        while self.epoch < self.opt.num_epochs:
            if self.reached_max_steps():  # resumed at --max_steps
                break
            if not self.epoch_trained:
                if self._train_epoch():
                    self._call("end_train")
                    return
                self.scheduler.step()
                self.epoch_trained = True
                self.checkpointer.save_resume()  # before validation: a failing one loses nothing
            self._call("end_epoch")
            self.epoch += 1
            self.batch_in_epoch = 0
            self.epoch_trained = False
            self._call("new_epoch")
        self._call("end_train")

    def _train_epoch(self) -> bool:
        """The epoch's remaining batches; True when the run stops at --max_steps."""
        loader = self.data.loader(self.epoch, self.batch_in_epoch, self.device.type == "cuda")
        self.batches_per_epoch = len(loader) + self.batch_in_epoch
        self._bar = self.logger.progress(
            total=self.batches_per_epoch, initial=self.batch_in_epoch, desc=f"epoch {self.epoch}"
        )
        tick = time.perf_counter()
        for batch in loader:
            terms = self.train_step(batch)
            self.step += 1
            self.batch_in_epoch += 1
            rate = self.opt.batch_size * self.world / max(time.perf_counter() - tick, 1e-9)
            self._bar.set_postfix(loss=f"{terms['loss']:.4f}", samples_s=f"{rate:.1f}")
            self._bar.update(1)
            self.last = {
                **terms,
                "lr": self.optimizer.param_groups[0]["lr"],
                "min_depth_bin": self.nets.bins.min_depth_bin,
                "max_depth_bin": self.nets.bins.max_depth_bin,
                "samples_per_s": rate,
            }
            self._call("after_step")
            if self.reached_max_steps():
                self.close_progress()
                return True
            tick = time.perf_counter()  # the next rate without the hooks' time
        self.close_progress()
        return False


def run_training(config) -> dict:
    """Trains one run (a TrainConfig, or parsed options); returns its last log
    line. An error is raised as it is, after its traceback went to the run's
    ``error.log`` (its path in the error's ``traceback_file``; not with
    --debug, nor in a folder another process holds: its error.log is its own);
    :mod:`mfdgeo.cli.runner` turns it into one line and an exit code."""
    config = TrainConfig.from_options(config)
    try:
        return Trainer(config).train()
    except Exception as error:
        if not config.debug and not isinstance(error, (FolderInUseError, hooks.Interrupted)):
            error.traceback_file = write_traceback(error_log(config), error)
        raise


def error_log(config: TrainConfig) -> Path:
    """The run's ``error.log`` (under torchrun, each rank its own)."""
    rank = os.environ.get("RANK", "0")
    name = "error.log" if rank == "0" else f"error.rank{rank}.log"
    return Path(config.log_dir) / config.model_name / name
