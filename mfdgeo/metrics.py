"""Eigen depth metrics and the evaluation protocol of Monodepth2 / ManyDepth.

The paper's appendix (Sec. A) prints AbsRel and SqRel correctly but misprints
two formulas: its RMSE, ``1/N sum sqrt((D - D_gt)^2)``, is the mean absolute
error, and its RMSE log, ``1/N sum sqrt((log D - log D_gt)^2)``, the mean
absolute log error (the root must be taken of the mean, not of each term).
These are the standard Eigen definitions, which produced every published
number (Monodepth2's and ManyDepth's ``compute_errors``), per image:

- abs_rel = mean(|gt - pred| / gt)
- sq_rel = mean((gt - pred)^2 / gt)
- rmse = sqrt(mean((gt - pred)^2))
- rmse_log = sqrt(mean((log gt - log pred)^2))
- a_k = mean(max(gt / pred, pred / gt) < 1.25^k), k = 1, 2, 3
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# Garg / Eigen crop, as fractions of the ground truth's height and width.
EIGEN_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


def _as_float64(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def compute_errors(gt, pred) -> dict:
    """The seven Eigen metrics of valid pixels: 1-D ``gt`` and ``pred`` (arrays
    or tensors) of positive depths -> dict ``abs_rel, sq_rel, rmse, rmse_log,
    a1, a2, a3`` of floats."""
    gt, pred = _as_float64(gt), _as_float64(pred)
    if gt.shape != pred.shape or gt.size == 0:
        raise ValueError(
            f"compute_errors: 'gt' and 'pred' must be non-empty and of one length, "
            f"got {gt.size} and {pred.size}"
        )
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def eigen_crop_mask(height: int, width: int) -> np.ndarray:
    """[H, W] bool: the Garg / Eigen crop of the KITTI Eigen split."""
    top, bottom, left, right = EIGEN_CROP
    mask = np.zeros((height, width), dtype=bool)
    mask[int(top * height) : int(bottom * height), int(left * width) : int(right * width)] = True
    return mask


def cityscapes_crop_mask(height: int, width: int) -> np.ndarray:
    """ManyDepth's Cityscapes evaluation crop ("A" crop) of the ground truth
    with its bottom quarter already removed (768 x 2048): rows 256 onwards,
    columns 192 to 1856, scaled to other sizes."""
    mask = np.zeros((height, width), dtype=bool)
    top = int(round(256 * height / 768))
    left, right = int(round(192 * width / 2048)), int(round(1856 * width / 2048))
    mask[top:, left:right] = True
    return mask


def resize_depth(pred_depth, height: int, width: int) -> np.ndarray:
    """Prediction [h, w] -> [height, width], resized bilinearly in inverse
    depth (the protocol resizes the network's disparity, then inverts)."""
    disp = 1.0 / torch.as_tensor(np.asarray(pred_depth, dtype=np.float64))
    disp = F.interpolate(
        disp[None, None], size=(height, width), mode="bilinear", align_corners=False
    )
    return (1.0 / disp[0, 0]).numpy()


def evaluated_pixels(
    gt_depth, *, min_depth: float = 1e-3, max_depth: float = 80.0, crop: str | None = "eigen"
) -> np.ndarray:
    """[H, W] bool: the pixels of ground truth [H, W] that the protocol scores
    (depth in (min_depth, max_depth), inside the crop; NaN is never scored)."""
    gt = np.asarray(gt_depth)
    H, W = gt.shape
    mask = (gt > min_depth) & (gt < max_depth)
    if crop == "eigen":
        mask &= eigen_crop_mask(H, W)
    elif crop == "cityscapes":
        mask &= cityscapes_crop_mask(H, W)
    elif crop is not None:
        raise ValueError(
            f"evaluate_depth: argument 'crop' must be 'eigen', 'cityscapes' or None, got {crop!r}"
        )
    return mask


def evaluate_depth(
    gt_depth,
    pred_depth,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    crop: str | None = "eigen",
    median_scaling: bool = True,
    fixed_scale: float | None = None,
    region_mask=None,
):
    """One image by the protocol of the field.

    Args:
        gt_depth: [H, W] ground truth (0 where none).
        pred_depth: [h, w] predicted depth at any resolution; resized to
            [H, W] through inverse depth.
        crop: ``"eigen"`` (Garg crop of the KITTI Eigen split), ``"cityscapes"``
            (ManyDepth's crop of the cropped 768-row ground truth) or None.
        median_scaling: scale the prediction by median(gt) / median(pred) over
            the evaluated pixels (monocular methods); otherwise ``fixed_scale``
            (e.g. 5.4 for stereo-trained models) or none.
        region_mask: optional [H, W] bool, e.g. dynamic objects only.

    Returns:
        (errors, ratio): the metrics dict of :func:`compute_errors` and the
        scale applied, or (None, None) when no pixel is evaluated.
    """
    gt = np.asarray(gt_depth.detach().cpu() if isinstance(gt_depth, torch.Tensor) else gt_depth)
    gt = gt.astype(np.float64)
    H, W = gt.shape
    pred = resize_depth(
        pred_depth.detach().cpu() if isinstance(pred_depth, torch.Tensor) else pred_depth, H, W
    )
    mask = evaluated_pixels(gt, min_depth=min_depth, max_depth=max_depth, crop=crop)
    if region_mask is not None:
        mask &= np.asarray(region_mask, dtype=bool)
    if not mask.any():
        return None, None
    gt, pred = gt[mask], pred[mask]
    if median_scaling:
        ratio = float(np.median(gt) / np.median(pred))
    else:
        ratio = 1.0 if fixed_scale is None else float(fixed_scale)
    pred = np.clip(pred * ratio, min_depth, max_depth)
    return compute_errors(gt, pred), ratio


# Score prefixes: the full image, its regions with the image's scale, and
# each region scaled on its own (see evaluate_dataset()).
REGIONS = ("", "dynamic_", "static_", "dynamic_region_scaled_", "static_region_scaled_")


def evaluate_dataset(
    gt_depths,
    pred_depths,
    dynamic_masks=None,
    *,
    crop: str | None = "eigen",
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    median_scaling: bool = True,
    fixed_scale: float | None = None,
) -> dict:
    """Mean metrics over images (each weighs the same, as ManyDepth), each
    image by :func:`evaluate_depth`: the seven metric names, ``images`` (with
    a pixel to evaluate), ``skipped`` (without one) and ``skipped_indices``
    (theirs, in order), ``ratio_median``,
    ``ratio_std`` (of ratios / median) and, with
    ``dynamic_masks`` ([H, W] bool per image), the same metrics and
    ``images`` for its regions:

    - ``dynamic_`` (inside the masks) and ``static_`` (outside), with the
      *image's* scale: the prediction is median-scaled over the whole
      evaluated image, as the Eigen protocol scales it, then scored inside
      the region. A network that puts a moving car at the wrong depth
      relative to the road around it is penalised there (Table 4's metric).
    - ``dynamic_region_scaled_`` and ``static_region_scaled_``: each region
      median-scaled on its own. That cancels a per-object scale error, the
      very error M_i exists for: a constant depth map scores well there.

    Without median scaling every region uses ``fixed_scale`` (None: 1). Images without
    a pixel in a region are left out of that region's mean; a region no image
    has gets None metrics."""
    if len(gt_depths) != len(pred_depths):
        raise ValueError(
            f"evaluate_dataset: {len(gt_depths)} ground-truth maps for {len(pred_depths)} "
            "predictions"
        )
    regions = REGIONS if dynamic_masks is not None else ("",)
    found = {prefix: ([], []) for prefix in regions}
    skipped = []
    for i in range(len(gt_depths)):
        gt, mask = gt_depths[i], None
        if dynamic_masks is not None:
            mask = np.asarray(dynamic_masks[i], dtype=bool)
            if mask.shape != gt.shape:
                raise ValueError(
                    f"dynamic mask {i} is {mask.shape[0]}x{mask.shape[1]}, its ground truth "
                    f"{gt.shape[0]}x{gt.shape[1]}"
                )
        image_ratio = None
        for prefix in regions:
            region = None if prefix == "" else mask if prefix.startswith("dynamic") else ~mask
            image_scaled = median_scaling and prefix in ("dynamic_", "static_")
            if image_scaled and image_ratio is None:
                break  # no pixel in the image: none in its regions
            errors, ratio = evaluate_depth(
                gt,
                pred_depths[i],
                min_depth=min_depth,
                max_depth=max_depth,
                crop=crop,
                median_scaling=median_scaling and not image_scaled,
                fixed_scale=image_ratio if image_scaled else fixed_scale,
                region_mask=region,
            )
            if prefix == "":
                image_ratio = ratio
                if errors is None:
                    skipped.append(i)
            if errors is not None:
                found[prefix][0].append(errors)
                found[prefix][1].append(ratio)
    if not found[""][0]:
        raise ValueError("evaluate_dataset: no image has a ground-truth pixel to evaluate")
    results = {}
    for prefix, (errors, ratios) in found.items():
        for name in METRIC_NAMES:
            results[prefix + name] = float(np.mean([e[name] for e in errors])) if errors else None
        results[prefix + "images"] = len(errors)
        if prefix == "":
            results["skipped"] = len(skipped)
            results["skipped_indices"] = skipped
            results["ratio_median"] = float(np.median(ratios))
            results["ratio_std"] = float(np.std(np.asarray(ratios) / np.median(ratios)))
    return results


def format_metrics(errors: dict) -> str:
    """The paper's 7-column table: a header row and a row of values."""
    header = " | ".join(
        f"{name:>8}"
        for name in ("AbsRel", "SqRel", "RMSE", "RMSElog", "d<1.25", "d<1.25^2", "d<1.25^3")
    )
    values = " | ".join(f"{errors[name]:8.3f}" for name in METRIC_NAMES)
    return f"{header}\n{values}"
