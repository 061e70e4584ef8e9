"""The recipes' losses and the matching augmentation, on hand-built step
outputs: which samples and pixels each term sees, and where gradients go."""

from __future__ import annotations

import pytest
import torch

from mfdgeo.engine.objectives import (
    StepOutputs,
    final_objective,
    identity_errors,
    inconsistent_objective,
    manydepth_objective,
    reprojections,
    teacher_objective,
)
from mfdgeo.engine.step import matching_augmentation
from mfdgeo.losses import min_reprojection

B, H, W = 2, 32, 48


def outputs(
    augmented=(False, False),
    student_offset=(0.0, 0.0),
    teacher_trains=False,
    pose_trains=False,
    seed=0,
) -> StepOutputs:
    """A step where the student's depth is the teacher's plus a per-sample offset."""
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(B, 3, H, W, generator=g)
    sources = {f: torch.rand(B, 3, H, W, generator=g) for f in (-1, 1)}
    K = torch.eye(4).repeat(B, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 40.0, 40.0, W / 2, H / 2
    poses = {}
    for f in (-1, 1):
        T = torch.eye(4).repeat(B, 1, 1)
        T[:, 2, 3] = 0.1 * f
        poses[f] = T.requires_grad_()
    teacher_depth = 2 + torch.rand(B, 1, H, W, generator=g)
    offset = torch.tensor(student_offset).reshape(B, 1, 1, 1)
    depths = {s: (teacher_depth + offset).requires_grad_() for s in range(4)}
    return StepOutputs(
        target=target,
        colors={s: target[..., :: 2**s, :: 2**s] for s in range(4)},
        sources=sources,
        poses=poses,
        K=K,
        teacher_disps={0: 1 / teacher_depth},
        teacher_depths={0: teacher_depth},
        identity=identity_errors(target, sources, g),
        disps={s: 1 / depths[s][..., :: 2**s, :: 2**s] for s in range(4)},
        depths=depths,
        augmented=torch.tensor(augmented),
        lowest_cost=teacher_depth.clone(),
        confidence=torch.ones(B, 1, H, W, dtype=torch.bool),
        teacher_trains=teacher_trains,
        pose_trains=pose_trains,
    )


@pytest.mark.parametrize("objective", [manydepth_objective, inconsistent_objective])
def test_an_augmented_sample_is_distilled_on_every_pixel(objective):
    # Sample 1 augmented and 1 m off the teacher, sample 0 exactly on it:
    # L_c = mean over both samples' pixels = half the pixels x 1 m, at each scale.
    # (Stage 2 does so only with ManyDepth's choice, --stage2_augmented distill.)
    step = outputs(augmented=(False, True), student_offset=(0.0, 1.0))
    step.stage2_augmented = "distill"
    _, terms, _ = objective(step)
    assert float(terms["distillation"]) == pytest.approx(0.5, abs=1e-6)


def test_stage_2_trains_augmented_samples_photometrically_by_default():
    """The paper's stage 2 has no regularisation: an augmented sample gets
    the plain photometric loss on every pixel and no distillation."""
    step = outputs(augmented=(False, True), student_offset=(0.0, 1.0))
    assert step.stage2_augmented == "photometric"
    _, terms, _ = inconsistent_objective(step)
    assert float(terms["distillation"]) == 0.0
    # The photometric term is the minimum reprojection over both samples' pixels.
    detached = {f: T.detach() for f, T in step.poses.items()}
    with torch.no_grad():
        everywhere = [
            min_reprojection(
                reprojections(step.target, step.sources, step.depths[s], step.K, detached)
            ).mean()
            for s in range(4)
        ]
    assert float(terms["photometric"]) == pytest.approx(float(torch.stack(everywhere).mean()))
    step.stage2_augmented = "distill"  # ManyDepth's: the augmented sample leaves the term
    _, distilled, _ = inconsistent_objective(step)
    assert float(distilled["photometric"]) != pytest.approx(float(terms["photometric"]))


@pytest.mark.parametrize(
    "objective", [manydepth_objective, inconsistent_objective, final_objective]
)
def test_the_multi_frame_loss_is_not_automasked_unless_asked(objective):
    """ManyDepth's compute_losses sets the multi-frame network's mask to ones:
    pixels that the unwarped frames explain better (e.g. cars driving with the
    camera) still count. --multi_frame_automask restores the automask."""
    step = outputs(pose_trains=True)
    step.identity = torch.zeros(B, 2, H, W)  # the identity wins on every pixel
    _, terms, _ = objective(step)
    assert float(terms["photometric"]) > 0.01  # every pixel counted
    step.multi_frame_automask = True
    _, masked, _ = objective(step)
    assert float(masked["photometric"]) == 0.0  # no pixel left
    # The teacher's own loss is automasked either way (ManyDepth's, Monodepth2's).
    assert float(masked["teacher_photometric"]) == float(terms["teacher_photometric"]) == 0.0


def test_stage_2_does_not_distil_normal_samples_but_manydepth_does_where_inconsistent():
    step = outputs(augmented=(False, False), student_offset=(1.0, 1.0))
    _, terms, _ = inconsistent_objective(step)
    assert float(terms["distillation"]) == 0.0
    step.lowest_cost = step.teacher_depths[0] * 3  # the cost volume disagrees by 3x everywhere
    _, terms, masks = manydepth_objective(step)
    assert not masks["consistency"].any()
    assert float(terms["distillation"]) == pytest.approx(1.0, abs=1e-6)


def test_the_multi_frame_loss_gives_the_pose_net_no_gradient():
    # Teacher and pose frozen: only the student's terms; its warps use detached poses.
    step = outputs()
    loss, _, _ = manydepth_objective(step)
    loss.backward()
    assert all(T.grad is None for T in step.poses.values())
    assert step.depths[0].grad is not None and step.depths[0].grad.abs().sum() > 0


def test_a_frozen_teacher_still_trains_the_pose_net_in_stage_2():
    step = outputs(pose_trains=True)
    loss, terms, _ = inconsistent_objective(step)
    loss.backward()
    assert all(T.grad is not None and T.grad.abs().sum() > 0 for T in step.poses.values())
    assert float(terms["teacher_photometric"]) > 0 and float(terms["teacher_smoothness"]) == 0


def test_the_teacher_recipe_is_monodepth2s_automasked_mean():
    step = outputs(teacher_trains=True, pose_trains=True)
    step.identity = torch.zeros(B, 2, H, W)  # the unwarped frames explain every pixel
    _, terms, _ = teacher_objective(step)
    assert float(terms["teacher_photometric"]) == 0.0  # the minimum is the identity's 0
    step.identity = torch.full((B, 2, H, W), 10.0)  # no pixel is better left unwarped
    _, terms, _ = teacher_objective(step)
    assert float(terms["teacher_photometric"]) > 0.01


def test_matching_augmentation_draws_a_quarter_each_exclusively():
    n = 4000
    lookups = torch.rand(n, 2, 3, 2, 2)
    target = torch.rand(n, 3, 2, 2)
    T = torch.rand(n, 2, 4, 4) + 1
    g = torch.Generator().manual_seed(0)
    new_lookups, new_T, augmented = matching_augmentation(lookups, T, target, g)
    static = (new_lookups == target[:, None]).flatten(1).all(1)
    zero = (new_T == 0).flatten(1).all(1)
    untouched = (new_lookups == lookups).flatten(1).all(1) & (new_T == T).flatten(1).all(1)
    assert not (static & zero).any()
    assert torch.equal(augmented, static | zero) and torch.equal(~augmented, untouched)
    for part in (static, zero):
        assert abs(part.float().mean().item() - 0.25) < 0.03  # 4.4 sigma at n = 4000
    assert torch.equal(new_T[static], T[static])  # the static camera keeps its pose


def test_disparity_smoothness_weighs_both_networks_smoothness():
    terms = []
    for weight in (1e-3, 3e-3):
        step = outputs(teacher_trains=True, pose_trains=True)
        step.smoothness_weight = weight
        terms.append(manydepth_objective(step)[1])
    for name in ("smoothness", "teacher_smoothness"):
        assert float(terms[0][name]) > 0
        assert float(terms[1][name]) == pytest.approx(3 * float(terms[0][name]), rel=1e-6)


def left_half(shape=(B, 1, H, W)):
    mask = torch.zeros(shape, dtype=torch.bool)
    mask[..., : W // 2] = True
    return mask


def test_final_distils_normal_samples_in_m_i_only():
    # Both samples normal and 1 m off the teacher; M_i covers the left half of each image.
    step = outputs(student_offset=(1.0, 1.0), teacher_trains=True, pose_trains=True)
    step.inconsistency_mask = left_half()
    _, terms, _ = final_objective(step)
    assert float(terms["distillation"]) == pytest.approx(0.5, abs=1e-6)
    step.inconsistency_mask = None  # the ablation without M_i: no distillation of normal samples
    _, terms, _ = final_objective(step)
    assert float(terms["distillation"]) == 0.0


def test_final_distils_augmented_samples_where_the_teacher_is_better_outside_m_i():
    # Sample 1 augmented and 1 m off; M_i the left half. Without M_r: the right half of
    # sample 1, a quarter of all pixels.
    step = outputs(
        augmented=(False, True), student_offset=(0.0, 1.0), teacher_trains=True, pose_trains=True
    )
    step.inconsistency_mask = left_half()
    step.robust_mask = False
    _, terms, _ = final_objective(step)
    assert float(terms["distillation"]) == pytest.approx(0.25, abs=1e-6)
    # With M_r: only where the teacher's error is lower; M_r of random frames is mixed.
    step.robust_mask = True
    _, terms, masks = final_objective(step)
    reliable = masks["robust"]
    assert 0.05 < reliable.float().mean() < 0.95
    expected = reliable[1, :, :, W // 2 :].float().sum() / (B * H * W)
    assert float(terms["distillation"]) == pytest.approx(float(expected), abs=1e-6)


def test_final_removes_m_i_from_both_photometric_losses():
    step = outputs(teacher_trains=True, pose_trains=True)
    _, terms, _ = final_objective(step)
    assert float(terms["photometric"]) > 0 and float(terms["teacher_photometric"]) > 0
    step.inconsistency_mask = torch.ones(B, 1, H, W, dtype=torch.bool)  # everything dynamic
    _, terms, _ = final_objective(step)
    assert float(terms["photometric"]) == 0 and float(terms["teacher_photometric"]) == 0
