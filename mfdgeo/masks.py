"""Masks of the paper (Sec. 3.3.2 and 3.4): the depth inconsistency mask with
its ground-plane test, the robust distillation mask, ManyDepth's consistency
mask for comparison, and mask quality (their storage:
``mfdgeo.data.mask_store``).

Shapes: depth maps [B, 1, H, W], masks bool [B, 1, H, W], intrinsics [B, 3, 3]
(or [3, 3], or 4 x 4 with the top-left 3 x 3 used). Camera frame: x right,
y down, z forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .geometry import camera_rays

ALIGNMENTS = ("mode", "median")


def _log_ratio_mode(log_ratio: torch.Tensor, bin_width: float, window: float) -> torch.Tensor:
    """The mode of 1-D ``log_ratio`` (finite values): the peak of its histogram
    (``bin_width`` bins, smoothed over 5), refined by moving it to the median
    of the values within ``window`` of it until it settles (a windowed
    median is unbiased only once centred on a symmetric peak)."""
    lo, hi = torch.quantile(log_ratio, torch.tensor([0.01, 0.99], dtype=log_ratio.dtype))
    bins = max(1, int(math.ceil(float(hi - lo) / bin_width)))
    counts = torch.histc(log_ratio, bins=bins, min=float(lo), max=float(lo) + bins * bin_width)
    smooth = torch.nn.functional.avg_pool1d(counts[None, None], 5, 1, 2, count_include_pad=False)
    peak = lo + (int(smooth.reshape(-1).argmax()) + 0.5) * bin_width
    for _ in range(20):
        near = log_ratio[(log_ratio - peak).abs() <= window]
        if not near.numel():
            break
        moved, peak = float((near.median() - peak).abs()), near.median()
        if moved < 1e-4:
            break
    return peak


def scale_align(
    depth: torch.Tensor,
    reference: torch.Tensor,
    mode: str = "mode",
    *,
    bin_width: float = 0.01,
    window: float = 0.1,
) -> torch.Tensor:
    """``depth`` scaled per image onto ``reference`` (the D_i* of the paper),
    [B, 1, H, W] each, over the pixels where both are positive and finite.

    ``"median"`` is the paper's "median value aligning": the ratio of the two
    medians. It breaks when many pixels move (a road full of traffic): their
    D_i is far off D_c, and the medians follow them (with ideal depths on the
    demo's traffic data, M_i's IoU fell from 0.993 to 0.698). ``"mode"`` (the default, a
    deviation from the paper) takes the scale where most pixels agree: the
    mode of log(reference / depth), as :func:`_log_ratio_mode` finds it, so
    the static majority, or even the largest static plurality, sets it."""
    if mode not in ALIGNMENTS:
        raise ValueError(f"scale_align: 'mode' must be one of {ALIGNMENTS}, got {mode!r}")
    ratios = []
    for d, r in zip(
        depth.reshape(depth.shape[0], -1), reference.reshape(depth.shape[0], -1), strict=True
    ):
        valid = (d > 0) & (r > 0) & torch.isfinite(d) & torch.isfinite(r)
        if not valid.any():
            ratios.append(d.new_tensor(1.0))
        elif mode == "median":
            ratios.append(r[valid].median() / d[valid].median())
        else:
            log_ratio = r[valid].double().log() - d[valid].double().log()
            ratios.append(_log_ratio_mode(log_ratio, bin_width, window).exp().to(d.dtype))
    return depth * torch.stack(ratios).reshape(-1, *([1] * (depth.dim() - 1)))


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points of every pixel, ``d K^-1 [u, v, 1]``:
    [B, 1, H, W] depth -> [B, 3, H, W]."""
    B, _, H, W = depth.shape
    K = K[..., :3, :3].to(depth.dtype).expand(B, 3, 3)
    return (camera_rays(torch.linalg.inv(K), H, W) * depth.reshape(B, 1, -1)).reshape(B, 3, H, W)


