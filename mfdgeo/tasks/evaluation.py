"""Depth evaluation by ManyDepth's protocol, the library behind
``python -m mfdgeo.cli.evaluate``: the test splits with their ground truth
and protocol (:func:`load_test_set`), prediction over a test set
(:func:`predict`), the metrics with dynamic and static regions
(:func:`mfdgeo.metrics.evaluate_dataset`), with median scaling, a fixed scale
or the camera's height (:mod:`mfdgeo.tasks.metric_scale`), and ManyDepth's
printout (:func:`report`).

Ground truth and protocol per split:

- eigen: ``gt_depths.npz`` beside the split file (``mfdgeo.cli.export_gt``), the
  Garg / Eigen crop, depths in (1e-3, 80), ManyDepth's fixed intrinsics.
- eigen_benchmark: the same with the improved (dense) ground truth and no
  crop, as ManyDepth (which keeps ground truth beyond 80 m; here it is left
  out, as on every split).
- cityscapes: ``gt_depths/<index:03d>_depth.npy`` beside the split file (or
  in ``data_path``), bottom quarter removed, ManyDepth's crop.
- synthetic: the dense ground truth of ``mfdgeo.cli.synthetic`` per line, its
  calibration, no crop.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mfdgeo.data.cityscapes import load_cityscapes_gt, load_dynamic_mask
from mfdgeo.data.kinds import EVAL_SPLITS
from mfdgeo.data.kitti import load_dense_depth, read_split
from mfdgeo.data.loading import (
    Lazy,
    build_dataset,
    check_images,
    data_motion_masks,
    kitti_file,
    split_candidates,
)
from mfdgeo.data.loading import find_split_folder as _find_split_folder
from mfdgeo.engine.checkpoint import load_networks
from mfdgeo.engine.inference import (
    MAX_DEPTH,
    MIN_DEPTH,
    EvalSet,
    matching_frames,
    predict,
    score,
)
from mfdgeo.engine.networks import Networks, mode_flags
from mfdgeo.metrics import METRIC_NAMES, evaluated_pixels
from mfdgeo.tasks.metric_scale import score_camera_height

SPLITS = EVAL_SPLITS
CROPS = {"eigen": "eigen", "eigen_benchmark": None, "cityscapes": "cityscapes", "synthetic": None}


class BadInputError(ValueError):
    """An input that does not fit (exit code 2), found once the test set is known."""


class MissingGroundTruthError(BadInputError):
    """Test images without a ground-truth pixel to evaluate, where they must
    not be left out (``--strict_gt``): bad input, exit code 2."""


def find_split_folder(data_path, split: str) -> Path:
    """The split's folder holding test_files.txt (:func:`mfdgeo.data.loading.find_split_folder`);
    FileNotFoundError naming both places."""
    folder = _find_split_folder(data_path, split, "test_files.txt")
    if folder is None:
        candidates = split_candidates(data_path, split)
        raise FileNotFoundError(
            f"--eval_split {split}: no test_files.txt in {candidates[0]} or {candidates[1]}"
        )
    return folder


def _read_gt_npz(path: Path, count: int) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"missing ground truth {path} (write it with mfdgeo.cli.export_gt)")
    try:
        # KITTI's images differ in size: ManyDepth's file holds an object array.
        data = np.load(path, fix_imports=True, encoding="latin1", allow_pickle=True)["data"]
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"cannot read ground truth {path}: {error}") from error
    if len(data) != count:
        raise ValueError(f"{path} holds {len(data)} depth maps for {count} test lines")
    return data


def _cityscapes(data_path, folder: Path, height: int, width: int, frames):
    if any(f < -1 or f > 0 for f in frames):
        raise ValueError(
            "the Cityscapes test set holds one earlier frame and no later one: use "
            "--source_offset -1 without --use_future_frame"
        )
    dataset = build_dataset("cityscapes", data_path, folder / "test_files.txt", height, width)
    # ManyDepth keeps them beside the split file (splits/cityscapes/gt_depths).
    candidates = (folder / "gt_depths", Path(data_path) / "gt_depths")
    gt_dir = next((d for d in candidates if d.is_dir()), None)
    if gt_dir is None:
        raise FileNotFoundError(
            f"missing Cityscapes ground truth folder {candidates[0]} (or {candidates[1]})"
        )
    gts = Lazy(len(dataset), functools.partial(load_cityscapes_gt, gt_dir))
    return dataset, gts, lambda i: str(gt_dir / f"{i:03d}_depth.npy")


def _kitti(
    data_path, split: str, folder: Path, height: int, width: int, frames, png: bool, part: str
):
    lines = folder / f"{part}_files.txt"
    if not lines.is_file():
        raise FileNotFoundError(f"no split file {lines}")
    kind = "synthetic" if split == "synthetic" else "kitti"
    entries = read_split(lines)
    # Synthetic drives carry their true poses: a run trained with
    # --matching_poses truth matches with them (batch_depth), others ignore them.
    true_poses = kind == "synthetic" and all(
        (Path(data_path) / folder_ / "poses.txt").is_file() for folder_, _, _ in entries
    )
    dataset = build_dataset(
        kind,
        data_path,
        entries,
        height,
        width,
        frames=frames,
        num_scales=1,
        png=png,
        load_true_poses=true_poses,
    )
    check_images(data_path, dataset.entries, dataset.img_ext, lines)
    if split != "synthetic":
        npz = folder / "gt_depths.npz"
        return dataset, _read_gt_npz(npz, len(dataset)), lambda i: f"{npz}, map {i}"
    paths = [kitti_file(data_path, "proj_depth/groundtruth", e) for e in dataset.entries]
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"missing dense ground truth {missing[0]}")
    return dataset, Lazy(len(paths), lambda i: load_dense_depth(paths[i])), paths.__getitem__


def load_test_set(
    data_path,
    split: str,
    height: int,
    width: int,
    frames=(0, -1),
    png: bool = False,
    dynamic_masks=None,
    lines: str = "test",
) -> EvalSet:
    """The test lines of ``split`` (or, on synthetic data, ``lines`` "val" or
    "train": that split file's) with their ground truth, images resized to
    ``height`` x ``width`` (the networks' size), ``frames`` loaded (0 and
    the earlier frames matched against, :func:`matching_frames`; a missing
    earlier frame is black, as ManyDepth loads it). ``dynamic_masks``: a
    folder of ``<index:03d>_mask.png`` / ``.npy``, else the data's own masks
    when every test frame has one. Raises FileNotFoundError / ValueError
    naming the file."""
    if split not in SPLITS:
        raise ValueError(f"--eval_split must be one of {', '.join(SPLITS)}, got {split!r}")
    if lines not in ("test", "val", "train") or (lines != "test" and split != "synthetic"):
        raise ValueError(
            f"load_test_set: argument 'lines' must be 'test' (or on synthetic data 'val' or "
            f"'train': their ground truth is dense), got {lines!r} on split {split!r}"
        )
    folder = find_split_folder(data_path, split)
    if split == "cityscapes":
        dataset, gts, gt_file = _cityscapes(data_path, folder, height, width, frames)
    else:
        dataset, gts, gt_file = _kitti(data_path, split, folder, height, width, frames, png, lines)
    if dynamic_masks is not None:
        if not Path(dynamic_masks).is_dir():
            raise FileNotFoundError(f"--dynamic_masks: no such folder {dynamic_masks}")
        masks = Lazy(len(gts), lambda i: load_dynamic_mask(dynamic_masks, i, gts[i].shape))
    else:
        masks = None if split == "cityscapes" else data_motion_masks(data_path, dataset.entries)
    return EvalSet(split, dataset, gts, masks, CROPS[split], gt_file)


def images_without_ground_truth(test_set: EvalSet) -> list[int]:
    """The indices of the test images with no ground-truth pixel the
    protocol scores (all NaN, zero or out of range inside the crop), which
    :func:`mfdgeo.metrics.evaluate_dataset` leaves out."""
    gts, crop = test_set.gt_depths, test_set.crop
    return [
        i
        for i in range(len(gts))
        if not evaluated_pixels(gts[i], min_depth=MIN_DEPTH, max_depth=MAX_DEPTH, crop=crop).any()
    ]


def describe_skipped(test_set: EvalSet, skipped: Sequence[int]) -> str:
    """One line: how many test images have no ground-truth pixel, and the first."""
    return (
        f"{len(skipped)} of {len(test_set.gt_depths)} test images have no valid ground-truth "
        f"pixel (the first: index {skipped[0]}, {test_set.gt_file(skipped[0])})"
    )


def evaluate(
    nets: Networks,
    test_set: EvalSet,
    *,
    median_scaling: bool = True,
    scale_factor: float = 1.0,
    camera_height: float | None = None,
    on_predicted=None,
    **prediction,
) -> dict:
    """:func:`predict` then :func:`mfdgeo.metrics.evaluate_dataset` with the
    split's protocol: its flat dict plus ``mode`` and ``missing_source_frames``.
    ``prediction``: :func:`predict`'s keyword options (``mode``, default
    multi_frame, ``source_offset``, ``batch_size``, ``num_workers``,
    ``device``, ``progress``, off here, ``post_process``,
    ``use_future_frame``); the test set's frames must include
    :func:`matching_frames` of the mode. ``on_predicted(depths, incomplete)``
    sees the depths before they are scored. ``camera_height`` (metres):
    each image scaled by its camera-height scale instead
    (:func:`mfdgeo.tasks.metric_scale.score_camera_height`; ``median_scaling``
    and ``scale_factor`` are then unused)."""
    prediction = {"progress": False, **prediction}
    depths, incomplete = predict(nets, test_set.dataset, **prediction)
    if on_predicted is not None:
        on_predicted(depths, incomplete)
    results = _score(test_set, depths, median_scaling, scale_factor, camera_height)
    mode = prediction.get("mode", "multi_frame")
    return {**results, "mode": mode, "missing_source_frames": incomplete}


def _score(test_set, depths, median_scaling, scale_factor, camera_height) -> dict:
    if camera_height is None:
        return score(test_set, depths, median_scaling, scale_factor)
    return score_camera_height(test_set, depths, camera_height)


def depth_change(test_set, depth: np.ndarray, changed: np.ndarray) -> dict:
    """The relative change |changed / depth - 1| of depths [N, h, w] of
    ``test_set``'s images: ``static_median``, ``static_mean``,
    ``dynamic_median`` and ``dynamic_mean`` over the pixels with ground
    truth outside and inside the motion masks (None where there are none)."""
    key = depth.shape[-2:]
    change = np.abs(changed / depth - 1)
    regions = {"static": [], "dynamic": []}
    for i in range(len(change)):
        gt = torch.as_tensor(np.asarray(test_set.gt_depths[i], dtype=np.float32))
        valid = F.interpolate(gt[None, None], size=key, mode="nearest")[0, 0].numpy() > 0
        moving = np.zeros_like(valid)
        if test_set.dynamic_masks is not None:
            m = torch.as_tensor(np.asarray(test_set.dynamic_masks[i])).float()
            moving = F.interpolate(m[None, None], size=key, mode="nearest")[0, 0].numpy() > 0.5
        regions["static"].append(change[i][valid & ~moving])
        regions["dynamic"].append(change[i][valid & moving])
    out = {}
    for name, parts in regions.items():
        values = np.concatenate(parts)
        out[name + "_median"] = float(np.median(values)) if values.size else None
        out[name + "_mean"] = float(values.mean()) if values.size else None
    return out


def disparity_file_tag(mode: str, source_offset: int = -1, use_future_frame: bool = False) -> str:
    """ManyDepth's name for saved disparities ({tag}_{split}_split.npy) of a
    mode; a non-default source frame and the future frame are added."""
    flags = mode_flags(mode, "disparity_file_tag")
    if "teacher" in flags:
        return "teacher"
    tag = next(
        (
            t
            for name, t in (
                ("zero_cost_volume", "zero_cv"),
                ("static_camera", "static_camera"),
                ("lowest_cost", "lowest_cost"),
            )
            if name in flags
        ),
        "multi",
    )
    tag += f"_source{source_offset}" if source_offset != -1 else ""
    return tag + ("_future" if use_future_frame else "")


def describe(mode: str, source_offset: int = -1, use_future_frame: bool = False) -> str:
    """The network a mode evaluates, in words."""
    flags = mode_flags(mode, "describe")
    if "teacher" in flags:
        return "the teacher (single frame)"
    what = f"the multi-frame network, matching frame {source_offset}"
    what += " and frame +1" if use_future_frame else ""
    words = {
        "zero_cost_volume": "zero cost volume",
        "static_camera": "static camera",
        "lowest_cost": "lowest-cost depth",
    }
    return what + "".join(f", {words[name]}" for name in words if name in flags)


def evaluate_folder(
    folder,
    data_path,
    split: str = "eigen",
    *,
    mode: str = "multi_frame",
    source_offset: int = -1,
    median_scaling: bool = True,
    scale_factor: float = 1.0,
    camera_height: float | None = None,
    dynamic_masks=None,
    png: bool = False,
    batch_size: int = 4,
    num_workers: int = 0,
    device="cpu",
    save_pred_disps: bool = False,
    strict_gt: bool = False,
    progress: bool = True,
    log=print,
    post_process: bool = False,
    use_future_frame: bool = False,
) -> dict:
    """What ``python -m mfdgeo.cli.evaluate`` does, its progress lines
    written through ``log``: loads the weights folder (this project's or
    ManyDepth's) at its resolution, predicts the test split in ``mode``,
    saves the disparities (1 / depth, [N, h, w]) in the folder when
    ``save_pred_disps``, and returns :func:`evaluate`'s flat dict (with
    ``camera_height``, metres: camera-height scaling, see :func:`evaluate`). Test
    images without a ground-truth pixel are left out and said so, or with
    ``strict_gt`` raise :class:`MissingGroundTruthError` before predicting."""
    folder = Path(folder)
    log(f"-> Loading weights from {folder}")
    nets = load_networks(folder, device)
    teacher = "teacher" in mode_flags(mode, "evaluate_folder")
    if not teacher and (nets.depth is None or nets.pose is None):
        raise ValueError(f"{folder} holds no multi-frame network: evaluate it with --eval_teacher")
    if teacher and nets.teacher is None:
        raise ValueError(f"{folder} holds no teacher (mono_encoder.pth, mono_depth.pth)")
    trained_with_future = bool(nets.options.get("use_future_frame"))
    if not teacher and trained_with_future != use_future_frame:
        log(
            f"   Note: these weights were trained {'with' if trained_with_future else 'without'} "
            f"--use_future_frame and are evaluated {'with' if use_future_frame else 'without'} it"
        )
    test_set = load_test_set(
        data_path,
        split,
        nets.height,
        nets.width,
        matching_frames(mode, source_offset, use_future_frame),
        png,
        dynamic_masks,
    )
    if strict_gt:
        skipped = images_without_ground_truth(test_set)
        if skipped:
            raise MissingGroundTruthError(f"--strict_gt: {describe_skipped(test_set, skipped)}")
    what = describe(mode, source_offset, use_future_frame)
    log(
        f"-> Evaluating {what} on {split} ({len(test_set.dataset)} images) at "
        f"{nets.height}x{nets.width}"
    )
    log_scaling(median_scaling, scale_factor, log, camera_height)
    if post_process:
        log("   Post-processing: each prediction blended with its mirror image's")

    def predicted(depths, incomplete) -> None:
        if incomplete:
            later = " or the next frame" if use_future_frame else ""
            log(
                f"   {incomplete} test images lack an earlier frame down to {source_offset}"
                f"{later}: matched against black frames, as ManyDepth does"
            )
        if save_pred_disps:
            tag = disparity_file_tag(mode, source_offset, use_future_frame)
            path = folder / f"{tag}_{split}_split.npy"
            log(f"-> Saving predicted disparities to {path}")
            np.save(path, 1.0 / depths)

    results = evaluate(
        nets,
        test_set,
        median_scaling=median_scaling,
        scale_factor=scale_factor,
        camera_height=camera_height,
        on_predicted=predicted,
        mode=mode,
        source_offset=source_offset,
        batch_size=batch_size,
        num_workers=num_workers,
        device=device,
        progress=progress,
        post_process=post_process,
        use_future_frame=use_future_frame,
    )
    log_left_out(test_set, results, log)
    return results


def log_left_out(test_set: EvalSet, results: dict, log=print) -> None:
    """The lines on the test images left out (no ground truth) and, with
    camera-height scaling, on those without a road plane."""
    if results["skipped"]:
        log(
            f"   {describe_skipped(test_set, results['skipped_indices'])}: left out, the "
            f"metrics are over {results['images']} images"
        )
    if results.get("no_ground"):
        indices = results["no_ground_indices"]
        log(
            f"   {len(indices)} of {len(test_set.gt_depths)} test images show no road plane "
            f"(the first: index {indices[0]}): scaled by the median of the others' "
            f"camera-height scales, {results['no_ground_scale']:.4g}"
        )


def log_scaling(median_scaling: bool, scale_factor: float, log=print, camera_height=None) -> None:
    if camera_height is not None:
        log(
            f"   Camera-height scaling: each image scaled so that the camera stands "
            f"{camera_height:g} m above the road plane fitted to its depth"
        )
    elif median_scaling:
        log("   Mono evaluation - using median scaling")
    else:
        log(f"   Median scaling disabled - scaling by {scale_factor}")


def read_disparities(path) -> np.ndarray:
    """A disparity file (Monodepth2's ``--ext_disp_to_eval``: 1 / depth as
    ``--save_pred_disps`` writes it) as float32 [N, H, W]; [N, 1, H, W] is
    accepted. ValueError in one line naming the file: unreadable, another
    shape, or a value that is not a positive finite disparity."""
    try:
        disps = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise BadInputError(f"--ext_disp_to_eval: cannot read {path} as .npy: {error}") from error
    if disps.ndim == 4 and disps.shape[1] == 1:
        disps = disps[:, 0]
    if disps.ndim != 3 or 0 in disps.shape or not np.issubdtype(disps.dtype, np.number):
        raise BadInputError(
            f"--ext_disp_to_eval: {path} must hold disparities [N, H, W], got "
            f"{disps.dtype} {list(disps.shape)}"
        )
    disps = disps.astype(np.float32)
    bad = ~(np.isfinite(disps) & (disps > 0))
    if bad.any():
        index = int(np.argwhere(bad)[0][0])
        raise BadInputError(
            f"--ext_disp_to_eval: {path} holds a disparity that is not positive and finite "
            f"(image {index})"
        )
    return disps


def evaluate_disparities(
    path,
    data_path,
    split: str = "eigen",
    *,
    median_scaling: bool = True,
    scale_factor: float = 1.0,
    camera_height: float | None = None,
    dynamic_masks=None,
    png: bool = False,
    strict_gt: bool = False,
    log=print,
) -> dict:
    """``--ext_disp_to_eval``: the metrics of the disparities in a .npy file
    (:func:`read_disparities`, one per test line, at any resolution) by the
    split's protocol, instead of a network's: :func:`score` of 1 / disparity,
    with ``mode`` "external" (``camera_height``: camera-height scaling, as
    :func:`evaluate`, with the test set's intrinsics at the file's resolution).
    BadInputError when the file does not fit the split."""
    log(f"-> Loading predictions from {path}")
    disps = read_disparities(path)
    _, height, width = disps.shape
    test_set = load_test_set(data_path, split, height, width, (0,), png, dynamic_masks)
    if len(disps) != len(test_set.gt_depths):
        raise BadInputError(
            f"--ext_disp_to_eval: {path} holds {len(disps)} disparities for the "
            f"{len(test_set.gt_depths)} test images of {split}"
        )
    if strict_gt:
        skipped = images_without_ground_truth(test_set)
        if skipped:
            raise MissingGroundTruthError(f"--strict_gt: {describe_skipped(test_set, skipped)}")
    log(f"-> Evaluating {len(disps)} external disparities on {split} at {height}x{width}")
    log_scaling(median_scaling, scale_factor, log, camera_height)
    results = _score(test_set, 1.0 / disps, median_scaling, scale_factor, camera_height)
    log_left_out(test_set, results, log)
    return {**results, "mode": "external", "missing_source_frames": 0}


def camera_height_line(results: dict) -> str:
    """The camera-height scales and their errors |s / s_gt - 1| in one line."""
    line = (
        f" Camera height {results['camera_height']:g} m | scale med: {results['ratio_median']:0.3f}"
        f" | std: {results['ratio_std']:0.3f} | no road: {results['no_ground']} images"
    )
    if results["scale_error_median"] is None:
        return line + " | scale error: no image to measure it"
    return line + (
        f" | scale error |s / s_gt - 1| med: {100 * results['scale_error_median']:.2f} %, "
        f"p90: {100 * results['scale_error_p90']:.2f} % ({results['scale_error_images']} images)"
    )


def metrics_row(results: dict, prefix: str = "") -> str:
    """ManyDepth's LaTeX-ready row of the seven metrics."""
    return "".join(f"&{results[prefix + name]: 8.3f}  " for name in METRIC_NAMES) + "\\\\"


def report(results: dict, median_scaling: bool = True) -> str:
    """ManyDepth's printout: scaling ratios (with camera-height scaling: the
    scales and their errors against the ground truth's median ratios), header,
    the row; then the dynamic and static rows when they exist."""
    lines = []
    if "camera_height" in results:
        lines.append(camera_height_line(results))
    elif median_scaling:
        lines.append(
            f" Scaling ratios | med: {results['ratio_median']:0.3f} | "
            f"std: {results['ratio_std']:0.3f}"
        )
    lines += ["", "  " + "".join(f"{name:>8} | " for name in METRIC_NAMES), metrics_row(results)]
    for prefix, label in (
        ("dynamic_", "dynamic regions, image-scaled"),
        ("static_", "static regions, image-scaled"),
        ("dynamic_region_scaled_", "dynamic regions, each scaled on its own"),
        ("static_region_scaled_", "static regions, each scaled on its own"),
    ):
        if prefix + "images" not in results:
            continue
        images = results[prefix + "images"]
        lines.append(f"   {label} ({images} images):")
        lines.append(metrics_row(results, prefix) if images else "   (no pixel to evaluate)")
    return "\n".join(lines)
