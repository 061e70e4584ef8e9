"""Readers and writers of KITTI raw's on-disk formats, shared by the
synthetic generator, the loaders and the ground-truth export."""

from __future__ import annotations

import os
from collections import Counter

import numpy as np

# The velodyne frame (x forward, y left, z up) to KITTI's camera frame
# (x right, y down, z forward).
VELO_AXES_TO_CAMERA = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def read_calib_file(path) -> dict:
    """A KITTI calibration file as {key: float array or string}."""
    data = {}
    try:
        with open(path) as handle:
            lines = handle.readlines()
    except OSError as error:
        raise FileNotFoundError(f"cannot read calibration file {path}: {error}") from error
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise ValueError(f"{path}, line {number}: expected 'key: values', got {line.strip()!r}")
        key, value = line.split(":", 1)
        value = value.strip()
        try:
            data[key] = np.array([float(x) for x in value.split()])
        except ValueError:
            data[key] = value
    return data


def require_keys(path, data: dict, keys) -> None:
    missing = [k for k in keys if k not in data or isinstance(data[k], str)]
    if missing:
        raise ValueError(f"calibration file {path} lacks the numeric keys {missing}")


def write_calib_file(path, entries: dict) -> None:
    with open(path, "w") as handle:
        for key, value in entries.items():
            if isinstance(value, str):
                handle.write(f"{key}: {value}\n")
            else:
                flat = np.asarray(value, dtype=np.float64).reshape(-1)
                handle.write(f"{key}: " + " ".join(f"{x:.12e}" for x in flat) + "\n")


def velo_to_camera(calib_dir) -> np.ndarray:
    """[4, 4] velodyne -> camera transform of calib_velo_to_cam.txt."""
    path = os.path.join(calib_dir, "calib_velo_to_cam.txt")
    data = read_calib_file(path)
    require_keys(path, data, ["R", "T"])
    M = np.eye(4)
    M[:3, :3] = data["R"].reshape(3, 3)
    M[:3, 3] = data["T"]
    return M


def camera_calibration(calib_dir, cam: int = 2):
    """(P_rect [3, 4], R_rect [4, 4], image shape (H, W)) of calib_cam_to_cam.txt."""
    path = os.path.join(calib_dir, "calib_cam_to_cam.txt")
    data = read_calib_file(path)
    require_keys(path, data, [f"P_rect_0{cam}", "R_rect_00", f"S_rect_0{cam}"])
    R_rect = np.eye(4)
    R_rect[:3, :3] = data["R_rect_00"].reshape(3, 3)
    width, height = data[f"S_rect_0{cam}"].astype(np.int64)
    return data[f"P_rect_0{cam}"].reshape(3, 4), R_rect, (int(height), int(width))


def load_velodyne_points(path) -> np.ndarray:
    """[N, 4] points (x, y, z, 1) of a velodyne .bin file."""
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 4).astype(np.float64)
    points[:, 3] = 1.0
    return points


def generate_depth_map(calib_dir, velo_path, cam: int = 2) -> np.ndarray:
    """Sparse depth [H, W] from velodyne points exactly as Monodepth2's
    ``generate_depth_map``: P_rect R_rect [R|T]_velo->cam, points behind the
    velodyne (x < 0) dropped, MATLAB's 1-pixel offset (round, then - 1), and
    for pixels hit twice the nearest point, with Monodepth2's own index
    (row * (W - 1) + col - 1) deciding what counts as the same pixel."""
    P_rect, R_rect, (H, W) = camera_calibration(calib_dir, cam)
    P_velo_to_image = P_rect @ R_rect @ velo_to_camera(calib_dir)
    velo = load_velodyne_points(velo_path)
    velo = velo[velo[:, 0] >= 0]
    points = (P_velo_to_image @ velo.T).T
    points[:, :2] = points[:, :2] / points[:, 2:3]
    points[:, 0] = np.round(points[:, 0]) - 1
    points[:, 1] = np.round(points[:, 1]) - 1
    inside = (points[:, 0] >= 0) & (points[:, 1] >= 0) & (points[:, 0] < W) & (points[:, 1] < H)
    points = points[inside]
    depth = np.zeros((H, W))
    rows, cols = points[:, 1].astype(np.int64), points[:, 0].astype(np.int64)
    depth[rows, cols] = points[:, 2]
    index = points[:, 1] * (W - 1) + points[:, 0] - 1
    for value, count in Counter(index.tolist()).items():
        if count > 1:
            hits = np.where(index == value)[0]
            depth[int(points[hits[0], 1]), int(points[hits[0], 0])] = points[hits, 2].min()
    depth[depth < 0] = 0
    return depth


def frame_name(index: int, ext: str = ".png") -> str:
    return f"{index:010d}{ext}"