@dataclass
class GroundPlane:
    """A plane ``normal . X = -height`` in camera coordinates: ``normal`` is
    the unit normal pointing from the road towards the camera, ``height`` the
    camera's distance above the road (y_g of the paper), ``inliers`` how many
    of the given points lie on it, ``source`` where it came from: ``"fit"``
    (fitted to the points), ``"fallback"`` (the caller's fallback plane, e.g.
    the previous frame's) or ``"nominal"`` (level road, height from the data)."""

    normal: torch.Tensor  # [3]
    height: float
    inliers: int
    source: str = "fit"

    @property
    def fallback(self) -> bool:
        """True unless the plane was fitted to this frame's points."""
        return self.source != "fit"

    def height_above(self, points: torch.Tensor) -> torch.Tensor:
        """Signed height above the plane of [..., 3, ...] points with the
        coordinate axis at dim -3 (as backproject's output) or last."""
        if points.shape[-1] == 3:
            return points @ self.normal.to(points.dtype) + self.height
        n = self.normal.to(points.dtype).reshape(3, 1, 1)
        return (points * n).sum(dim=-3) + self.height


UP = (0.0, -1.0, 0.0)  # the camera's up axis (y points down): a level road's normal


def fit_ground_plane(
    points: torch.Tensor,
    iterations: int = 256,
    threshold: float | None = None,
    seed: int = 0,
    *,
    max_tilt: float = 30.0,
    min_inlier_fraction: float = 0.2,
    fallback: GroundPlane | None = None,
) -> GroundPlane:
    """Robust road-plane fit to [N, 3] camera-frame points, most of them on
    the road: RANSAC on triples, then least squares (the smallest principal
    axis) on the inliers, twice. No semantic labels are needed.

    Orientation prior: the plane must lie below the camera with its normal
    within ``max_tilt`` degrees of the up axis (0, -1, 0). RANSAC ignores
    hypotheses outside it, so a vehicle's back or a wall (normal ~90 degrees
    off) can never win, however many points it has. 30 degrees is far above
    what a road shows (slopes up to ~10 degrees plus a few degrees of camera
    pitch and roll) and far below a vertical surface.

    Falls back when no plausible road is seen: when the best hypothesis
    inside the prior has fewer than ``min_inlier_fraction`` of the points, or
    the refined plane leaves the prior or that support. The default 0.2 is
    well below the road's usual share of the candidates and above what a
    spurious level plane gathers (a horizontal band across a vehicle's back,
    about a tenth of the points when the vehicle fills the view). The fallback is
    ``fallback`` if given (e.g. the previous frame's plane; same depth scale
    assumed), else the nominal level road: normal (0, -1, 0) at the height
    of the lowest points, the 95th percentile of their y (the median of the
    lowest tenth). The road is the lowest visible surface, since whatever
    stands on it is above it; a high percentile rather than the maximum
    ignores a few spuriously far (hence too low) depths. The returned
    plane's ``source`` says which one it is.

    ``threshold`` is the inlier distance; by default 1 % of the points'
    median distance from the camera, since self-supervised depth has no
    metric scale. Deterministic for a seed.
    """
    if not 0 < max_tilt < 90 or not 0 <= min_inlier_fraction <= 1:
        raise ValueError(
            "fit_ground_plane: 'max_tilt' must be in (0, 90) degrees and 'min_inlier_fraction' "
            f"in [0, 1], got {max_tilt} and {min_inlier_fraction}"
        )
    if points.shape[-1] != 3:
        raise ValueError(f"fit_ground_plane: 'points' must be [N, 3], got {list(points.shape)}")
    points = points.detach().to(torch.float64).reshape(-1, 3)
    points = points[torch.isfinite(points).all(dim=1)]
    N = points.shape[0]
    if N < 3:
        raise ValueError(f"fit_ground_plane: need at least 3 finite points, got {N}")
    if threshold is None:
        threshold = 0.01 * points.norm(dim=1).median().item()
    up = torch.tensor(UP, dtype=torch.float64)
    min_cos, min_inliers = math.cos(math.radians(max_tilt)), min_inlier_fraction * N

    def plausible(normal, offset):  # oriented: camera on the positive side, plane below it
        return (normal @ up >= min_cos) & (offset > 0)

    g = torch.Generator().manual_seed(seed)
    triples = torch.randint(0, N, (iterations, 3), generator=g)
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = torch.linalg.cross(b - a, c - a)
    norms = normals.norm(dim=1, keepdim=True)
    usable = norms[:, 0] > 1e-12
    normals = normals / norms.clamp(min=1e-12)
    offsets = -(normals * a).sum(dim=1)  # n . X + offset = 0
    sign = torch.where(offsets < 0, -1.0, 1.0)  # orient: the camera (the origin) on n's side
    normals, offsets = normals * sign[:, None], offsets * sign
    distances = (points @ normals.T + offsets).abs()  # [N, iterations]
    counts = (distances < threshold).sum(dim=0) * (usable & plausible(normals, offsets))
    best = int(counts.argmax())
    if counts[best] >= max(min_inliers, 3):
        inliers = distances[:, best] < threshold
        for _ in range(2):  # refine: total least squares on the inliers, then re-select
            if inliers.sum() < 3:
                break
            subset = points[inliers]
            centre = subset.mean(dim=0)
            normal = torch.linalg.svd(subset - centre, full_matrices=False).Vh[-1]
            offset = -(normal @ centre)
            inliers = (points @ normal + offset).abs() < threshold
        if offset < 0:
            normal, offset = -normal, -offset
        if plausible(normal, offset) and inliers.sum() >= min_inliers:
            return GroundPlane(normal, float(offset), int(inliers.sum()), "fit")
    if fallback is not None:
        normal, height, source = fallback.normal.to(torch.float64), fallback.height, "fallback"
    else:
        normal, source = up, "nominal"
        height = float(torch.quantile(points[:, 1], 0.95))
    inliers = (points @ normal + height).abs() < threshold
    return GroundPlane(normal, float(height), int(inliers.sum()), source)


