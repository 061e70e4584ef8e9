"""Where a multi-frame network's gain is lost, measured against the synthetic
data's truth (``poses.txt``, dense depth, motion masks): the library behind
``benchmarks/pose_accuracy.py`` and ``benchmarks/matching_ceiling.py``.

- :func:`pose_accuracy`: the pose net's T (frame k -> k-1) against the true
  one: rotation error, translation direction error, the scale of its
  translation against the truth (the networks' unit of length), and the
  absolute trajectory error over short snippets after aligning the first
  position and the scale, as Monodepth2's and ManyDepth's pose evaluation.
- :func:`matching_ceiling`: the plane sweep's lowest-cost depth with the
  true poses, on the network's own matching features (F_ms) and on the raw
  image, at the network's resolution and bins, beside the teacher's and the
  network's depth: if matching with perfect poses is no better than the
  teacher in the static regions, no training can make the multi-frame
  network better there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

import mfdgeo.ops as ops
from mfdgeo.data.loading import build_dataset
from mfdgeo.data.true_poses import read_poses, relative_pose
from mfdgeo.engine.networks import Networks, matching_poses, predict_depth
from mfdgeo.geometry import scale_intrinsics
from mfdgeo.models.multiframe import cost_volume_bins
from mfdgeo.tasks.evaluation import depth_change, load_test_set, score

SNIPPET = 5  # frames per ATE snippet, as Monodepth2's odometry evaluation


def _split_file(data_path, lines: str, split: str = "synthetic") -> Path:
    path = Path(data_path) / "splits" / split / f"{lines}_files.txt"
    if not path.is_file():
        raise FileNotFoundError(f"--data_path: no split file {path}")
    return path


def rotation_error_deg(R_pred: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """[N] angle in degrees of the rotation R_pred^T R_true ([N, 3, 3] each)."""
    relative = np.einsum("nji,njk->nik", R_pred, R_true)
    cos = (np.trace(relative, axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def direction_error_deg(t_pred: np.ndarray, t_true: np.ndarray) -> np.ndarray:
    """[N] angle in degrees between translations [N, 3] (NaN where either is zero)."""
    norms = np.linalg.norm(t_pred, axis=1) * np.linalg.norm(t_true, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("ni,ni->n", t_pred, t_true) / norms
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def trajectory(steps) -> np.ndarray:
    """[len(steps) + 1, 3] camera positions of a snippet in its first
    camera's frame, from ``steps`` T (frame k -> k-1), k = 1, 2, ...:
    camera k's pose is the product of the steps up to k."""
    pose, positions = np.eye(4), [np.zeros(3)]
    for T in steps:
        pose = pose @ T
        positions.append(pose[:3, 3].copy())
    return np.stack(positions)


