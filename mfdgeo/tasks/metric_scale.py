"""Metric depth from the camera's height above the road: the scale of one
prediction (:func:`camera_height_scale`) and the evaluation of a test set
with it (:func:`score_camera_height`, ``mfdgeo.cli.evaluate --camera_height``).

Self-supervised monocular depth is known up to a scale. The camera's height
above the road is a metric length that every frame of a driving sequence
shows: fit the road plane in the predicted depth (the plane fit of the
ground mask M_g, :func:`mfdgeo.masks.fit_ground_plane`, reused as it is) and
scale the depth so that the camera stands ``camera_height`` above it:
``scale = camera_height / plane.height``.

Shapes as in :mod:`mfdgeo.masks`: depth [B, 1, H, W], intrinsics [B, 3, 3],
[B, 4, 4] or one [3, 3] / [4, 4] for the batch, at the depth's resolution.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from mfdgeo.engine.inference import MAX_DEPTH, MIN_DEPTH, EvalSet, score
from mfdgeo.masks import (
    UP,
    GroundPlane,
    backproject,
    fallback_planes,
    fit_ground_plane,
    ground_candidates,
)
from mfdgeo.metrics import evaluate_depth

# The candidate pixels (ground_candidates): every other pixel of the bottom 35 % of the rows and
# the central 80 % of the columns. The road is the lowest surface in view: the lowest rows see it
# nearest, where it fills the view and its depth is the most precise (depth errors grow with
# distance). The band starts 15 % of the height below a level camera's horizon (the middle
# row): 21 m ahead at KITTI's fy = 1.92 H and 1.65 m, and still below the horizon with the
# camera pitched up by 4.5 degrees. Higher rows see far road, where a small depth error moves a
# point far, among facades and the cars ahead; the side columns see kerbs, parked cars and
# facades more than road. What in the band is not road (car backs, a wall) the fit's
# orientation prior rejects. On the full preset's val split, keeping only true road pixels
# (from the ground truth) did not bring the scale nearer s_gt (docs/results.md).
LOWER_FRACTION = 0.35
# RANSAC fits per image, each with its own seed: the median height of their planes. On a
# predicted road, which is not quite a plane, the refined plane depends on the hypothesis RANSAC
# starts from: on the full preset's val split one fit's height moved by 0.8 % (median) and up to
# 3 % from seed to seed, the median of 5 by 0.4 % (for 5 times 1.5 ms at 64 x 192).
FITS = 5


class MetricScale(NamedTuple):
    """One image's camera-height scale: ``scale`` multiplies its depth into
    metres, None where no ground was found (``plane.source`` "nominal": no
    plausible road and no fallback); ``plane`` the road plane in the
    depth's own units (``plane.source`` "fit", or "fallback" where the
    caller's fallback plane stood in)."""

    scale: float | None
    plane: GroundPlane


def _check(depth, K, camera_height) -> torch.Tensor:
    """K as [B, 3, 3], after the arguments are checked."""
    if not isinstance(depth, torch.Tensor) or depth.dim() != 4 or depth.shape[1] != 1:
        shape = list(depth.shape) if hasattr(depth, "shape") else type(depth).__name__
        raise ValueError(f"camera_height_scale: 'depth' must be a tensor [B, 1, H, W], got {shape}")
    B = depth.shape[0]
    if (
        not isinstance(K, torch.Tensor)
        or K.shape[-2:] not in ((3, 3), (4, 4))
        or K.dim() not in (2, 3)
        or (K.dim() == 3 and K.shape[0] != B)
    ):
        shape = list(K.shape) if hasattr(K, "shape") else type(K).__name__
        raise ValueError(
            f"camera_height_scale: 'K' must be [B, 3, 3], [B, 4, 4], [3, 3] or [4, 4] with "
            f"B = {B}, got {shape}"
        )
    if isinstance(camera_height, bool) or not isinstance(camera_height, (int, float)):
        raise ValueError(
            f"camera_height_scale: 'camera_height' must be a number of metres, got "
            f"{type(camera_height).__name__}"
        )
    if not (math.isfinite(camera_height) and camera_height > 0):
        raise ValueError(
            f"camera_height_scale: 'camera_height' must be positive and finite, got {camera_height}"
        )
    return K[..., :3, :3].expand(B, 3, 3)


