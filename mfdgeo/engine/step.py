"""One training step's forward pass, as ManyDepth computes it (docs/design.md,
"The data flow of one training step"): the loss poses from the
colour-augmented frames, the teacher's depth, and for a multi-frame recipe
the cost volume's poses (the loss pass's for the frames it already ran, see
:class:`ReusingPoseNet`), per-sample matching augmentation and the
multi-frame network; then the recipe's loss (``mfdgeo.engine.objectives``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist

from mfdgeo.engine.networks import (
    Networks,
    broken_chains,
    disparity_to_depth,
    matching_chain,
    matching_poses,
    truth_in_network_unit,
)
from mfdgeo.engine.objectives import StepOutputs, identity_errors, upsample_nearest


@dataclass
class StepResult:
    """What :meth:`TrainingStep.compute_loss` computed: the loss, its named
    terms, the masks it used (for the previews), the networks' outputs and
    whether the teacher trained this step."""

    loss: torch.Tensor
    terms: dict
    masks: dict
    outputs: StepOutputs
    teacher_trains: bool


class TrainingStep:
    """The forward pass and the loss of a recipe (``config.spec``) with
    ``nets``, the cost volume over ``nets.bins``; ``generator`` draws the
    matching augmentation and the automask's noise."""

    def __init__(self, nets: Networks, config, generator: torch.Generator, device):
        self.nets, self.config, self.generator, self.device = nets, config, generator, device
        self.recipe = config.spec
        self.matching_ids, self.loss_ids = config.matching_ids, config.loss_ids
        # --matching_poses truth: the cost volume matches with the synthetic
        # data's poses (an oracle), scaled to the pose net's unit.
        self.true_matching_poses = self.recipe.multi_frame and config.matching_poses == "truth"
        # The cost volume's pose of frame +-1 is the loss pass's (ManyDepth
        # runs the pose net again on the same frames): False runs it again.
        self.reuse_loss_poses = True
        self._reused_poses = {}

    def compute_loss(self, batch: dict, teacher_trains: bool, pose_trains: bool) -> StepResult:
        """The step's forward and the recipe's loss (``batch`` on the device)."""
        # A (disabled) autocast region around the whole forward keeps autocast's
        # cache of bfloat16 weights across the networks' own regions: one cast
        # per network per step, not one per call (the pose net runs 3 times).
        with torch.autocast(self.device.type, enabled=False):
            out = self.forward(batch, teacher_trains, pose_trains)
        loss, terms, masks = self.recipe.objective_fn()(out)
        return StepResult(loss, terms, masks, out, teacher_trains)

    def forward(self, batch: dict, teacher_trains: bool, pose_trains: bool) -> StepOutputs:
        opt = self.config
        color_aug = {
            f: batch[("color_aug", f, 0)] for f in set(self.loss_ids) | set(self.matching_ids) | {0}
        }
        reusable = set(self.loss_ids) & set(self.matching_ids) if self.reuse_loss_poses else set()
        self._reused_poses = {}
        with torch.set_grad_enabled(pose_trains):
            poses = {}
            for f in self.loss_ids:
                recorder = BatchNormUpdates(self.nets.pose) if f in reusable else None
                poses[f] = self.nets.pose(color_aug[0], color_aug[f], f)
                if recorder is not None and recorder.replayable:
                    key = (id(color_aug[0]), id(color_aug[f]), f)
                    self._reused_poses[key] = (poses[f].detach(), recorder.finish())
        with torch.set_grad_enabled(teacher_trains):
            teacher = self.nets.teacher(color_aug[0])
        teacher_disps = {s: teacher[("disp", s)] for s in opt.scales if ("disp", s) in teacher}
        out = StepOutputs(
            target=batch[("color", 0, 0)],
            colors={s: batch[("color", 0, s)] for s in opt.scales},
            sources={f: batch[("color", f, 0)] for f in self.loss_ids},
            poses=poses,
            K=batch[("K", 0)],
            teacher_disps=teacher_disps,
            teacher_depths={s: self._depth(d) for s, d in teacher_disps.items()},
            identity=None,
            teacher_trains=teacher_trains,
            pose_trains=pose_trains,
            inconsistency_mask=batch.get("inconsistency_mask"),
            **vars(opt.loss),
        )
        if not opt.disable_automasking:
            out.identity = identity_errors(
                out.target, out.sources, self.generator, no_ssim=opt.loss.no_ssim
            )
        if self.recipe.multi_frame:
            self._multi_frame(batch, color_aug, out)
        return out

    def _depth(self, disp: torch.Tensor) -> torch.Tensor:
        opt = self.config
        return disparity_to_depth(disp, (opt.height, opt.width), opt.min_depth, opt.max_depth)

    def _matching_poses(self, batch: dict, color_aug: dict) -> torch.Tensor:
        """The cost volume's poses [B, S, 4, 4], without gradients; a missing
        neighbour (zeros from the loader) gets a zero pose, no match, and so
        does a pose composed through one."""
        with torch.no_grad():
            pose = ReusingPoseNet(self.nets.pose, self._reused_poses)
            T = matching_poses(pose, color_aug, self.matching_ids)
            if self.true_matching_poses:
                truth = torch.stack([batch[("true_pose", f)] for f in self.matching_ids], dim=1)
                T = truth_in_network_unit(truth.to(T), T)
        chain = matching_chain(self.matching_ids)
        broken = broken_chains({f: batch[("missing", f)] for f in chain}, self.matching_ids)
        return T * (~broken).to(T.dtype)[..., None, None]

    def _multi_frame(self, batch: dict, color_aug: dict, out: StepOutputs) -> None:
        opt = self.config
        T = self._matching_poses(batch, color_aug)
        lookups = torch.stack([color_aug[f] for f in self.matching_ids], dim=1)
        augmented = torch.zeros(out.target.shape[0], dtype=torch.bool, device=self.device)
        if not opt.no_matching_augmentation:
            lookups, T, augmented = matching_augmentation(lookups, T, out.target, self.generator)
        bins = self.nets.bins
        outputs = self.nets.depth(
            color_aug[0], lookups, out.K[:, :3, :3], T, bins.min_depth_bin, bins.max_depth_bin
        )
        size = (opt.height, opt.width)
        out.disps = {s: outputs[("disp", s)] for s in opt.scales}
        out.depths = {s: self._depth(d) for s, d in out.disps.items()}
        out.augmented = augmented
        out.lowest_cost = upsample_nearest(outputs["lowest_cost"], size)
        out.confidence = upsample_nearest(outputs["confidence"], size)


def average_across_ranks(nets: Networks, params: list, world: int) -> None:
    """Data parallelism: gradients of the trainable parameters, and the
    BatchNorm statistics, averaged over ranks, so that every rank keeps the
    same weights. (DDP's wrapper cannot follow the freeze schedule: it fixes
    the set of trainable parameters when it is built.)"""
    if world == 1:
        return
    trainable = [p for p in params if p.requires_grad]
    for p in trainable:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    buffers = [b for net in nets.modules().values() for b in net.buffers() if b.is_floating_point()]
    tensors = [p.grad for p in trainable] + buffers
    if not tensors:
        return
    flat = torch.cat([t.reshape(-1) for t in tensors])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for t in tensors:
        t.copy_(flat[offset : offset + t.numel()].view_as(t))
        offset += t.numel()


class BatchNormUpdates:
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

    def finish(self) -> BatchNormUpdates:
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


class ReusingPoseNet:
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
