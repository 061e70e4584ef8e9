"""The synthetic data's ground truth of motion, for measuring masks: which
car each pixel shows (``instance_mask/image_02``), what kind of car it is and
how it moves (``objects.json``), and mask quality pooled over frames, by
kind of motion.

Kinds (mfdgeo.cli.synthetic): ``same_direction``, ``oncoming``, ``crossing`` move;
``parked`` cars and everything else are static.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from mfdgeo.data.kitti import SIDE_TO_CAMERA
from mfdgeo.data.kitti_format import frame_name
from mfdgeo.data.true_poses import read_poses

MOVING_KINDS = ("same_direction", "oncoming", "crossing")
STATIC = -1  # kind code of static pixels in kind_map()


def instance_mask_path(data_path, folder: str, side: str, frame: int) -> str:
    camera = f"image_0{SIDE_TO_CAMERA[side]}"
    return os.path.join(data_path, folder, "instance_mask", camera, frame_name(frame))


def has_instances(data_path, folder: str) -> bool:
    """Whether a drive has instance masks and objects.json (the generator's since 0.2)."""
    return os.path.isfile(os.path.join(data_path, folder, "objects.json"))


@lru_cache(maxsize=64)
def load_objects(data_path, folder: str) -> tuple[dict, ...]:
    """The cars of a drive, objects.json's list (index = instance id - 1)."""
    path = os.path.join(data_path, folder, "objects.json")
    try:
        with open(path) as handle:
            return tuple(json.load(handle)["cars"])
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"cannot read {path}: {error}") from error


def read_instances(data_path, folder: str, side: str, frame: int) -> np.ndarray:
    """Car index + 1 per pixel (0: no car), uint8 [H, W] at the data's size."""
    path = instance_mask_path(data_path, folder, side, frame)
    try:
        with Image.open(path) as image:
            return np.asarray(image, dtype=np.uint8)
    except OSError as error:
        raise ValueError(f"cannot read instance mask {path}: {error}") from error


def kind_map(data_path, folder: str, side: str, frame: int, height=None, width=None):
    """int8 [H, W]: the index in MOVING_KINDS of the moving car each pixel
    shows, STATIC elsewhere; resized nearest to ``height`` x ``width`` if given
    (torch's rule, as the training loader resizes masks)."""
    instances = read_instances(data_path, folder, side, frame)
    codes = np.full(256, STATIC, dtype=np.int8)
    for car in load_objects(data_path, folder):
        if car["moving"]:
            codes[car["index"] + 1] = MOVING_KINDS.index(car["kind"])
    kinds = codes[instances]
    if height is not None and (height, width) != kinds.shape:
        resized = F.interpolate(
            torch.from_numpy(kinds.astype(np.float32))[None, None],
            size=(height, width),
            mode="nearest",
        )
        kinds = resized[0, 0].numpy().astype(np.int8)
    return kinds


def scores(tp: int, fp: int, fn: int) -> dict:
    """Precision, recall, IoU of summed counts; empty cases score 1
    (mfdgeo.masks.mask_quality's rules)."""
    return {
        "precision": tp / (tp + fp) if tp + fp else 1.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
        "iou": tp / (tp + fp + fn) if tp + fp + fn else 1.0,
        "tp": tp,
        "fp": fp,
        "fn": fn,
    }


class PooledQuality:
    """Mask quality pooled over frames: true / false positives and false
    negatives summed over every pixel of every frame, then the scores.

    By kind: the truth is that kind's moving pixels, scored on the static
    pixels and that kind's (other kinds' moving pixels are left out), so
    every kind shares the false positives of the static pixels."""

    def __init__(self):
        self.counts = np.zeros(3, dtype=np.int64)
        self.static_fp = 0
        self.kinds = {kind: np.zeros(2, dtype=np.int64) for kind in MOVING_KINDS}  # tp, fn
        self.with_kinds = True

    def add(self, predicted, truth, kinds=None) -> None:
        """``predicted`` and ``truth`` bool [H, W]; ``kinds`` kind_map() or None."""
        predicted = np.asarray(predicted, dtype=bool)
        truth = np.asarray(truth, dtype=bool)
        self.counts += [
            (predicted & truth).sum(),
            (predicted & ~truth).sum(),
            (~predicted & truth).sum(),
        ]
        if kinds is None:
            self.with_kinds = False
            return
        self.static_fp += int((predicted & (kinds == STATIC)).sum())
        for code, kind in enumerate(MOVING_KINDS):
            mine = kinds == code
            self.kinds[kind] += [(predicted & mine).sum(), (~predicted & mine).sum()]

    def result(self) -> dict:
        out = scores(*(int(x) for x in self.counts))
        if self.with_kinds:
            out["by_kind"] = {
                kind: {**scores(int(tp), self.static_fp, int(fn)), "pixels": int(tp + fn)}
                for kind, (tp, fn) in self.kinds.items()
            }
        return out


# --- the ceiling: M_i of ideal depths -------------------------------------------


# Depths the ideal matcher searches: 0.1 m to 10 km, 1.5 % apart.
SEARCH_DEPTHS = np.geomspace(0.1, 1e4, 800)