def snippet_ate(true_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Monodepth2's ``compute_ate``: the predicted positions [N, 3] moved onto
    the first true one, scaled by least squares onto the truth, and the
    root of the summed squared error over N."""
    pred = pred_xyz + (true_xyz[0] - pred_xyz[0])
    denominator = float(np.sum(pred**2))
    scale = float(np.sum(true_xyz * pred)) / denominator if denominator > 0 else 0.0
    return float(np.sqrt(np.sum((pred * scale - true_xyz) ** 2)) / len(true_xyz))


def _summary(values: np.ndarray) -> dict:
    values = values[np.isfinite(values)]
    if not len(values):
        return {"median": None, "mean": None, "p90": None}
    return {
        "median": float(np.median(values)),
        "mean": float(np.mean(values)),
        "p90": float(np.percentile(values, 90)),
    }


@torch.no_grad()
def pose_accuracy(
    nets: Networks,
    data_path,
    lines: str = "val",
    *,
    snippet: int = SNIPPET,
    batch_size: int = 4,
    device="cpu",
    progress: bool = False,
) -> dict:
    """The pose net of ``nets`` on every line (frame k, its previous frame
    k - 1) of the synthetic data's ``lines`` split file, against the
    drive's poses.txt. Returns medians over frame pairs (``rotation_deg``,
    ``translation_direction_deg``), the distributions (median, mean, 90th
    percentile) of both and of the truth's own rotation and translation per
    frame (what there is to get right), the pose net's scale
    (``scale_median``: |t_pred| / |t_true| in network units per metre, and
    ``scale_spread``: the ratios' standard deviation over their median:
    what varies from pair to pair cannot be one depth unit), and the ATE
    (metres, after alignment) over every ``snippet`` consecutive frames."""
    if nets.pose is None:
        raise ValueError("pose_accuracy: these weights hold no pose net (pose_encoder.pth)")
    if snippet < 2:
        raise ValueError(f"pose_accuracy: argument 'snippet' must be >= 2, got {snippet}")
    path = _split_file(data_path, lines)
    dataset = build_dataset(
        "synthetic", data_path, path, nets.height, nets.width, frames=(0, -1), num_scales=1
    )
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False)
    predicted = []
    for batch in tqdm(loader, desc="poses", unit="batch", disable=not progress):
        frames = {f: batch[("color", f, 0)].to(device) for f in (0, -1)}
        predicted.append(matching_poses(nets.pose, frames, [-1])[:, 0].double().cpu().numpy())
    predicted = np.concatenate(predicted)
    drives, pred_steps, true_steps = {}, {}, {}
    for (folder, frame, _side), T in zip(dataset.entries, predicted, strict=True):
        if folder not in drives:
            drives[folder] = read_poses(data_path, folder)
        poses = drives[folder]
        if not 1 <= frame < len(poses):
            continue  # no previous frame (or a line beyond poses.txt)
        pred_steps[folder, frame] = T
        true_steps[folder, frame] = relative_pose(poses, frame, frame - 1)
    if not pred_steps:
        raise ValueError(f"pose_accuracy: no line of {path} has a previous frame")
    keys = list(pred_steps)
    pred = np.stack([pred_steps[k] for k in keys])
    true = np.stack([true_steps[k] for k in keys])
    rotation = rotation_error_deg(pred[:, :3, :3], true[:, :3, :3])
    direction = direction_error_deg(pred[:, :3, 3], true[:, :3, 3])
    true_norm = np.linalg.norm(true[:, :3, 3], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.linalg.norm(pred[:, :3, 3], axis=1) / true_norm
    ratio = ratio[np.isfinite(ratio)]
    ates = []
    for folder, start in keys:
        steps = [(folder, start + i) for i in range(1, snippet)]
        if all(s in pred_steps for s in steps):
            ates.append(
                snippet_ate(
                    trajectory([true_steps[s] for s in steps]),
                    trajectory([pred_steps[s] for s in steps]),
                )
            )
    scale_median = float(np.median(ratio)) if len(ratio) else None
    return {
        "data_path": str(data_path),
        "lines": lines,
        "pairs": len(keys),
        "rotation_deg": float(np.median(rotation)),
        "translation_direction_deg": float(np.nanmedian(direction)),
        "rotation_error": _summary(rotation),
        "translation_direction_error": _summary(direction),
        "true_rotation_deg": _summary(
            rotation_error_deg(np.tile(np.eye(3), (len(true), 1, 1)), true[:, :3, :3])
        ),
        "true_translation_m": _summary(true_norm),
        "scale_median": scale_median,
        "scale_spread": float(np.std(ratio) / scale_median) if scale_median else None,
        "snippet": snippet,
        "snippets": len(ates),
        "ate_mean_m": float(np.mean(ates)) if ates else None,
        "ate_std_m": float(np.std(ates)) if ates else None,
    }


# --- the matching ceiling -------------------------------------------------------


def lowest_cost_depth(target, source, K, T, bins, rules: str = "mfdgeo") -> torch.Tensor:
    """The plane sweep's lowest-cost depth [B, 1, h, w] of features
    ``target`` [B, C, h, w] against ``source`` [B, S, C, h, w] (``K`` [B, 3, 3]
    at their resolution, ``T`` [B, S, 4, 4], ``bins`` [B, D]), after the
    post-processing the network's cost volume gets."""
    cost, count = ops.cost_volume(target.float(), source.float(), K, T, bins, rules=rules)
    return ops.postprocess_cost_volume(cost, count, bins, rules=rules)[2]


# True-depth ranges (metres) of by_true_depth: near the camera, the bulk of
# the road and walls, and beyond.
DEPTH_EDGES = (0.0, 8.0, 16.0, 33.0, 80.0)


def by_true_depth(test_set, depths: np.ndarray, edges=DEPTH_EDGES) -> list[dict]:
    """The static-region AbsRel of ``depths`` [N, h, w] (each median-scaled
    over the image's static pixels with ground truth) in each range of true
    depth [edges[i], edges[i + 1]): [{"from", "to", "share" of those pixels,
    "abs_rel" (pixel mean; None without pixels)}]."""
    size = depths.shape[-2:]
    errors = [[] for _ in edges[:-1]]
    for i in range(len(depths)):
        gt = torch.as_tensor(np.asarray(test_set.gt_depths[i], dtype=np.float32))
        gt = F.interpolate(gt[None, None], size=size, mode="nearest")[0, 0].numpy()
        static = (gt > 0) & (gt < edges[-1])
        if test_set.dynamic_masks is not None:
            m = torch.as_tensor(np.asarray(test_set.dynamic_masks[i])).float()
            static &= F.interpolate(m[None, None], size=size, mode="nearest")[0, 0].numpy() <= 0.5
        if not static.any():
            continue
        d = depths[i] * (np.median(gt[static]) / np.median(depths[i][static]))
        error = np.abs(d - gt) / np.where(static, gt, 1.0)
        for j in range(len(edges) - 1):
            errors[j].append(error[static & (gt >= edges[j]) & (gt < edges[j + 1])])
    counts = [sum(len(e) for e in part) for part in errors]
    total = max(sum(counts), 1)
    return [
        {
            "from": edges[j],
            "to": edges[j + 1],
            "share": counts[j] / total,
            "abs_rel": float(np.concatenate(errors[j]).mean()) if counts[j] else None,
        }
        for j in range(len(edges) - 1)
    ]