def ground_candidates(points: torch.Tensor, lower_fraction: float = 0.35, stride: int = 2):
    """The points of the lower part of the image, where the road is: [3, H, W]
    -> [N, 3] (every ``stride``-th pixel of the bottom ``lower_fraction`` rows,
    central 80 % of the columns)."""
    _, H, W = points.shape
    top = int(H * (1 - lower_fraction))
    left, right = int(0.1 * W), int(0.9 * W)
    return points[:, top::stride, left:right:stride].reshape(3, -1).T


def fallback_planes(fallback, B: int, caller: str) -> list:
    """A fallback plane for each of B frames: ``fallback`` None or one
    GroundPlane for all, or B of them (None entries allowed); ValueError
    naming ``caller`` for another number."""
    if fallback is None or isinstance(fallback, GroundPlane):
        return [fallback] * B
    if len(fallback) != B:
        raise ValueError(
            f"{caller}: 'fallback' must be a GroundPlane or B = {B} of them (None entries "
            f"allowed), got {len(fallback)}"
        )
    return list(fallback)


def ground_mask(depth, K, planes=None, margin: float = 0.0, fallback=None):
    """M_g = [-y_g < Y < y_g]: pixels between the road and y_g above the
    camera, i.e. at heights in (margin * y_g, 2 y_g) above the road plane.

    The default, margin 0, is the paper's band. A margin (0.1 = 16 cm at
    KITTI's 1.65 m) keeps road pixels, which lie on the band's lower edge
    and fall in or out of it by D_c's noise, out of M_g, but it also drops
    the bottom of everything standing on the road: on synthetic drives
    (benchmarks/ground_band.py, D_c = ground truth, frames with a correct
    plane) margin 0.1 cut M_g's recall of moving pixels from 1.00 to 0.96
    and M_i's IoU from 0.76 to 0.74, for 0.5 points of M_i precision gained.

    depth [B, 1, H, W], K [B, 3, 3] or [3, 3]. ``planes``: B GroundPlanes
    to reuse instead of fitting. ``fallback``: a GroundPlane, or B of them
    (None entries allowed), used where a frame shows no plausible road (see
    :func:`fit_ground_plane`); a caller going through a sequence passes the
    previous frame's planes. Returns (mask bool [B, 1, H, W], B planes)."""
    points = backproject(depth, K)
    B = points.shape[0]
    if planes is None:
        fallback = fallback_planes(fallback, B, "ground_mask")
        planes = [
            fit_ground_plane(ground_candidates(p), fallback=f)
            for p, f in zip(points, fallback, strict=True)
        ]
    elif len(planes) != B:
        raise ValueError(f"ground_mask: 'planes' must hold B = {B} planes, got {len(planes)}")
    masks = []
    for plane, p in zip(planes, points, strict=True):
        height = plane.height_above(p)
        masks.append((height > margin * plane.height) & (height < 2 * plane.height))
    return torch.stack(masks)[:, None], planes