def ideal_inconsistent_depth(depth, cars, objects, pose_target, pose_source, K) -> np.ndarray:
    """The depth a perfect two-frame matcher gives each target pixel (the
    paper's Fig. 4): along the pixel's ray, the depth whose projection into
    the source frame lands nearest where the point really was then. Static
    pixels get their true depth; a moving car's pixel is displaced by the
    car's motion between the frames, so the matcher explains the motion
    with a wrong depth (too far for a car driving with the camera, too near
    for an oncoming one; crossing cars move off the epipolar line and get the
    nearest point on it).

    depth [H, W] true depth (0: none), cars [H, W] car index + 1 (0: none),
    ``objects`` objects.json's cars, poses 4 x 4 camera-to-world of the target
    and the source frame, K 3 x 3. Returns float64 [H, W] (0 where no depth)."""
    ideal = np.asarray(depth, dtype=np.float64).copy()
    H, W = ideal.shape
    velocity = np.zeros((256, 3))
    for car in objects:
        if car["moving"]:
            velocity[car["index"] + 1] = car["velocity"]
    moving = (ideal > 0) & (np.abs(velocity[cars]).sum(axis=-1) > 0)
    if not moving.any():
        return ideal
    v, u = np.nonzero(moving)
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64)  # [3, N]
    world = pose_target[:3, :3] @ (rays * ideal[v, u]) + pose_target[:3, 3:]
    world_then = world - velocity[cars[v, u]].T  # where the car's point was in the source frame
    to_source = np.linalg.inv(pose_source)
    seen = K @ (to_source[:3, :3] @ world_then + to_source[:3, 3:])
    seen = seen[:2] / seen[2:]
    relative = to_source @ pose_target  # target camera -> source camera
    R, t = relative[:3, :3], relative[:3, 3:]
    # Every candidate depth at once: [depths, 3, N].
    points = SEARCH_DEPTHS[:, None, None] * (R @ rays)[None] + t[None]
    pixels = np.einsum("ij,djn->din", K, points)
    z = pixels[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        error = ((pixels[:, :2] / z[:, None] - seen[None]) ** 2).sum(axis=1)
    error = np.where(z > 1e-6, error, np.inf)
    ideal[v, u] = SEARCH_DEPTHS[np.argmin(error, axis=0)]
    return ideal


def oracle_quality(data_path, entries, alignments=("mode", "median"), progress=False) -> dict:
    """M_i (mfdgeo.masks.depth_inconsistency_mask, alpha 2, beta 0.85) of
    ideal D_i (:func:`ideal_inconsistent_depth`) against D_c = the true
    depth, scored against the true motion of ``entries`` ((folder, frame,
    side) lines whose frame - 1 exists), at the data's resolution: the best
    a network pair can reach with this mask. For each alignment: pooled
    quality and ``by_kind`` (:class:`PooledQuality`), the same without M_g
    (``without_ground``) and ``ground_recall_loss``, the recall M_g takes."""
    from tqdm import tqdm

    from mfdgeo.data.kitti import KITTIRawDataset, load_dense_depth
    from mfdgeo.masks import depth_inconsistency_mask

    pooled = {a: (PooledQuality(), PooledQuality()) for a in alignments}
    frames, poses, fallback = 0, {}, {}
    calibration = KITTIRawDataset(data_path, [], 32, 32)  # its reading of calib_cam_to_cam.txt
    for folder, frame, side in tqdm(
        list(entries), desc="oracle", unit="frame", disable=not progress
    ):
        if frame < 1:
            continue
        if folder not in poses:
            poses[folder] = read_poses(data_path, folder)
        camera = f"image_0{SIDE_TO_CAMERA[side]}"
        depth = load_dense_depth(
            os.path.join(data_path, folder, "proj_depth", "groundtruth", camera, frame_name(frame))
        ).astype(np.float64)
        H, W = depth.shape
        K = calibration.normalized_intrinsics(folder, side).astype(np.float64)
        K = K * np.array([[W], [H], [1.0]])
        cars = read_instances(data_path, folder, side, frame)
        objects = load_objects(data_path, folder)
        ideal = ideal_inconsistent_depth(
            depth, cars, objects, poses[folder][frame], poses[folder][frame - 1], K
        )
        kinds = kind_map(data_path, folder, side, frame)
        truth = kinds != STATIC
        d_c = torch.from_numpy(depth)[None, None]
        for alignment, (with_ground, without) in pooled.items():
            key = (folder, side, alignment)
            masks = depth_inconsistency_mask(
                torch.from_numpy(ideal)[None, None],
                d_c,
                torch.from_numpy(K),
                alignment=alignment,
                fallback=fallback.get(key),
            )
            if masks.planes[0].source == "fit":
                fallback[key] = masks.planes[0]
            with_ground.add(masks.inconsistent[0, 0].numpy(), truth, kinds)
            without.add((masks.over | masks.under)[0, 0].numpy(), truth, kinds)
        frames += 1
    out = {"frames": frames}
    for alignment, (with_ground, without) in pooled.items():
        result, free = with_ground.result(), without.result()
        result["without_ground"] = {k: free[k] for k in ("precision", "recall", "iou")}
        result["ground_recall_loss"] = free["recall"] - result["recall"]
        out[alignment] = result
    return out
