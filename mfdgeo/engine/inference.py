"""One collect-and-score path for depth: :func:`predict` runs networks over a
dataset (the multi-frame modes with their matching frames, Monodepth2's
post-processing on request) and :func:`score` turns the depths into Eigen
metrics by a split's protocol (:class:`EvalSet`). The trainer's validation,
the evaluation (:mod:`mfdgeo.tasks.evaluation`) and the pipeline's report
all score through them."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mfdgeo.engine.networks import Networks, batch_depth, iter_depth, matching_chain, mode_flags
from mfdgeo.engine.recipes import matching_offsets
from mfdgeo.metrics import evaluate_dataset

MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0


@dataclass
class EvalSet:
    """A test split ready to evaluate: ``dataset`` items hold ManyDepth's keys
    ("color", i, 0) [3, h, w], ("K", 0) [4, 4] and ("missing", i);
    ``gt_depths[i]`` [H, W] metres (0 where none); ``dynamic_masks[i]``
    [H, W] bool or None; ``crop`` as :func:`mfdgeo.metrics.evaluate_depth`;
    ``gt_file(i)`` names where ``gt_depths[i]`` comes from, for messages."""

    name: str
    dataset: torch.utils.data.Dataset
    gt_depths: Sequence
    dynamic_masks: Sequence | None
    crop: str | None
    gt_file: Callable[[int], str] = "ground truth {}".format


# --- post-processing (Monodepth2's, ManyDepth's --post_process) ------------------


def batch_post_process_disparity(l_disp: np.ndarray, r_disp: np.ndarray) -> np.ndarray:
    """Monodepth2's blend of a disparity [N, H, W] with the disparity of the
    mirrored image, mirrored back (``r_disp``): their mean in the middle, and
    near each side border the prediction whose view saw that side (the ramps
    of ``l_mask`` / ``r_mask`` over the outer 5-10 % of the width)."""
    _, h, w = l_disp.shape
    m_disp = 0.5 * (l_disp + r_disp)
    grid, _ = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    l_mask = (1.0 - np.clip(20 * (grid - 0.05), 0, 1))[None, ...]
    r_mask = l_mask[:, :, ::-1]
    return r_mask * l_disp + l_mask * r_disp + (1.0 - l_mask - r_mask) * m_disp


def flip_batch(batch: dict) -> dict:
    """The batch seen by a mirrored camera: every image ("color", f, s) flipped
    left-right and ("K", 0) with cx -> W - 1 - cx (W the width of ("color", 0,
    0); a no-op for KITTI's centred cx up to half a pixel); the "missing" flags
    kept. Only what :func:`mfdgeo.engine.networks.batch_depth` reads."""
    flipped = {}
    for key, value in batch.items():
        if isinstance(key, tuple) and key[0] == "color":
            flipped[key] = torch.flip(value, dims=[-1])
        elif isinstance(key, tuple) and key[0] == "missing":
            flipped[key] = value
    K = batch[("K", 0)].clone()
    width = batch[("color", 0, 0)].shape[-1]
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    flipped[("K", 0)] = K
    return flipped


def post_processed_depth(depth: np.ndarray, flipped_depth: np.ndarray) -> np.ndarray:
    """Depth [N, H, W] from the depth of the images and that of their mirror
    images (not yet mirrored back): :func:`batch_post_process_disparity` of
    the disparities (1 / depth), as Monodepth2 blends ``disp_to_depth``'s."""
    disp = batch_post_process_disparity(1.0 / depth, (1.0 / flipped_depth)[:, :, ::-1])
    return (1.0 / disp).astype(np.float32)


def matching_frames(mode: str, source_offset: int, use_future_frame: bool = False) -> list[int]:
    """The frames a prediction in ``mode`` reads: 0, and in multi-frame modes
    every earlier frame down to ``source_offset`` (the poses are composed
    frame to frame) and with ``use_future_frame`` the next one."""
    if "teacher" in mode_flags(mode, "matching_frames"):
        return [0]
    return [0, *matching_chain(matching_offsets([source_offset], use_future_frame))]


@torch.no_grad()
def predict(
    nets: Networks,
    dataset,
    *,
    mode: str = "multi_frame",
    source_offset: int = -1,
    batch_size: int = 4,
    num_workers: int = 0,
    device="cpu",
    progress: bool = True,
    post_process: bool = False,
    use_future_frame: bool = False,
    ground_truth: bool = False,
) -> tuple:
    """Depth of every item of ``dataset`` (frames of :func:`matching_frames`)
    in ``mode`` (:func:`mfdgeo.engine.networks.predict_depth`'s), matching frame
    ``source_offset``, and the next frame too with ``use_future_frame``
    (ManyDepth's flag). ``post_process``: Monodepth2's post-processing, a second
    prediction of each batch seen by a mirrored camera (:func:`flip_batch`:
    the target and the frames it matches against flipped together) blended
    with the first (:func:`post_processed_depth`). Returns (depths [N, h, w]
    float32 at the networks' resolution, the number of items whose matching frames were missing and
    matched as black frames; none in static_camera mode, which matches the
    target against itself). ``ground_truth``: the items' own ``"depth_gt"``
    [H, W] too, as a third element (the trainer's val split holds them)."""
    offsets = matching_offsets([source_offset], use_future_frame)
    neighbours = matching_frames(mode, source_offset, use_future_frame)[1:]
    counted = neighbours if "static_camera" not in mode_flags(mode) else []
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers
    )
    depths, incomplete, gts = [], 0, []
    batches = iter_depth(
        nets,
        loader,
        mode,
        device=device,
        offsets=offsets,
        progress=progress,
        desc="predicting",
    )
    for batch, out in batches:
        if counted:
            incomplete += int(torch.stack([batch[("missing", f)] for f in counted]).any(0).sum())
        depth = out["depth"][:, 0].float().cpu().numpy()
        if post_process:
            mirrored = batch_depth(nets, flip_batch(batch), mode, device=device, offsets=offsets)
            depth = post_processed_depth(depth, mirrored["depth"][:, 0].float().cpu().numpy())
        depths.append(depth)
        if ground_truth:
            gts.extend(batch["depth_gt"][:, 0].numpy())
    if ground_truth:
        return np.concatenate(depths), incomplete, gts
    return np.concatenate(depths), incomplete


def score(test_set: EvalSet, depths, median_scaling: bool, scale_factor: float) -> dict:
    """:func:`mfdgeo.metrics.evaluate_dataset` of ``depths`` by the split's
    protocol; images without a ground-truth pixel are left out and listed
    (``skipped``, ``skipped_indices``)."""
    return evaluate_dataset(
        test_set.gt_depths,
        depths,
        test_set.dynamic_masks,
        crop=test_set.crop,
        min_depth=MIN_DEPTH,
        max_depth=MAX_DEPTH,
        median_scaling=median_scaling,
        fixed_scale=scale_factor,
    )
