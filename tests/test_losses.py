"""mfdgeo.losses: each term on its own, and where gradients must and must not flow."""

import pytest
import torch

import mfdgeo.ops as ops
from mfdgeo import losses


def images(B=2, C=3, H=6, W=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, C, H, W, generator=g, dtype=torch.float64)


def test_reprojection_error_is_the_fused_photometric_error():
    t, r = images(seed=1), images(seed=2)
    torch.testing.assert_close(losses.reprojection_error(t, r), ops.photometric_error(t, r, 0.85))
    expected = 0.85 * ops.ssim(t, r).mean(1, keepdim=True) + 0.15 * (t - r).abs().mean(
        1, keepdim=True
    )
    torch.testing.assert_close(losses.reprojection_error(t, r), expected)


def test_min_reprojection_takes_the_per_pixel_minimum():
    errors = torch.tensor([[[[0.3, 0.1]], [[0.2, 0.4]]]], dtype=torch.float64)
    assert losses.min_reprojection(errors)[0, 0, 0].tolist() == [0.2, 0.1]
    with pytest.raises(ValueError, match="'errors'"):
        losses.min_reprojection(torch.zeros(2, 3))


def test_automasking_drops_pixels_better_explained_by_no_motion():
    reprojection = torch.tensor([[[[0.3, 0.1]], [[0.25, 0.4]]]], dtype=torch.float64)  # S = 2
    identity = torch.tensor([[[[0.2, 0.5]], [[0.9, 0.6]]]], dtype=torch.float64)
    loss, keep = losses.automask_monodepth2(reprojection, identity)
    assert loss[0, 0, 0].tolist() == [0.2, 0.1]
    assert keep[0, 0, 0].tolist() == [False, True]
    keep_many = losses.automask_manydepth(reprojection, identity)
    assert keep_many[0, 0, 0].tolist() == [False, True]
    values = torch.tensor([[[[2.0, 4.0]]]])
    assert losses.masked_mean(values, keep_many).item() == pytest.approx(4.0, rel=1e-6)


def test_manydepth_automask_is_its_argmin_with_ties_and_nan():
    g = torch.Generator().manual_seed(0)
    reprojection = torch.randint(0, 4, (2, 2, 5, 7), generator=g).double()  # many ties
    identity = torch.randint(0, 4, (2, 2, 5, 7), generator=g).double()
    reprojection[0, :, 0, :3] = float("nan")
    identity[1, :, 1, 2:5] = float("nan")
    best = reprojection.min(dim=1, keepdim=True).values
    best_identity = identity.min(dim=1, keepdim=True).values
    manydepth = torch.cat([best, best_identity], 1).argmin(dim=1, keepdim=True) == 0
    keep = losses.automask_manydepth(reprojection, identity)
    assert torch.equal(keep, manydepth)
    assert 0 < keep.float().mean() < 1


def test_identity_reprojection_adds_tiny_noise_only():
    t = images(B=1)
    sources = torch.stack([t, images(B=1, seed=3)], dim=1)
    errors = losses.identity_reprojection(t, sources, generator=torch.Generator().manual_seed(0))
    assert errors.shape == (1, 2, 6, 8)
    assert errors[:, 0].abs().max() < 1e-4  # the target against itself: noise only
    assert errors[:, 0].abs().max() > 0
    torch.testing.assert_close(
        errors[:, 1:], ops.photometric_error(t, sources[:, 1]), atol=1e-4, rtol=0
    )