def score_rows(test_set, depths: dict, size, result: dict) -> tuple[dict, dict]:
    """Each row's depths ``depths`` {row: [[B, 1, h, w], ...]} upsampled
    nearest to ``size``, scored by the evaluation's protocol (median-scaled
    per image); ``<row>_abs_rel``, ``_static_abs_rel`` and
    ``_dynamic_abs_rel`` go into ``result``. Returns ({row: the metrics},
    {row: depths [N, H, W]})."""
    rows, maps = {}, {}
    for row, parts in depths.items():
        depth = torch.cat([F.interpolate(d.float(), size=size, mode="nearest") for d in parts])
        maps[row] = depth[:, 0].cpu().numpy()
        rows[row] = score(test_set, maps[row], True, 1.0)
        for name in ("abs_rel", "static_abs_rel", "dynamic_abs_rel"):
            result[f"{row}_{name}"] = rows[row].get(name)
    return rows, maps


# The depths matching_ceiling scores, in the order of its table.
CEILING_ROWS = {
    "teacher": "the single-frame teacher",
    "network": "the multi-frame network, pose-net poses",
    "network_true_poses": "the multi-frame network, true poses",
    "network_zero_cost_volume": "the multi-frame network, cost volume zeroed",
    "features_pose_net": "lowest cost, the network's F_ms, pose-net poses",
    "features": "lowest cost, the network's F_ms, true poses",
    "image": "lowest cost, the image pooled to 1/4, true poses",
    "image_full_resolution": "lowest cost, the full-resolution image, true poses",
}


@torch.no_grad()
def matching_ceiling(
    nets: Networks,
    data_path,
    lines: str = "val",
    *,
    batch_size: int = 4,
    device="cpu",
    progress: bool = False,
) -> dict:
    """The depths of :data:`CEILING_ROWS` on the synthetic data's ``lines``
    (frame 0 matched against -1), each median-scaled per image and scored
    against the dense ground truth by the evaluation's protocol. The true
    poses are put in the networks' unit (:func:`truth_in_network_unit`) so
    that the network's bins (``min_depth_bin`` .. ``max_depth_bin`` x its
    ``max_bin_scale``, its binning and count) cover the same depths. Returns
    ``<row>_static_abs_rel`` (and ``_abs_rel``, ``_dynamic_abs_rel``) for
    every row, ``rows`` {row: the full metrics} and ``cost_volume_use``
    (:func:`mfdgeo.tasks.evaluation.depth_change` of the network's depth,
    with the true poses where it was trained with ``--matching_poses truth``,
    when its cost volume is zeroed: ~0 for a network that ignores it) and
    ``true_poses_change`` (the same between the pose net's and the true
    poses), and ``by_depth`` {row: :func:`by_true_depth`}."""
    if nets.depth is None or nets.pose is None or nets.teacher is None:
        raise ValueError(
            "matching_ceiling: needs a multi-frame run's weights (encoder.pth, pose and teacher)"
        )
    _split_file(data_path, lines)
    test_set = load_test_set(
        data_path, "synthetic", nets.height, nets.width, frames=(0, -1), lines=lines
    )
    if not test_set.dataset.load_true_poses:
        raise FileNotFoundError(f"--data_path: a drive of {lines}_files.txt has no poses.txt")
    loader = torch.utils.data.DataLoader(test_set.dataset, batch_size=batch_size, shuffle=False)
    net, rules = nets.depth, nets.depth.matching
    depths = {row: [] for row in CEILING_ROWS}
    for batch in tqdm(loader, desc="matching", unit="batch", disable=not progress):
        target = batch[("color", 0, 0)].to(device)
        source = batch[("color", -1, 0)].to(device)
        K = batch[("K", 0)].to(device)[:, :3, :3]
        true_poses = {-1: batch[("true_pose", -1)].to(device)}
        previous = {-1: source}
        outputs = {
            "teacher": predict_depth(nets, target, K, mode="teacher"),
            "network": predict_depth(nets, target, K, previous),
            "network_true_poses": predict_depth(nets, target, K, previous, true_poses=true_poses),
            "network_zero_cost_volume": predict_depth(
                nets, target, K, previous, mode="zero_cost_volume"
            ),
            "features_pose_net": predict_depth(nets, target, K, previous, mode="lowest_cost"),
        }
        for row, out in outputs.items():
            depths[row].append(out["depth"])
        T = outputs["network_true_poses"]["poses"]
        bins = cost_volume_bins(
            nets.min_depth_bin,
            nets.max_depth_bin * net.max_bin_scale,
            net.num_depth_bins,
            len(target),
            T.float(),
            net.binning,
        )
        features = net.texture_features(torch.cat([target, source]))[2].float()
        quarter = {
            "features": features,
            "image": F.avg_pool2d(torch.cat([target, source]), 4),
        }
        K_quarter = scale_intrinsics(K, 0.25)
        for row, both in quarter.items():
            t, s = both.chunk(2)
            depths[row].append(lowest_cost_depth(t, s[:, None], K_quarter, T, bins, rules))
        depths["image_full_resolution"].append(
            lowest_cost_depth(target, source[:, None], K, T, bins, rules)
        )
    size = (nets.height, nets.width)
    result = {"data_path": str(data_path), "lines": lines, "images": len(test_set.dataset)}
    rows, maps = score_rows(test_set, depths, size, result)
    result["settings"] = {
        "height": nets.height,
        "width": nets.width,
        "num_depth_bins": net.num_depth_bins,
        "binning": net.binning,
        "min_depth_bin": nets.min_depth_bin,
        "max_depth_bin": nets.max_depth_bin * net.max_bin_scale,
        "matching": rules,
    }
    # The network's own matching: with the truth where it was trained so.
    own = "network_true_poses" if nets.options.get("matching_poses") == "truth" else "network"
    result["cost_volume_use"] = depth_change(test_set, maps[own], maps["network_zero_cost_volume"])
    result["true_poses_change"] = depth_change(
        test_set, maps["network"], maps["network_true_poses"]
    )
    result["rows"] = rows
    result["by_depth"] = {row: by_true_depth(test_set, maps[row]) for row in maps}
    return result