def camera_height_scale(
    depth: torch.Tensor,
    K: torch.Tensor,
    camera_height: float,
    *,
    fallback=None,
    lower_fraction: float = LOWER_FRACTION,
    fits: int = FITS,
) -> list[MetricScale]:
    """Per image of ``depth`` [B, 1, H, W], the factor that makes it metric
    given the camera's height above the road in metres, and the road plane
    it comes from (:class:`MetricScale`). ``K``: the intrinsics at the
    depth's resolution ([B, 3, 3], [B, 4, 4], or [3, 3] / [4, 4] for all).

    The plane is :func:`mfdgeo.masks.fit_ground_plane` fitted to the
    :func:`mfdgeo.masks.ground_candidates` of the image (its lower
    ``lower_fraction`` of the rows, see ``LOWER_FRACTION``), pixels whose
    depth is not positive and finite left out. The fit's orientation prior
    (a normal within 30 degrees of up, the plane below the camera) keeps
    vertical surfaces out, and its support threshold (a fifth of the
    candidates) says when there is no road: then ``scale`` is None, unless
    ``fallback`` stands in. ``fits`` fits with seeds 0, 1, ... are made, and
    the plane of median height among them is taken (see ``FITS``); a road
    is found when most of them find one. Deterministic.

    ``fallback``: for a sequence, the previous frame's plane (a GroundPlane,
    or one per image, None entries allowed): where a frame shows no road its
    plane is taken instead (``plane.source`` "fallback"), which gives the
    previous scale as long as the network's scale holds from frame to frame.
    Passing each result's plane on to the next frame is always right: a
    "nominal" plane (no road, no fallback) is never used as a fallback.

    ValueError naming the argument for a ``depth`` that is not [B, 1, H, W],
    ``K`` of another shape or batch, a ``camera_height`` that is not a
    positive finite number, ``fallback`` of another length than B, or
    ``fits`` < 1."""
    K = _check(depth, K, camera_height)
    if isinstance(fits, bool) or not isinstance(fits, int) or fits < 1:
        raise ValueError(f"camera_height_scale: 'fits' must be an integer >= 1, got {fits!r}")
    fallback = fallback_planes(fallback, depth.shape[0], "camera_height_scale")
    depth = depth.detach().to(torch.float64)
    # Depth that is not positive and finite would back-project onto the camera (0) or
    # nowhere: NaN points, which the fit drops.
    points = backproject(depth.nan_to_num(0.0), K.to(depth.device))
    valid = (depth > 0) & torch.isfinite(depth)
    points = torch.where(valid, points, torch.full_like(points, float("nan")))
    out = []
    for p, f in zip(points, fallback, strict=True):
        f = None if f is None or f.source == "nominal" else f
        candidates = ground_candidates(p.cpu(), lower_fraction)
        candidates = candidates[torch.isfinite(candidates).all(dim=1)]
        if candidates.shape[0] >= 3:
            plane = _median_plane(candidates, f, fits)
        elif f is not None:  # too few points to fit: as a frame without road
            plane = GroundPlane(f.normal, f.height, 0, "fallback")
        else:
            plane = GroundPlane(torch.tensor(UP, dtype=torch.float64), math.nan, 0, "nominal")
        found = plane.source != "nominal" and plane.height > 0
        out.append(MetricScale(camera_height / plane.height if found else None, plane))
    return out


