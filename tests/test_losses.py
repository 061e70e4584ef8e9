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
