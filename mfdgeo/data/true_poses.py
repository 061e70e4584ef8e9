"""The synthetic data's true camera poses (``poses.txt`` beside each drive's
images, camera-to-world, 12 numbers a line), as relative poses in the
library's convention: what the pose net is scored against
(benchmarks/pose_accuracy.py) and what ``--matching_poses truth`` feeds the
cost volume."""

from __future__ import annotations

import os

import numpy as np


def read_poses(data_path, folder: str) -> np.ndarray:
    """[N, 4, 4] camera-to-world poses of a drive (poses.txt, 12 numbers a line)."""
    path = os.path.join(data_path, folder, "poses.txt")
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot read {path}: {error}") from error
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers a line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3] = rows.reshape(-1, 3, 4)
    return poses


def relative_pose(poses: np.ndarray, target: int, source: int) -> np.ndarray:
    """T target -> source [4, 4] (the library's convention: a point in the
    target camera's frame to the source camera's) from camera-to-world
    ``poses`` [N, 4, 4] of one drive: inv(P_source) @ P_target."""
    return np.linalg.inv(poses[source]) @ poses[target]


# A horizontal flip of both images is the mirror x -> -x of both cameras:
# their relative pose becomes M T M with M = diag(-1, 1, 1, 1).
_MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])


def mirrored_pose(T: np.ndarray) -> np.ndarray:
    """The relative pose ``T`` [4, 4] of two horizontally flipped images."""
    return _MIRROR @ T @ _MIRROR