def _median_plane(candidates: torch.Tensor, fallback, fits: int) -> GroundPlane:
    """The fitted plane of median height among ``fits`` seeds' fits where
    most of them fit one, else the fit's fallback plane."""
    planes = [fit_ground_plane(candidates, seed=seed, fallback=fallback) for seed in range(fits)]
    fitted = sorted((p for p in planes if p.source == "fit"), key=lambda p: p.height)
    if 2 * len(fitted) > fits:
        return fitted[len(fitted) // 2]
    return next(p for p in planes if p.source != "fit")


def dataset_intrinsics(dataset) -> torch.Tensor:
    """("K", 0) of every item of an evaluation dataset, [N, 4, 4] at its
    resolution (the networks'), as its items carry it, without loading their
    images (:meth:`mfdgeo.data.base.FrameDataset.pixel_intrinsics`)."""
    return torch.stack(
        [dataset.pixel_intrinsics(dataset.normalized_intrinsics_at(i)) for i in range(len(dataset))]
    )


def score_camera_height(
    test_set: EvalSet, depths, camera_height: float, *, batch_size: int = 16
) -> dict:
    """:func:`mfdgeo.engine.inference.score` of ``depths`` [N, h, w] (at the
    test set's resolution) with each image scaled by its camera-height scale
    instead of the ground truth's median ratio.

    An image that shows no road (scale None) takes the median of the other
    images' scales: one camera and one network give one scale up to the
    network's own variation, a sequence would carry the previous frame's
    (``fallback``); no ground truth is used either way, every image is
    scored, and the metrics compare with median scaling's image for image.
    A ValueError when no image shows a road.

    Adds to score's dict: ``camera_height``; per image ``camera_scales``
    (the scale applied), ``gt_ratios`` (s_gt = median(gt) / median(pred)
    over the evaluated pixels, what median scaling applies; None without
    ground truth) and ``scale_errors`` (|s / s_gt - 1|, None where no road
    or no ground truth); ``scale_error_median`` and ``scale_error_p90`` over
    those, ``scale_error_images`` how many; ``no_ground`` (count),
    ``no_ground_indices`` and ``no_ground_scale`` (the median stood in, None
    if none was needed). ``ratio_median`` / ``ratio_std`` are of the scales
    applied, as median scaling reports its ratios."""
    depths = np.asarray(depths, dtype=np.float32)
    if depths.ndim != 3 or len(depths) != len(test_set.gt_depths):
        raise ValueError(
            f"score_camera_height: 'depths' must be [N, h, w] with N = "
            f"{len(test_set.gt_depths)} test images, got {list(depths.shape)}"
        )
    K = dataset_intrinsics(test_set.dataset)
    found = []
    for start in range(0, len(depths), batch_size):
        chunk = torch.from_numpy(depths[start : start + batch_size])[:, None]
        found += camera_height_scale(chunk, K[start : start + batch_size], camera_height)
    scales = [f.scale for f in found]
    missing = [i for i, s in enumerate(scales) if s is None]
    if len(missing) == len(scales):
        raise ValueError(
            f"--camera_height: none of the {len(scales)} test images shows a road plane in its "
            "predicted depth: no camera-height scale"
        )
    stand_in = float(np.median([s for s in scales if s is not None])) if missing else None
    applied = np.array([stand_in if s is None else s for s in scales])
    results = score(test_set, depths * applied[:, None, None].astype(np.float32), False, 1.0)
    gt_ratios, errors = [], []
    for i, s in enumerate(scales):
        _, ratio = evaluate_depth(
            test_set.gt_depths[i],
            depths[i],
            min_depth=MIN_DEPTH,
            max_depth=MAX_DEPTH,
            crop=test_set.crop,
        )
        gt_ratios.append(ratio)
        errors.append(None if s is None or ratio is None else abs(s / ratio - 1))
    measured = [e for e in errors if e is not None]
    return {
        **results,
        "camera_height": float(camera_height),
        "camera_scales": applied.tolist(),
        "gt_ratios": gt_ratios,
        "scale_errors": errors,
        "scale_error_median": float(np.median(measured)) if measured else None,
        "scale_error_p90": float(np.percentile(measured, 90)) if measured else None,
        "scale_error_images": len(measured),
        "no_ground": len(missing),
        "no_ground_indices": missing,
        "no_ground_scale": stand_in,
        "ratio_median": float(np.median(applied)),
        "ratio_std": float(np.std(applied / np.median(applied))),
    }
