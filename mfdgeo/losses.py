"""The paper's losses (Sec. 3.1 and 3.4): reprojection, automasking,
smoothness, distillation and the total loss, on top of mfdgeo.ops.

Shapes: per-pixel maps are [B, 1, H, W]; stacks over source views are
[B, S, H, W]; masks are bool tensors of the map's shape.
"""

from __future__ import annotations

import torch

from . import ops

SMOOTHNESS_WEIGHT = 1e-3  # beta of the paper's total loss, as Monodepth2


def reprojection_error(target, reconstructed, alpha: float = 0.85, backend: str = "auto"):
    """PE(I_t, I_s->t) = alpha/2 (1 - SSIM) + (1 - alpha) |I_t - I_s->t|_1,
    averaged over channels: [B, C, H, W] images -> [B, 1, H, W]."""
    return ops.photometric_error(target, reconstructed, alpha, backend=backend)


def min_reprojection(errors: torch.Tensor) -> torch.Tensor:
    """L_ph = min_s PE: the per-pixel minimum over source views,
    [B, S, H, W] -> [B, 1, H, W] (Monodepth2's occlusion handling)."""
    if errors.dim() != 4 or errors.shape[1] < 1:
        raise ValueError(
            f"min_reprojection: argument 'errors' must have shape [B, S, H, W] with S >= 1, "
            f"got {list(errors.shape)}"
        )
    return errors.min(dim=1, keepdim=True).values


def identity_reprojection(
    target, sources, alpha: float = 0.85, noise: float = 1e-5, generator=None
):
    """PE of each unwarped source against the target, plus Monodepth2's tiny
    random noise that breaks ties: target [B, C, H, W], sources [B, S, C, H, W]
    -> [B, S, H, W]."""
    errors = torch.cat(
        [reprojection_error(target, sources[:, s]) for s in range(sources.shape[1])], 1
    )
    jitter = torch.randn(
        errors.shape, generator=generator, dtype=errors.dtype, device=errors.device
    )
    return errors + noise * jitter


def automask_monodepth2(reprojection: torch.Tensor, identity: torch.Tensor):
    """Monodepth2's automasking: the per-pixel minimum over the warped *and*
    the unwarped (identity) errors, so that pixels better explained by not
    moving (static camera, objects moving with it) fall out of the loss.

    Args:
        reprojection, identity: [B, S, H, W] errors per source view.
    Returns:
        loss [B, 1, H, W] (the minimum, to be averaged), and mask [B, 1, H, W]
        bool: True where a warped view won (the pixel is kept).
    """
    combined = torch.cat([identity, reprojection], dim=1)
    loss, index = combined.min(dim=1, keepdim=True)
    return loss, index >= identity.shape[1]


def automask_manydepth(reprojection: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
    """ManyDepth's form: keep a pixel where the minimum warped error is below
    the minimum identity error. [B, S, H, W] each -> mask [B, 1, H, W] bool;
    reduce the loss with :func:`masked_mean`."""
    best = min_reprojection(reprojection)
    best_identity = min_reprojection(identity)
    combined = torch.cat([best, best_identity], dim=1)
    return combined.argmin(dim=1, keepdim=True) == 0


def masked_mean(values: torch.Tensor, mask: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """ManyDepth's masked mean ``sum(values * mask) / (sum(mask) + eps)``."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / (mask.sum() + eps)


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity (Monodepth2):
    ``mean |dx d*| exp(-mean_c |dx I|) + mean |dy d*| exp(-mean_c |dy I|)`` with
    ``d* = d / mean(d)``. disp [B, 1, H, W], image [B, C, H, W] -> scalar."""
    if disp.dim() != 4 or disp.shape[1] != 1 or image.shape[-2:] != disp.shape[-2:]:
        raise ValueError(
            "smoothness_loss: 'disp' must be [B, 1, H, W] and 'image' [B, C, H, W] of the same "
            f"size, got {list(disp.shape)} and {list(image.shape)}"
        )
    disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    grad_disp_x = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    grad_disp_y = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    grad_image_x = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    grad_image_y = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (grad_disp_x * torch.exp(-grad_image_x)).mean() + (
        grad_disp_y * torch.exp(-grad_image_y)
    ).mean()


def smoothness_term(disp, image, scale: int, weight: float = SMOOTHNESS_WEIGHT) -> torch.Tensor:
    """``weight * smoothness_loss / 2**scale``, Monodepth2's per-scale term."""
    return weight * smoothness_loss(disp, image) / (2**scale)


def distillation_loss(depth, teacher_depth, inconsistency_mask) -> torch.Tensor:
    """L_c = mean(M_i |D_t - D_t,s|) (paper Eq. 9): the student's depth pulled
    towards the teacher's in the dynamic regions M_i. The teacher is a
    target, never trained by this loss (detached). The paper writes a sum;
    like ManyDepth it is averaged over all pixels here, so that its weight
    does not depend on the image size. All [B, 1, H, W]."""
    weight = inconsistency_mask.to(depth.dtype)
    return (weight * (depth - teacher_depth.detach()).abs()).mean()


def robust_distillation_loss(depth, teacher_depth, robust_mask, inconsistency_mask) -> torch.Tensor:
    """L_c for augmented samples (paper Eq. 11): mean((M_r and not M_i) |D_t - D_t,s|),
    distilling only where the teacher reconstructs better (M_r) outside the
    dynamic regions. Teacher detached. All [B, 1, H, W]."""
    weight = (robust_mask & ~inconsistency_mask).to(depth.dtype)
    return (weight * (depth - teacher_depth.detach()).abs()).mean()


def total_loss(
    photometric,
    smoothness,
    teacher_photometric,
    teacher_smoothness,
    distillation,
    inconsistency_mask=None,
    valid=None,
    teacher_valid=None,
    smoothness_weight: float = SMOOTHNESS_WEIGHT,
):
    """The paper's final loss (Sec. 3.4):
    ``L = (1 - M_i) L_ph + L_c + beta L_sm + (1 - M_i) L_ph,s + beta L_sm,s``.

    Args:
        photometric, teacher_photometric: [B, 1, H, W] per-pixel L_ph of the
            multi-frame network and of the teacher.
        smoothness, teacher_smoothness: scalars, already divided by 2**scale
            (sum :func:`smoothness_loss` / 2**scale over scales); weighted by
            ``smoothness_weight`` (beta = 1e-3) here.
        distillation: scalar L_c (:func:`distillation_loss` or
            :func:`robust_distillation_loss`).
        inconsistency_mask: [B, 1, H, W] bool M_i, or None (nothing masked).
        valid, teacher_valid: optional [B, 1, H, W] bool masks of pixels kept
            by automasking; the photometric terms are masked means over
            ``valid and not M_i``.

    Returns:
        (total, terms): the scalar loss and a dict of its five terms, detached,
        for logging.
    """
    static = torch.ones_like(photometric, dtype=torch.bool)
    if inconsistency_mask is not None:
        static = ~inconsistency_mask
    keep = static if valid is None else static & valid
    keep_teacher = static if teacher_valid is None else static & teacher_valid
    terms = {
        "photometric": masked_mean(photometric, keep),
        "distillation": distillation,
        "smoothness": smoothness_weight * smoothness,
        "teacher_photometric": masked_mean(teacher_photometric, keep_teacher),
        "teacher_smoothness": smoothness_weight * teacher_smoothness,
    }
    total = sum(terms.values())
    return total, {name: value.detach() for name, value in terms.items()}
