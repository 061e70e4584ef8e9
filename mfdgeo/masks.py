"""Masks of the paper (Sec. 3.3.2 and 3.4): the depth inconsistency mask with
its ground-plane test, the robust distillation mask, ManyDepth's consistency
mask for comparison, compact storage, and mask quality.

Shapes: depth maps [B, 1, H, W], masks bool [B, 1, H, W], intrinsics [B, 3, 3]
(or [3, 3], or 4 x 4 with the top-left 3 x 3 used). Camera frame: x right,
y down, z forward.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from .ops.reference import pixel_grid


def median_align(depth: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``depth`` scaled per image so that its median equals ``reference``'s
    (the D_i* of the paper). [B, 1, H, W] each."""
    B = depth.shape[0]
    ratio = (
        reference.reshape(B, -1).median(dim=1).values / depth.reshape(B, -1).median(dim=1).values
    )
    return depth * ratio.reshape(B, 1, 1, 1)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points of every pixel, ``d K^-1 [u, v, 1]``:
    [B, 1, H, W] depth -> [B, 3, H, W]."""
    B, _, H, W = depth.shape
    K = K[..., :3, :3].to(depth.dtype).expand(B, 3, 3)
    pixels = pixel_grid(H, W, depth.dtype, depth.device)
    return (torch.linalg.inv(K) @ pixels * depth.reshape(B, 1, -1)).reshape(B, 3, H, W)


@dataclass
class GroundPlane:
    """A plane ``normal . X = -height`` in camera coordinates: ``normal`` is
    the unit normal pointing from the road towards the camera, ``height`` the
    camera's distance above the road (y_g of the paper), ``inliers`` how many
    of the fitted points lay on it."""

    normal: torch.Tensor  # [3]
    height: float
    inliers: int

    def height_above(self, points: torch.Tensor) -> torch.Tensor:
        """Signed height above the plane of [..., 3, ...] points with the
        coordinate axis at dim -3 (as backproject's output) or last."""
        if points.shape[-1] == 3:
            return points @ self.normal.to(points.dtype) + self.height
        n = self.normal.to(points.dtype).reshape(3, 1, 1)
        return (points * n).sum(dim=-3) + self.height


def fit_ground_plane(
    points: torch.Tensor,
    iterations: int = 256,
    threshold: float | None = None,
    seed: int = 0,
) -> GroundPlane:
    """Robust plane fit to [N, 3] points, most of them on the road: RANSAC on
    triples, then least squares (the smallest principal axis) on the inliers,
    twice. No semantic labels are needed.

    ``threshold`` is the inlier distance; by default 1 % of the points' median
    distance from the camera, since self-supervised depth has no metric scale.
    Deterministic for a seed.
    """
    points = points.detach().to(torch.float64).reshape(-1, 3)
    points = points[torch.isfinite(points).all(dim=1)]
    if points.shape[0] < 3:
        raise ValueError(f"fit_ground_plane: need at least 3 finite points, got {points.shape[0]}")
    if threshold is None:
        threshold = 0.01 * points.norm(dim=1).median().item()
    g = torch.Generator().manual_seed(seed)
    triples = torch.randint(0, points.shape[0], (iterations, 3), generator=g)
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = torch.linalg.cross(b - a, c - a)
    norms = normals.norm(dim=1, keepdim=True)
    usable = norms[:, 0] > 1e-12
    normals = normals / norms.clamp(min=1e-12)
    offsets = -(normals * a).sum(dim=1, keepdim=True)  # n . X + offset = 0
    distances = (points @ normals.T + offsets.T).abs()  # [N, iterations]
    counts = (distances < threshold).sum(dim=0) * usable
    best = int(counts.argmax())
    inliers = distances[:, best] < threshold
    normal, offset = normals[best], offsets[best, 0]
    for _ in range(2):  # refine: total least squares on the inliers, then re-select
        subset = points[inliers]
        centre = subset.mean(dim=0)
        normal = torch.linalg.svd(subset - centre, full_matrices=False).Vh[-1]
        offset = -(normal @ centre)
        inliers = (points @ normal + offset).abs() < threshold
    if offset < 0:  # orient: the camera (the origin) on the positive side
        normal, offset = -normal, -offset
    return GroundPlane(normal=normal, height=float(offset), inliers=int(inliers.sum()))


def ground_candidates(points: torch.Tensor, lower_fraction: float = 0.35, stride: int = 2):
    """The points of the lower part of the image, where the road is: [3, H, W]
    -> [N, 3] (every ``stride``-th pixel of the bottom ``lower_fraction`` rows,
    central 80 % of the columns)."""
    _, H, W = points.shape
    top = int(H * (1 - lower_fraction))
    left, right = int(0.1 * W), int(0.9 * W)
    return points[:, top::stride, left:right:stride].reshape(3, -1).T


def ground_mask(depth, K, planes=None, margin: float = 0.1):
    """M_g = [-y_g < Y < y_g]: pixels between the road and y_g above the
    camera, i.e. at heights in (margin * y_g, 2 y_g) above the fitted road
    plane. The margin (10 % of the camera height, 16 cm at KITTI's 1.65 m)
    excludes the road itself. Returns (mask [B, 1, H, W], planes)."""
    points = backproject(depth, K)
    if planes is None:
        planes = [fit_ground_plane(ground_candidates(p)) for p in points]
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
    aligned: torch.Tensor  # D_i*, D_i median-aligned to D_c
    planes: list


def depth_inconsistency_mask(
    inconsistent_depth, consistent_depth, K, alpha: float = 2.0, beta: float = 0.85, planes=None,
    margin: float = 0.1,
) -> InconsistencyMasks:  # fmt: skip
    """Sec. 3.3.2: where the multi-frame depth D_i, median-aligned to the
    single-frame depth D_c, over-estimates (> alpha D_c) or under-estimates
    (< beta D_c) it, kept only near the ground (M_g, from a road plane fitted
    to D_c; pass ``planes`` to reuse fits). All [B, 1, H, W]."""
    if inconsistent_depth.shape != consistent_depth.shape or inconsistent_depth.dim() != 4:
        raise ValueError(
            "depth_inconsistency_mask: 'inconsistent_depth' and 'consistent_depth' must both be "
            f"[B, 1, H, W], got {list(inconsistent_depth.shape)} and {list(consistent_depth.shape)}"
        )
    aligned = median_align(inconsistent_depth.detach(), consistent_depth.detach())
    over = aligned > alpha * consistent_depth
    under = aligned < beta * consistent_depth
    ground, planes = ground_mask(consistent_depth.detach(), K, planes, margin)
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


# --- compact storage: the paper names mask storage as its limitation -------


def save_packed_masks(path, masks, frame_ids) -> None:
    """Writes the bool masks of one sequence to ``path`` (.npz) at 1 bit per
    pixel: masks [N, H, W] (or [N, 1, H, W]), ``frame_ids`` N ints."""
    masks = torch.as_tensor(masks).bool()
    if masks.dim() == 4 and masks.shape[1] == 1:
        masks = masks[:, 0]
    if masks.dim() != 3 or masks.shape[0] != len(frame_ids):
        raise ValueError(
            f"save_packed_masks: 'masks' must be [N, H, W] with N = len(frame_ids) = "
            f"{len(frame_ids)}, got {list(masks.shape)}"
        )
    N, H, W = masks.shape
    bits = np.packbits(masks.reshape(N, H * W).cpu().numpy(), axis=1)
    tmp = f"{os.fspath(path)}.tmp.npz"
    np.savez_compressed(tmp, bits=bits, shape=np.array([H, W]), frame_ids=np.asarray(frame_ids))
    os.replace(tmp, path)  # never a half-written file under the real name


class PackedMasks:
    """Masks written by :func:`save_packed_masks`; ``masks[frame_id]`` is a
    bool [H, W] tensor, unpacked on access."""

    def __init__(self, path):
        with np.load(path) as data:
            self._bits = data["bits"]
            self.height, self.width = (int(x) for x in data["shape"])
            self.frame_ids = [int(x) for x in data["frame_ids"]]
        self._index = {frame: i for i, frame in enumerate(self.frame_ids)}

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __contains__(self, frame_id) -> bool:
        return int(frame_id) in self._index

    def __getitem__(self, frame_id) -> torch.Tensor:
        if int(frame_id) not in self._index:
            raise KeyError(f"no mask for frame {frame_id}")
        row = self._bits[self._index[int(frame_id)]]
        flat = np.unpackbits(row, count=self.height * self.width)
        return torch.from_numpy(flat.reshape(self.height, self.width).astype(bool))
