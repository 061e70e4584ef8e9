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
    """PE(I_t, I_s->t) = alpha/2 (1 - SSIM) + (1 - alpha) |I_t - I_s->t|_1 (paper Eq. 1),
    averaged over channels: [B, C, H, W] images -> [B, 1, H, W]."""
    return ops.photometric_error(target, reconstructed, alpha, backend=backend)


def min_reprojection(errors: torch.Tensor) -> torch.Tensor:
    """L_ph = min_s PE (paper Eq. 3): the per-pixel minimum over source views,
    [B, S, H, W] -> [B, 1, H, W] (Monodepth2's occlusion handling)."""
    if errors.dim() != 4 or errors.shape[1] < 1:
        raise ValueError(
            f"min_reprojection: argument 'errors' must have shape [B, S, H, W] with S >= 1, "
            f"got {list(errors.shape)}"
        )
    return errors.min(dim=1, keepdim=True).values


def identity_reprojection(
    target,
    sources,
    alpha: float = 0.85,
    noise: float = 1e-5,
    generator=None,
    backend: str = "auto",
):
    """PE of each unwarped source against the target, plus Monodepth2's tiny
    random noise that breaks ties: target [B, C, H, W], sources [B, S, C, H, W]
    -> [B, S, H, W]. ``alpha`` weighs the SSIM term as in
    :func:`reprojection_error`; use the value of the warped errors, or the
    automask compares two different errors."""
    if target.dim() != 4:
        raise ValueError(
            "identity_reprojection: argument 'target' must have shape [B, C, H, W], "
            f"got {list(target.shape)}"
        )
    B, C, H, W = target.shape
    if (
        sources.dim() != 5
        or sources.shape[1] < 1
        or sources.shape[:1] + sources.shape[2:] != (B, C, H, W)
    ):
        raise ValueError(
            f"identity_reprojection: argument 'sources' must have shape [{B}, S, {C}, {H}, {W}] "
            f"with S >= 1 (the target's [B, C, H, W]), got {list(sources.shape)}"
        )
    errors = torch.cat(
        [
            reprojection_error(target, sources[:, s], alpha, backend=backend)
            for s in range(sources.shape[1])
        ],
        1,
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
    # ManyDepth's argmin over the two, index 0 winning ties and NaN counting as
    # the minimum, written as a comparison: argmin over a dimension of 2 is
    # 5x slower than the whole comparison (44 ms at 640 x 192, B = 2).
    return (best <= best_identity) | best.isnan()


def masked_mean(values: torch.Tensor, mask: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """ManyDepth's masked mean ``sum(values * mask) / (sum(mask) + eps)``."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / (mask.sum() + eps)


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity (paper Eq. 4, Monodepth2):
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


def distillation_loss(depth, teacher_depth, mask) -> torch.Tensor:
    """L_c = mean(M |D_t - D_t,s|) (paper Eq. 14 with M = M_i): the student's
    depth pulled towards the teacher's where ``mask`` holds. The teacher is a
    target, never trained by this loss (detached). The paper writes a sum;
    like ManyDepth it is averaged over all pixels here, so that its weight
    does not depend on the image size. depth, teacher_depth [B, 1, H, W];
    mask bool of their shape or broadcastable to it ([B, 1, 1, 1]: whole
    samples). The recipes' other distillations (ManyDepth's, stage 2's
    augmented samples, Eq. 16) are this loss with another mask."""
    gap = (depth - teacher_depth.detach()).abs()
    return (mask.to(gap.dtype) * gap).mean()


def robust_distillation_loss(
    depth, teacher_depth, robust_mask, inconsistency_mask, augmented=None
) -> torch.Tensor:
    """L_c for augmented samples (paper Eq. 16): mean((M_r and not M_i) |D_t - D_t,s|),
    distilling only where the teacher reconstructs better (M_r) outside the
    dynamic regions. Teacher detached. Maps [B, 1, H, W], masks bool.

    ``augmented`` [B] bool: the final recipe's L_c of a batch mixing both
    kinds, one mean over all its pixels: Eq. 16's mask for the augmented
    samples, Eq. 14's M_i for the others. None: every sample is augmented."""
    weight = robust_mask & ~inconsistency_mask
    if augmented is not None:
        weight = torch.where(augmented.reshape(-1, 1, 1, 1), weight, inconsistency_mask)
    return distillation_loss(depth, teacher_depth, weight)


TERM_NAMES = (
    "photometric",
    "distillation",
    "smoothness",
    "teacher_photometric",
    "teacher_smoothness",
)


def _reference_tensor(where: str, values) -> torch.Tensor:
    """The first tensor among ``values``: absent terms and floats take its
    dtype and device."""
    for value in values:
        if isinstance(value, torch.Tensor):
            return value
    raise ValueError(
        f"{where}: no term is a tensor (all absent or plain numbers), nothing to optimise"
    )


def _scalar_term(where: str, name: str, value, like: torch.Tensor):
    """None (absent), a Python number or a one-element tensor -> 0-d tensor."""
    if value is None:
        return None
    if not isinstance(value, torch.Tensor):
        # e.g. L_c = 0.0 in a teacher-only stage: a constant, no gradient.
        return torch.tensor(float(value), dtype=like.dtype, device=like.device)
    if value.numel() != 1:
        raise ValueError(
            f"{where}: argument '{name}' must be a scalar (a number or a one-element tensor), "
            f"got shape {list(value.shape)}"
        )
    return value.reshape(())


def _check_map(where: str, name: str, value, shape=None):
    if value is None:
        return
    if value.dim() != 4 or value.shape[1] != 1 or (shape is not None and value.shape != shape):
        expected = "[B, 1, H, W]" if shape is None else str(list(shape))
        raise ValueError(
            f"{where}: argument '{name}' must have shape {expected}, got {list(value.shape)}"
        )


def _loss_terms(
    where,
    photometric,
    smoothness,
    teacher_photometric,
    teacher_smoothness,
    distillation,
    inconsistency_mask,
    valid,
    teacher_valid,
    smoothness_weight,
    like,
) -> dict:
    """The five terms of :func:`total_loss`, not detached; None where absent.
    Numbers become tensors of ``like``'s dtype and device."""
    # Photometric maps and masks share one shape, that of the first map given.
    shape = next((m.shape for m in (photometric, teacher_photometric) if m is not None), None)
    for name, value in (
        ("photometric", photometric),
        ("teacher_photometric", teacher_photometric),
        ("inconsistency_mask", inconsistency_mask),
        ("valid", valid),
        ("teacher_valid", teacher_valid),
    ):
        _check_map(where, name, value, shape)

    def photometric_term(values, automask):
        if values is None:
            return None
        keep = torch.ones_like(values, dtype=torch.bool)
        if inconsistency_mask is not None:
            keep = keep & ~inconsistency_mask.bool()
        if automask is not None:
            keep = keep & automask.bool()
        return masked_mean(values, keep)

    def weighted(value, name):
        value = _scalar_term(where, name, value, like)
        return None if value is None else smoothness_weight * value

    return {
        "photometric": photometric_term(photometric, valid),
        "distillation": _scalar_term(where, "distillation", distillation, like),
        "smoothness": weighted(smoothness, "smoothness"),
        "teacher_photometric": photometric_term(teacher_photometric, teacher_valid),
        "teacher_smoothness": weighted(teacher_smoothness, "teacher_smoothness"),
    }


def _detached_terms(terms: dict, like: torch.Tensor) -> dict:
    """Every name of TERM_NAMES, detached; an absent term is logged as 0."""
    zero = torch.zeros((), dtype=like.dtype, device=like.device)
    return {name: zero if terms[name] is None else terms[name].detach() for name in TERM_NAMES}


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
    """The paper's final loss (Eq. 17, Sec. 3.4) at one scale:
    ``L = (1 - M_i) L_ph + L_c + beta L_sm + (1 - M_i) L_ph,s + beta L_sm,s``.

    Any term may be None (absent, contributes nothing: e.g. the student's
    terms while only the teacher trains); at least one must be a tensor.

    Args:
        photometric, teacher_photometric: [B, 1, H, W] per-pixel L_ph of the
            multi-frame network and of the teacher (both of one shape).
        smoothness, teacher_smoothness: scalars (numbers or one-element
            tensors), :func:`smoothness_loss` already divided by 2**scale;
            weighted by ``smoothness_weight`` (beta = 1e-3) here. Over
            several scales use :func:`multi_scale_total`.
        distillation: scalar L_c (:func:`distillation_loss` or
            :func:`robust_distillation_loss`), a tensor or a number (0.0 where
            there is no distillation).
        inconsistency_mask: [B, 1, H, W] bool M_i, or None (nothing masked).
        valid, teacher_valid: optional [B, 1, H, W] bool masks of pixels kept
            by automasking; the photometric terms are masked means over
            ``valid and not M_i`` (plain means when both are None).

    Computed by :func:`multi_scale_total`, the recipes' loss, with this one
    scale: numbers take the dtype and device of the first tensor in the
    order of :data:`SCALE_KEYS`.

    Returns:
        (total, terms): the 0-d loss and a dict of its five terms
        (:data:`TERM_NAMES`), 0-d, detached, for logging; absent terms are 0.
    """
    entry = dict(
        photometric=photometric,
        valid=valid,
        smoothness=smoothness,
        distillation=distillation,
        teacher_photometric=teacher_photometric,
        teacher_valid=teacher_valid,
        teacher_smoothness=teacher_smoothness,
    )
    return _multi_scale_total("total_loss", [entry], inconsistency_mask, smoothness_weight)


SCALE_KEYS = (
    "photometric",
    "valid",
    "smoothness",
    "distillation",
    "teacher_photometric",
    "teacher_valid",
    "teacher_smoothness",
)


def multi_scale_total(
    per_scale,
    inconsistency_mask=None,
    smoothness_weight: float = SMOOTHNESS_WEIGHT,
):
    """Eq. 17 over the decoder's scales, averaged as ManyDepth averages them.

    ``per_scale[s]`` holds the terms of pyramid level ``s`` (the list index is
    the scale: 0 is full resolution, ManyDepth uses 0..3), a dict with any of
    the keys of :data:`SCALE_KEYS`; a missing key or None is an absent term:

    - ``"photometric"``: [B, 1, H, W] per-pixel L_ph of the student at *full*
      resolution, computed from disp_s upsampled to H x W (Monodepth2 /
      ManyDepth), e.g. :func:`min_reprojection` or the automask's minimum.
    - ``"valid"``: [B, 1, H, W] bool pixels kept by automasking at this scale
      (for ManyDepth's multi-frame network: its consistency mask instead).
    - ``"smoothness"``: :func:`smoothness_loss` of disp_s (mean-normalised
      inside) against the colour image at scale s, *unweighted*: the
      ``smoothness_weight / 2**s`` is applied here (not
      :func:`smoothness_term`, which would weight it twice).
    - ``"distillation"``: scalar L_c of this scale: :func:`distillation_loss`
      (or :func:`robust_distillation_loss`) of the student's depth from
      disp_s upsampled to H x W against the teacher's full-resolution depth;
      a number such as 0.0 is allowed.
    - ``"teacher_photometric"``, ``"teacher_valid"``, ``"teacher_smoothness"``:
      the same for the teacher. The single-scale HRNet teacher gives them at
      scale 0 only; a multi-scale (ResNet-18) teacher at every scale.

    ``inconsistency_mask`` [B, 1, H, W] bool M_i (full resolution, shared by
    all scales since every photometric map is at full resolution) removes
    dynamic pixels from both photometric terms.

    Computes, for each of the five terms of :func:`total_loss`, the mean over
    the scales at which it is present, and returns their sum:
    ``total = sum_term mean_{s: term present} term_s``. When every term is
    present at every scale this is ManyDepth's
    ``(1 / num_scales) sum_s (total_loss at scale s)``, the student's and the
    teacher's averages added; a teacher present at scale 0 only keeps weight
    1, as a single-scale Monodepth2 network trained alone.

    What the paper leaves open, and what is chosen here:
    the paper's Eq. 17 has no scales; ManyDepth's 4-scale averaging is
    followed, with smoothness weight ``1e-3 / 2**s`` (Monodepth2's); the
    single-scale teacher's full-resolution depth is the distillation target
    of every student scale (ManyDepth's teacher has one depth per scale);
    L_c is averaged over pixels, not summed as Eqs. 14 and 16 write, so its
    weight does not depend on the image size (ManyDepth's ``.mean()``).

    Returns:
        (total, terms): the 0-d loss, and the five terms (:data:`TERM_NAMES`),
        each averaged over the scales where present, 0-d, detached, for
        logging (0 where absent at every scale).
    """
    return _multi_scale_total("multi_scale_total", per_scale, inconsistency_mask, smoothness_weight)


def _multi_scale_total(where, per_scale, inconsistency_mask, smoothness_weight):
    """:func:`multi_scale_total`, its errors naming ``where``."""
    if len(per_scale) == 0:
        raise ValueError(f"{where}: argument 'per_scale' must hold at least one scale, got 0")
    for scale, entry in enumerate(per_scale):
        unknown = set(entry) - set(SCALE_KEYS)
        if unknown:
            raise ValueError(
                f"{where}: per_scale[{scale}] has unknown keys {sorted(unknown)}; "
                f"expected some of {list(SCALE_KEYS)}"
            )
    # Numbers (e.g. L_c = 0.0) take the dtype and device of the first tensor of any scale.
    like = _reference_tensor(
        where,
        (entry.get(k) for entry in per_scale for k in SCALE_KEYS if not k.endswith("valid")),
    )
    per_term = {name: [] for name in TERM_NAMES}
    full_shape = None
    for scale, entry in enumerate(per_scale):
        for key in ("photometric", "teacher_photometric"):
            value = entry.get(key)
            if value is None:
                continue
            # Every scale's photometric map is at full resolution (disp upsampled).
            full_shape = value.shape if full_shape is None else full_shape
            if value.shape != full_shape:
                raise ValueError(
                    f"{where}: argument 'per_scale[{scale}][{key!r}]' must have the full-"
                    f"resolution shape {list(full_shape)} of the other maps, "
                    f"got {list(value.shape)}"
                )
        smoothness, teacher_smoothness = (
            None if entry.get(key) is None else entry[key] / 2**scale
            for key in ("smoothness", "teacher_smoothness")
        )
        terms = _loss_terms(
            f"{where} (scale {scale})",
            entry.get("photometric"),
            smoothness,
            entry.get("teacher_photometric"),
            teacher_smoothness,
            entry.get("distillation"),
            inconsistency_mask,
            entry.get("valid"),
            entry.get("teacher_valid"),
            smoothness_weight,
            like,
        )
        for name, value in terms.items():
            if value is not None:
                per_term[name].append(value)
    averaged = {
        name: sum(values[1:], values[0]) / len(values) if values else None
        for name, values in per_term.items()
    }
    present = [value for value in averaged.values() if value is not None]
    total = sum(present[1:], present[0])
    return total, _detached_terms(averaged, total)