@dataclass
class InconsistencyMasks:
    """The depth inconsistency mask M_i = (M_o or M_u) and M_g, with its parts."""

    inconsistent: torch.Tensor  # M_i
    over: torch.Tensor  # M_o = [D_i* > alpha D_c]
    under: torch.Tensor  # M_u = [D_i* < beta D_c]
    ground: torch.Tensor  # M_g
    aligned: torch.Tensor  # D_i*, D_i scale-aligned to D_c
    planes: list


def depth_inconsistency_mask(
    inconsistent_depth,
    consistent_depth,
    K,
    alpha: float = 2.0,
    beta: float = 0.85,
    planes=None,
    margin: float = 0.0,
    fallback=None,
    alignment: str = "mode",
) -> InconsistencyMasks:
    """Sec. 3.3.2: where the multi-frame depth D_i, scale-aligned to the
    single-frame depth D_c (:func:`scale_align`: ``alignment`` "mode", the
    default, or the paper's "median"), over-estimates (> alpha D_c) or
    under-estimates (< beta D_c) it, kept only near the ground (M_g, from a
    road plane fitted to D_c; pass ``planes`` to reuse fits, ``fallback`` for
    frames without a plausible road, ``margin`` as in :func:`ground_mask`).
    All [B, 1, H, W]."""
    if inconsistent_depth.shape != consistent_depth.shape or inconsistent_depth.dim() != 4:
        raise ValueError(
            "depth_inconsistency_mask: 'inconsistent_depth' and 'consistent_depth' must both be "
            f"[B, 1, H, W], got {list(inconsistent_depth.shape)} and {list(consistent_depth.shape)}"
        )
    aligned = scale_align(inconsistent_depth.detach(), consistent_depth.detach(), alignment)
    over = aligned > alpha * consistent_depth
    under = aligned < beta * consistent_depth
    ground, planes = ground_mask(consistent_depth.detach(), K, planes, margin, fallback)
    return InconsistencyMasks((over | under) & ground, over, under, ground, aligned, planes)


def robust_mask(teacher_photometric, photometric) -> torch.Tensor:
    """M_r = [L_ph,s < L_ph]: the teacher reconstructs the pixel better."""
    return teacher_photometric.detach() < photometric.detach()


def manydepth_consistency_mask(cost_volume_depth, mono_depth, confidence=None) -> torch.Tensor:
    """ManyDepth's mask of pixels where the cost volume can be trusted: the
    lowest-cost depth and the single-frame depth agree within a factor of 2,
    ``max(D_cv / D_mono, D_mono / D_cv) < 2``, times the cost volume's
    confidence. Its complement is ManyDepth's inconsistency mask."""
    ratio = torch.maximum(cost_volume_depth / mono_depth, mono_depth / cost_volume_depth)
    agree = ratio.detach() < 2
    return agree if confidence is None else agree & confidence


def mask_quality(predicted: torch.Tensor, truth: torch.Tensor) -> dict:
    """Precision, recall and IoU of a bool mask against a ground-truth motion
    mask. Empty cases score 1 (no false positive, nothing missed, identical)."""
    predicted, truth = predicted.bool(), truth.bool()
    tp = int((predicted & truth).sum())
    fp = int((predicted & ~truth).sum())
    fn = int((~predicted & truth).sum())
    return {
        "precision": tp / (tp + fp) if tp + fp else 1.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
        "iou": tp / (tp + fp + fn) if tp + fp + fn else 1.0,
    }