# The depths image_ceiling scores: the image's plane sweep at two sizes.
IMAGE_ROWS = {
    "image": "lowest cost, the image pooled to 1/4, true poses",
    "image_full_resolution": "lowest cost, the full-resolution image, true poses",
}


@torch.no_grad()
def image_ceiling(
    data_path,
    lines: str = "val",
    *,
    height: int,
    width: int,
    min_depth: float,
    max_depth: float,
    num_bins: int = 32,
    binning: str = "linear",
    batch_size: int = 4,
    progress: bool = False,
) -> dict:
    """The matching ceiling without a network: the image's plane sweep with
    the true poses (metres) over ``num_bins`` bins from ``min_depth`` to
    ``max_depth`` metres, at ``height`` x ``width`` and pooled to 1/4 (the
    cost volume's size), scored as :func:`matching_ceiling` scores its rows:
    what matching can give at a size no run was trained at."""
    _split_file(data_path, lines)
    test_set = load_test_set(data_path, "synthetic", height, width, frames=(0, -1), lines=lines)
    if not test_set.dataset.load_true_poses:
        raise FileNotFoundError(f"--data_path: a drive of {lines}_files.txt has no poses.txt")
    loader = torch.utils.data.DataLoader(test_set.dataset, batch_size=batch_size, shuffle=False)
    depths = {row: [] for row in IMAGE_ROWS}
    for batch in tqdm(loader, desc="matching", unit="batch", disable=not progress):
        target, source = batch[("color", 0, 0)], batch[("color", -1, 0)]
        K, T = batch[("K", 0)][:, :3, :3], batch[("true_pose", -1)][:, None]
        bins = cost_volume_bins(min_depth, max_depth, num_bins, len(target), target, binning)
        quarter = F.avg_pool2d(torch.cat([target, source]), 4).chunk(2)
        depths["image"].append(
            lowest_cost_depth(quarter[0], quarter[1][:, None], scale_intrinsics(K, 0.25), T, bins)
        )
        depths["image_full_resolution"].append(
            lowest_cost_depth(target, source[:, None], K, T, bins)
        )
    result = {"data_path": str(data_path), "lines": lines, "images": len(test_set.dataset)}
    _, maps = score_rows(test_set, depths, (height, width), result)
    result["settings"] = {
        "height": height,
        "width": width,
        "num_depth_bins": num_bins,
        "binning": binning,
        "min_depth_bin": min_depth,
        "max_depth_bin": max_depth,
        "matching": "mfdgeo",
    }
    result["by_depth"] = {row: by_true_depth(test_set, maps[row]) for row in maps}
    return result