def test_smoothness_is_zero_for_constant_disparity_and_edge_aware():
    image = images(B=1)
    assert losses.smoothness_loss(torch.full((1, 1, 6, 8), 0.3), image).item() == 0.0
    # A disparity step: penalised less where the image has an edge at the same place.
    disp = torch.ones(1, 1, 6, 8, dtype=torch.float64)
    disp[..., 4:] = 2.0
    flat = torch.zeros(1, 3, 6, 8, dtype=torch.float64)
    edge = flat.clone()
    edge[..., 4:] = 1.0
    assert losses.smoothness_loss(disp, edge) < losses.smoothness_loss(disp, flat)
    # By hand on the flat image: mean disparity 1.5, one step of 1/1.5 in each of 6 rows of 7.
    assert losses.smoothness_loss(disp, flat).item() == pytest.approx((1 / 1.5) / 7, rel=1e-6)
    assert losses.smoothness_term(disp, flat, scale=2).item() == pytest.approx(
        1e-3 * (1 / 1.5) / 7 / 4, rel=1e-6
    )


def test_distillation_trains_the_student_only_and_only_in_the_mask():
    student = torch.rand(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    teacher = torch.rand(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    mask = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    mask[..., :2] = True
    loss = losses.distillation_loss(student, teacher, mask)
    assert loss.item() == pytest.approx(((student - teacher).abs() * mask).mean().item())
    grad_student, grad_teacher = torch.autograd.grad(loss, (student, teacher), allow_unused=True)
    assert grad_teacher is None
    assert (grad_student[..., :2] != 0).all() and (grad_student[..., 2:] == 0).all()


def test_robust_distillation_uses_robust_and_consistent_pixels():
    student = torch.zeros(1, 1, 1, 4, dtype=torch.float64, requires_grad=True)
    teacher = torch.ones(1, 1, 1, 4, dtype=torch.float64)
    robust = torch.tensor([[[[True, True, False, False]]]])
    inconsistent = torch.tensor([[[[True, False, True, False]]]])
    loss = losses.robust_distillation_loss(student, teacher, robust, inconsistent)
    assert loss.item() == pytest.approx(1 / 4)  # only pixel 1: robust and consistent
    (grad,) = torch.autograd.grad(loss, student)
    assert grad[0, 0, 0].tolist() == [0.0, -0.25, 0.0, 0.0]


def test_total_loss_combines_the_five_terms_and_masks_dynamic_pixels():
    ph = torch.rand(1, 1, 2, 2, dtype=torch.float64, requires_grad=True)
    ph_s = torch.rand(1, 1, 2, 2, dtype=torch.float64, requires_grad=True)
    sm = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    sm_s = torch.tensor(3.0, dtype=torch.float64, requires_grad=True)
    distill = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    dynamic = torch.tensor([[[[True, False], [False, False]]]])
    total, terms = losses.total_loss(ph, sm, ph_s, sm_s, distill, inconsistency_mask=dynamic)
    static = ~dynamic
    expected = ph[static].mean() + 0.5 + 1e-3 * 2.0 + ph_s[static].mean() + 1e-3 * 3.0
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)
    assert set(terms) == {
        "photometric",
        "distillation",
        "smoothness",
        "teacher_photometric",
        "teacher_smoothness",
    }
    assert all(not t.requires_grad for t in terms.values())
    grads = torch.autograd.grad(total, (ph, ph_s, sm, sm_s, distill))
    assert grads[0][dynamic].item() == 0 and (grads[0][static] > 0).all()
    assert grads[1][dynamic].item() == 0 and (grads[1][static] > 0).all()
    assert grads[2].item() == pytest.approx(1e-3) and grads[4].item() == 1.0


def test_identity_reprojection_uses_alpha():
    t = images(B=1)
    sources = torch.stack([images(B=1, seed=3), images(B=1, seed=4)], dim=1)
    l1 = (t[:, None] - sources).abs().mean(2)  # [B, S, H, W]
    ssim = torch.stack([ops.ssim(sources[:, s], t).mean(1) for s in range(2)], dim=1)
    pure_l1 = losses.identity_reprojection(t, sources, alpha=0.0, noise=0.0)
    pure_ssim = losses.identity_reprojection(t, sources, alpha=1.0, noise=0.0)
    torch.testing.assert_close(pure_l1, l1)
    torch.testing.assert_close(pure_ssim, ssim)
    assert (l1 - ssim).abs().min() > 1e-3  # the two are told apart everywhere
    mixed = losses.identity_reprojection(t, sources, alpha=0.3, noise=0.0)
    torch.testing.assert_close(mixed, 0.3 * ssim + 0.7 * l1)


def test_identity_reprojection_rejects_mismatched_shapes():
    t = images(B=2)
    with pytest.raises(ValueError, match=r"'sources'.*\[2, S, 3, 6, 8\].*\[2, 3, 6, 8\]"):
        losses.identity_reprojection(t, t)
    with pytest.raises(ValueError, match=r"'sources'.*got \[2, 1, 3, 6, 7\]"):
        losses.identity_reprojection(t, images(B=2, W=7)[:, None])
    with pytest.raises(ValueError, match="'target'"):
        losses.identity_reprojection(t[0], t[:, None])


def test_total_loss_accepts_a_number_or_a_tensor_as_distillation():
    ph = torch.tensor([[[[0.2, 0.4]]]], dtype=torch.float64, requires_grad=True)
    ph_s = torch.tensor([[[[0.6, 1.0]]]], dtype=torch.float64, requires_grad=True)
    sm = torch.tensor(2.0, dtype=torch.float64)
    expected = 0.3 + 1e-3 * 2.0 + 0.8 + 1e-3 * 4.0
    # A teacher-only stage: L_c is the number 0.0.
    total, terms = losses.total_loss(ph, sm, ph_s, 4.0, 0.0)
    assert total.item() == pytest.approx(expected, rel=1e-6)
    assert terms["distillation"].item() == 0.0 and terms["distillation"].dtype == torch.float64
    assert terms["teacher_smoothness"].item() == pytest.approx(4e-3, rel=1e-6)
    grad_ph, grad_ph_s = torch.autograd.grad(total, (ph, ph_s))
    assert grad_ph.flatten().tolist() == pytest.approx([0.5, 0.5])
    assert grad_ph_s.flatten().tolist() == pytest.approx([0.5, 0.5])
    # A one-element tensor of any shape, with its gradient.
    distill = torch.tensor([0.25], dtype=torch.float64, requires_grad=True)
    total, terms = losses.total_loss(ph, sm, ph_s, 4.0, distill)
    assert total.item() == pytest.approx(expected + 0.25, rel=1e-6)
    assert total.shape == () and terms["distillation"].shape == ()
    (grad,) = torch.autograd.grad(total, distill)
    assert grad.tolist() == [1.0]
    with pytest.raises(ValueError, match=r"'distillation'.*scalar.*\[2\]"):
        losses.total_loss(ph, sm, ph_s, sm, torch.zeros(2))


def test_total_loss_leaves_out_absent_terms():
    ph_s = torch.tensor([[[[0.6, 1.0]]]], dtype=torch.float64, requires_grad=True)
    total, terms = losses.total_loss(None, None, ph_s, 4.0, 0.0)
    assert total.item() == pytest.approx(0.8 + 4e-3, rel=1e-6)
    assert terms["photometric"].item() == 0.0 and terms["smoothness"].item() == 0.0
    with pytest.raises(ValueError, match="no term is a tensor"):
        losses.total_loss(None, 1.0, None, 1.0, 0.0)
    with pytest.raises(ValueError, match=r"'teacher_photometric'.*\[1, 1, 1, 2\].*\[1, 1, 2, 2\]"):
        losses.total_loss(ph_s, 0.0, torch.zeros(1, 1, 2, 2), 0.0, 0.0)
    with pytest.raises(ValueError, match=r"'inconsistency_mask'.*\[1, 1, 1, 2\]"):
        losses.total_loss(
            ph_s, 0.0, ph_s, 0.0, 0.0, inconsistency_mask=torch.zeros(1, 1, 2, 1, dtype=bool)
        )


def constant_map(value, dynamic_value=None, H=2, W=3):
    """[1, 1, H, W] float64 map of ``value``; pixel (0, 0), the dynamic one
    in these tests, set to ``dynamic_value``."""
    out = torch.full((1, 1, H, W), float(value), dtype=torch.float64)
    if dynamic_value is not None:
        out[0, 0, 0, 0] = dynamic_value
    return out.requires_grad_()


def test_multi_scale_total_averages_each_term_over_the_scales():
    dynamic = torch.zeros(1, 1, 2, 3, dtype=torch.bool)
    dynamic[0, 0, 0, 0] = True
    # Scale 1's automask drops pixel (1, 2); its value 50 must not count either.
    valid_1 = torch.ones(1, 1, 2, 3, dtype=torch.bool)
    valid_1[0, 0, 1, 2] = False
    ph_1 = constant_map(0.6, dynamic_value=100.0)
    with torch.no_grad():
        ph_1[0, 0, 1, 2] = 50.0
    sm_1 = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    per_scale = [
        {
            "photometric": constant_map(0.2, dynamic_value=100.0),
            "smoothness": 3.0,
            "distillation": torch.tensor(0.5, dtype=torch.float64),
            "teacher_photometric": constant_map(0.4, dynamic_value=100.0),
            "teacher_smoothness": 5.0,
        },
        {
            "photometric": ph_1,
            "valid": valid_1,
            "smoothness": sm_1,
            "distillation": 0.1,
            "teacher_photometric": constant_map(0.8, dynamic_value=100.0),
            "teacher_smoothness": 4.0,
        },
    ]
    total, terms = losses.multi_scale_total(per_scale, inconsistency_mask=dynamic)
    expected = {
        "photometric": (0.2 + 0.6) / 2,
        "distillation": (0.5 + 0.1) / 2,
        "smoothness": 1e-3 * (3.0 / 1 + 2.0 / 2) / 2,  # 1e-3 / 2**s, then the mean
        "teacher_photometric": (0.4 + 0.8) / 2,
        "teacher_smoothness": 1e-3 * (5.0 / 1 + 4.0 / 2) / 2,
    }
    assert {name: value.item() for name, value in terms.items()} == pytest.approx(
        expected, rel=1e-6
    )
    assert total.item() == pytest.approx(1.3055, rel=1e-6)
    assert all(not value.requires_grad for value in terms.values())
    # d total / d smoothness_1 = beta / 2**1 / num_scales.
    (grad,) = torch.autograd.grad(total, sm_1, retain_graph=True)
    assert grad.item() == pytest.approx(1e-3 / 2 / 2, rel=1e-6)
    (grad,) = torch.autograd.grad(total, ph_1)
    assert grad[0, 0, 0, 0] == 0 and grad[0, 0, 1, 2] == 0  # dynamic; dropped by automask
    assert grad.sum().item() == pytest.approx(0.5, rel=1e-6)  # mean over 4 pixels, / 2 scales


def test_multi_scale_total_is_manydepths_mean_of_per_scale_totals():
    g = torch.Generator().manual_seed(5)
    dynamic = torch.rand(2, 1, 4, 5, generator=g) > 0.7
    per_scale = []
    for _ in range(4):
        per_scale.append(
            {
                "photometric": torch.rand(2, 1, 4, 5, generator=g, dtype=torch.float64),
                "valid": torch.rand(2, 1, 4, 5, generator=g) > 0.2,
                "smoothness": torch.rand((), generator=g, dtype=torch.float64),
                "distillation": torch.rand((), generator=g, dtype=torch.float64),
                "teacher_photometric": torch.rand(2, 1, 4, 5, generator=g, dtype=torch.float64),
                "teacher_valid": torch.rand(2, 1, 4, 5, generator=g) > 0.2,
                "teacher_smoothness": torch.rand((), generator=g, dtype=torch.float64),
            }
        )
    total, _ = losses.multi_scale_total(per_scale, inconsistency_mask=dynamic)
    # ManyDepth: per scale, masked means + consistency + 1e-3 * smooth / 2**s; then / 4.
    expected = 0.0
    for s, e in enumerate(per_scale):
        keep, keep_s = e["valid"] & ~dynamic, e["teacher_valid"] & ~dynamic
        expected += (
            e["photometric"][keep].mean()
            + e["distillation"]
            + 1e-3 * e["smoothness"] / 2**s
            + e["teacher_photometric"][keep_s].mean()
            + 1e-3 * e["teacher_smoothness"] / 2**s
        ) / 4
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)


