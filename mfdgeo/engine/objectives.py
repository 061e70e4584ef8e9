"""The loss of each recipe: a step's networks' outputs -> (loss, terms, masks).

The trainer runs the networks and fills a :class:`StepOutputs`; one function
per recipe turns it into the multi-scale loss of ``mfdgeo.losses``. Shapes:
images [B, 3, H, W]; depths and per-pixel maps [B, 1, H, W] at full
resolution (every scale's disparity is upsampled first, as Monodepth2 and
ManyDepth do); error stacks over source views [B, S, H, W].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

import mfdgeo.ops as ops
from mfdgeo.losses import (
    automask_manydepth,
    automask_monodepth2,
    distillation_loss,
    identity_reprojection,
    min_reprojection,
    multi_scale_total,
    reprojection_error,
    robust_distillation_loss,
    smoothness_loss,
)
from mfdgeo.masks import manydepth_consistency_mask, robust_mask


@dataclass
class StepOutputs:
    """What one training step computed, for the objectives.

    ``colors[s]`` is the un-augmented target at scale s (smoothness);
    ``sources`` {offset: [B, 3, H, W]} the un-augmented neighbours at full
    resolution (the warps' inputs); ``poses`` {offset: [B, 4, 4]} T_target->source
    from the pose net (with gradients when it trains); ``K`` [B, 4, 4] at full
    resolution. ``teacher_depths`` / ``teacher_disps`` {scale: ...} exist for the
    teacher's scales (HRNet: 0 only); ``depths`` / ``disps`` for the multi-frame
    network's (absent in the teacher recipe). ``augmented`` [B] bool marks
    samples with a matching augmentation; ``lowest_cost`` and ``confidence``
    come from the cost volume, at full resolution (nearest).
    """

    target: torch.Tensor
    colors: dict
    sources: dict
    poses: dict
    K: torch.Tensor
    teacher_disps: dict
    teacher_depths: dict
    identity: torch.Tensor | None
    disps: dict = field(default_factory=dict)
    depths: dict = field(default_factory=dict)
    augmented: torch.Tensor | None = None
    lowest_cost: torch.Tensor | None = None
    confidence: torch.Tensor | None = None
    teacher_trains: bool = True
    pose_trains: bool = True
    smoothness_weight: float = 1e-3  # --disparity_smoothness
    inconsistency_mask: torch.Tensor | None = None  # stage 3's M_i [B, 1, H, W] bool
    robust_mask: bool = True  # the final recipe's M_r (False: --no_robust_mask)
    # ManyDepth applies no automask to the multi-frame loss; True: --multi_frame_automask.
    multi_frame_automask: bool = False
    # Stage 2's augmented samples: "photometric" (the paper) or "distill" (ManyDepth's L_c).
    stage2_augmented: str = "photometric"
    # --no_ssim: the photometric error is the L1 alone (ManyDepth's), for the warped
    # errors; the identity errors (automask) must be made alike (identity_errors).
    no_ssim: bool = False

    @property
    def alpha(self) -> float:
        """The SSIM weight of the photometric error (:func:`photometric_alpha`)."""
        return photometric_alpha(self.no_ssim)


def photometric_alpha(no_ssim: bool = False) -> float:
    """The SSIM weight of PE (paper Eq. 1): Monodepth2's 0.85, or 0 with
    ``--no_ssim`` (ManyDepth's ``reprojection_loss = l1_loss``: the mean over
    the channels of |I_t - I_s->t|)."""
    return 0.0 if no_ssim else 0.85


def identity_errors(target, sources: dict, generator=None, *, no_ssim: bool = False):
    """[B, S, H, W] photometric errors of the unwarped neighbours (automasking),
    with Monodepth2's 1e-5 noise drawn once per step from ``generator``;
    ``no_ssim`` as the warped errors' (``StepOutputs.no_ssim``)."""
    stack = torch.stack([sources[f] for f in sorted(sources)], dim=1)
    return identity_reprojection(
        target, stack, alpha=photometric_alpha(no_ssim), generator=generator
    )


def reprojections(
    target, sources: dict, depth, K, poses: dict, alpha: float = 0.85
) -> torch.Tensor:
    """[B, S, H, W]: each neighbour warped into the target with ``depth`` and its
    pose (``backproject_warp``, border padding as Monodepth2), scored by PE
    (``alpha``: its SSIM weight, 0 for the L1 alone)."""
    errors = []
    for f in sorted(sources):
        warped, _ = ops.backproject_warp(sources[f], depth, K, poses[f], padding="border")
        errors.append(reprojection_error(target, warped, alpha))
    return torch.cat(errors, dim=1)


def teacher_terms(out: StepOutputs, scale: int, monodepth2: bool) -> dict:
    """The single-frame network's photometric and smoothness terms at one
    scale. ``monodepth2``: Monodepth2's automask (minimum over warped and
    identity errors, averaged over all pixels); else ManyDepth's form (the
    warped minimum, averaged where it beats the identity minimum)."""
    errors = reprojections(
        out.target, out.sources, out.teacher_depths[scale], out.K, out.poses, out.alpha
    )
    entry = {}
    if out.identity is None:
        entry["teacher_photometric"] = min_reprojection(errors)
    elif monodepth2:
        entry["teacher_photometric"], _ = automask_monodepth2(errors, out.identity)
    else:
        entry["teacher_photometric"] = min_reprojection(errors)
        entry["teacher_valid"] = automask_manydepth(errors, out.identity)
    if out.teacher_trains:
        entry["teacher_smoothness"] = smoothness_loss(out.teacher_disps[scale], out.colors[scale])
    return entry


def _teacher_target(out: StepOutputs, scale: int) -> torch.Tensor:
    """The distillation target at a student scale: the teacher's depth at
    that scale where it has one (ResNet-18, ManyDepth), else its full-resolution
    depth (the single-scale HRNet teacher). The losses detach it."""
    return out.teacher_depths.get(scale, out.teacher_depths[0])


def _student_errors(out: StepOutputs, scale: int):
    """(L_ph [B, 1, H, W], automask [B, 1, H, W] bool or None) of the
    multi-frame network; its warps use the detached poses (ManyDepth: the
    pose net learns from the teacher's loss only). The automask is None
    unless ``multi_frame_automask``: ManyDepth's ``compute_losses`` replaces
    it by ones for the multi-frame network, so that pixels which look static
    (e.g. cars driving with the camera) still pull the depth."""
    detached = {f: T.detach() for f, T in out.poses.items()}
    errors = reprojections(out.target, out.sources, out.depths[scale], out.K, detached, out.alpha)
    automask = None
    if out.multi_frame_automask and out.identity is not None:
        automask = automask_manydepth(errors, out.identity)
    return min_reprojection(errors), automask


def _with_teacher(out: StepOutputs, entries: list, monodepth2: bool) -> list:
    """Adds the teacher's terms when the teacher or the pose net trains
    (a frozen teacher with a training pose net still gives the pose its loss)."""
    if out.teacher_trains or out.pose_trains:
        for scale in out.teacher_depths:
            entries[scale].update(teacher_terms(out, scale, monodepth2))
    return entries


def _student_entry(out: StepOutputs, scale: int, photometric, valid, distilled) -> dict:
    """The multi-frame network's terms at ``scale``: its photometric error
    where ``valid``, distilled from the teacher where ``distilled``."""
    target = _teacher_target(out, scale)
    return {
        "photometric": photometric,
        "valid": valid,
        "distillation": distillation_loss(out.depths[scale], target, distilled),
        "smoothness": smoothness_loss(out.disps[scale], out.colors[scale]),
    }


def _student_total(out: StepOutputs, entries: list):
    """(total, terms) of the multi-frame network's entries, with the teacher's."""
    entries = _with_teacher(out, entries, monodepth2=False)
    return multi_scale_total(entries, smoothness_weight=out.smoothness_weight)


def teacher_objective(out: StepOutputs):
    """Stage 1: the single-frame network and the pose net, Monodepth2's recipe."""
    entries = [{} for _ in range(max(out.teacher_depths) + 1)]
    entries = _with_teacher(out, entries, monodepth2=True)
    return (*multi_scale_total(entries, smoothness_weight=out.smoothness_weight), {})


def manydepth_objective(out: StepOutputs):
    """ManyDepth's recipe: the multi-frame photometric loss where the cost
    volume agrees with the teacher (its consistency mask) and the sample is
    not augmented; elsewhere the depth is distilled from the teacher (L_c);
    the teacher and pose net train beside it until frozen."""
    consistent = manydepth_consistency_mask(
        out.lowest_cost, out.teacher_depths[0].detach(), out.confidence
    )
    normal = ~out.augmented.reshape(-1, 1, 1, 1)
    entries = []
    for scale in sorted(out.depths):
        photometric, automask = _student_errors(out, scale)
        valid = consistent & normal
        valid = valid if automask is None else valid & automask
        entries.append(_student_entry(out, scale, photometric, valid, ~valid))
    total, terms = _student_total(out, entries)
    return total, terms, {"consistency": consistent}


def inconsistent_objective(out: StepOutputs):
    """Stage 2: the multi-frame network "without any regularization on the
    dynamic regions" (Sec. 3.3). Every sample gets the plain photometric loss
    on every pixel, augmented ones included (``stage2_augmented ==
    "photometric"``, the default); ``"distill"`` is ManyDepth's choice, which
    the paper calls regularization (Sec. 3.4): augmented samples get no
    photometric loss and are distilled from the frozen teacher on every pixel."""
    distill = out.stage2_augmented == "distill"
    augmented = out.augmented.reshape(-1, 1, 1, 1) & distill
    entries = []
    for scale in sorted(out.depths):
        photometric, automask = _student_errors(out, scale)
        valid = ~augmented.expand_as(photometric)
        valid = valid if automask is None else valid & automask
        entries.append(_student_entry(out, scale, photometric, valid, augmented))
    return (*_student_total(out, entries), {})


def final_objective(out: StepOutputs):
    """Stage 4, the paper's Eq. 17 with the teacher trained jointly:
    ``(1 - M_i) L_ph + L_c + beta L_sm + (1 - M_i) L_ph,s + beta L_sm,s``.

    L_c distils the student towards the (detached) teacher: for normal
    samples in the dynamic regions M_i (Eq. 14); for augmented samples, whose
    cost volume is empty or static, where the teacher reconstructs better,
    M_r = [L_ph,s < L_ph], outside M_i (Eq. 16); both in one mean over the
    batch (:func:`mfdgeo.losses.robust_distillation_loss`). M_r compares the two
    networks' full-resolution errors of scale 0 and serves every scale.
    Augmented samples get no multi-frame photometric loss (as in ManyDepth).
    No M_i (``inconsistency_mask`` None, the ablation) masks nothing and
    distils normal samples nowhere; no M_r distils augmented samples outside M_i.
    """
    normal = ~out.augmented.reshape(-1, 1, 1, 1)
    scales = sorted(out.depths)
    entries = _with_teacher(out, [{} for _ in scales], monodepth2=False)
    shape = out.target[:, :1].shape
    dynamic = out.inconsistency_mask
    if dynamic is None:
        dynamic = torch.zeros(shape, dtype=torch.bool, device=out.target.device)
    reliable = None
    for scale in scales:
        photometric, automask = _student_errors(out, scale)
        if reliable is None:
            reliable = torch.ones_like(dynamic)
            if out.robust_mask:
                teacher = entries[0].get("teacher_photometric")
                if teacher is None:  # teacher and pose frozen: its errors, without gradients
                    with torch.no_grad():
                        teacher = teacher_terms(out, 0, monodepth2=False)["teacher_photometric"]
                reliable = robust_mask(teacher, photometric)
        valid = normal.expand_as(photometric)
        valid = valid if automask is None else valid & automask
        distillation = robust_distillation_loss(
            out.depths[scale], _teacher_target(out, scale), reliable, dynamic, out.augmented
        )
        entries[scale].update(
            {
                "photometric": photometric,
                "valid": valid,
                "distillation": distillation,
                "smoothness": smoothness_loss(out.disps[scale], out.colors[scale]),
            }
        )
    total, terms = multi_scale_total(
        entries,
        inconsistency_mask=out.inconsistency_mask,
        smoothness_weight=out.smoothness_weight,
    )
    return total, terms, {"inconsistency": dynamic, "robust": reliable}


OBJECTIVES = {
    "teacher": teacher_objective,
    "manydepth": manydepth_objective,
    "inconsistent": inconsistent_objective,
    "final": final_objective,
}


def upsample_nearest(x: torch.Tensor, size) -> torch.Tensor:
    """[B, 1, h, w] (bool or float) -> [B, 1, H, W], nearest (ManyDepth's
    upsampling of the lowest-cost depth and the confidence)."""
    if x.dtype == torch.bool:
        return F.interpolate(x.float(), size=tuple(size), mode="nearest") > 0.5
    return F.interpolate(x, size=tuple(size), mode="nearest")