def test_multi_scale_total_keeps_a_single_scale_teacher_at_full_weight():
    per_scale = [{"photometric": constant_map(0.1 * (s + 1)), "smoothness": 0.0} for s in range(4)]
    per_scale[0].update(teacher_photometric=constant_map(0.8), teacher_smoothness=2.0)
    total, terms = losses.multi_scale_total(per_scale)
    assert terms["teacher_photometric"].item() == pytest.approx(0.8, rel=1e-6)  # not 0.8 / 4
    assert terms["teacher_smoothness"].item() == pytest.approx(2e-3, rel=1e-6)
    assert terms["photometric"].item() == pytest.approx(0.25, rel=1e-6)
    assert total.item() == pytest.approx(0.25 + 0.8 + 2e-3, rel=1e-6)


def test_multi_scale_total_for_the_teacher_alone():
    teacher = constant_map(0.4, dynamic_value=100.0)
    dynamic = torch.zeros(1, 1, 2, 3, dtype=torch.bool)
    dynamic[0, 0, 0, 0] = True
    absent = [{"teacher_photometric": teacher, "teacher_smoothness": 3.0, "distillation": 0.0}]
    total, terms = losses.multi_scale_total(absent, inconsistency_mask=dynamic)
    assert total.item() == pytest.approx(0.4 + 3e-3, rel=1e-6)
    assert terms["photometric"].item() == 0.0 and terms["distillation"].item() == 0.0
    (grad,) = torch.autograd.grad(total, teacher)
    assert grad[0, 0, 0, 0] == 0 and grad.sum().item() == pytest.approx(1.0, rel=1e-6)
    # Student terms present but zero give the same total.
    zero = [
        {
            "photometric": torch.zeros(1, 1, 2, 3, dtype=torch.float64),
            "smoothness": 0.0,
            "distillation": 0.0,
            "teacher_photometric": teacher,
            "teacher_smoothness": 3.0,
        }
    ]
    assert losses.multi_scale_total(zero, inconsistency_mask=dynamic)[0].item() == total.item()
    # Scales holding numbers only (no tensor of their own) are fine too.
    more = absent + [{"smoothness": 0.0, "distillation": 0.0}] * 3
    total_more, terms = losses.multi_scale_total(more, inconsistency_mask=dynamic)
    assert total_more.item() == total.item() and terms["distillation"].item() == 0.0


def test_multi_scale_total_rejects_bad_input():
    ph = constant_map(0.1)
    with pytest.raises(ValueError, match="'per_scale'.*at least one"):
        losses.multi_scale_total([])
    with pytest.raises(ValueError, match=r"per_scale\[0\].*unknown keys \['smooth'\]"):
        losses.multi_scale_total([{"photometric": ph, "smooth": 1.0}])
    half = torch.zeros(1, 1, 1, 2, dtype=torch.float64)
    with pytest.raises(
        ValueError, match=r"'per_scale\[1\]\['photometric'\]'.*\[1, 1, 2, 3\].*\[1, 1, 1, 2\]"
    ):
        losses.multi_scale_total([{"photometric": ph}, {"photometric": half}])
    with pytest.raises(ValueError, match=r"scale 1.*'distillation'.*scalar"):
        losses.multi_scale_total([{"photometric": ph}, {"photometric": ph, "distillation": ph}])
    with pytest.raises(ValueError, match="no term is a tensor"):
        losses.multi_scale_total([{"distillation": 0.0}, {"valid": torch.ones(1, 1, 2, 3) > 0}])
