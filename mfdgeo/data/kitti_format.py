"""Readers and writers of KITTI raw's on-disk formats, shared by the
synthetic generator, the loaders and the ground-truth export.

The readers check what they read: a file that cannot be used raises one
ValueError (FileNotFoundError when it cannot be opened) naming the file and
the field, where a reshape, a division or an inverse would fail later
naming neither."""

from __future__ import annotations

import os
from collections import Counter

import numpy as np

# The velodyne frame (x forward, y left, z up) to KITTI's camera frame
# (x right, y down, z forward).
VELO_AXES_TO_CAMERA = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
# A velodyne point: x, y, z, reflectance as float32.
VELODYNE_POINT_BYTES = 16
# From a condition number of 1 / eps on, float64 cannot invert a matrix.
SINGULAR_CONDITION = 1.0 / np.finfo(np.float64).eps


def _first_binary_byte(raw: bytes) -> int | None:
    """Offset of the first byte no text file holds (invalid UTF-8, or NUL,
    which decodes), None for text."""
    offsets = [raw.find(b"\x00")]
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as error:
        offsets.append(error.start)
    return min((o for o in offsets if o >= 0), default=None)


def read_calib_file(path) -> dict:
    """A KITTI calibration file as {key: float array or string}."""
    try:
        with open(path, "rb") as handle:
            raw = handle.read()
    except OSError as error:
        raise FileNotFoundError(f"cannot read calibration file {path}: {error}") from error
    binary = _first_binary_byte(raw)
    if binary is not None:
        line = raw[:binary].split(b"\n")[-1]
        number = raw[:binary].count(b"\n") + 1
        field = f" ({line.split(b':', 1)[0].decode().strip()})" if b":" in line else ""
        raise ValueError(
            f"calibration file {path}, line {number}{field}: not text (byte {binary} is "
            f"{raw[binary : binary + 1]!r})"
        )
    data = {}
    for number, line in enumerate(raw.decode("utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise ValueError(
                f"calibration file {path}, line {number}: expected 'key: values', "
                f"got {line.strip()!r}"
            )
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


def calibration_field(path, data: dict, key: str, count: int) -> np.ndarray:
    """``data[key]`` (a numeric key, :func:`require_keys`) as exactly
    ``count`` finite values."""
    values = data[key]
    if values.size != count:
        raise ValueError(
            f"calibration file {path}: {key} holds {values.size} values, expected {count}"
        )
    finite = np.isfinite(values)
    if not finite.all():
        first = int(np.argmin(finite))
        raise ValueError(
            f"calibration file {path}: {key} holds a non-finite value ({values[first]} at "
            f"position {first + 1} of {count})"
        )
    return values


def require_invertible(path, field: str, matrix: np.ndarray) -> None:
    condition = np.linalg.cond(matrix)
    if not condition < SINGULAR_CONDITION:
        raise ValueError(
            f"calibration file {path}: {field} is not invertible (condition number {condition:.3g})"
        )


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
    M[:3, :3] = calibration_field(path, data, "R", 9).reshape(3, 3)
    M[:3, 3] = calibration_field(path, data, "T", 3)
    require_invertible(path, "R", M[:3, :3])
    return M


def camera_calibration(calib_dir, cam: int = 2):
    """(P_rect [3, 4], R_rect [4, 4], image shape (H, W)) of calib_cam_to_cam.txt."""
    path = os.path.join(calib_dir, "calib_cam_to_cam.txt")
    data = read_calib_file(path)
    p_key, s_key = f"P_rect_0{cam}", f"S_rect_0{cam}"
    require_keys(path, data, [p_key, "R_rect_00", s_key])
    P = calibration_field(path, data, p_key, 12).reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = calibration_field(path, data, "R_rect_00", 9).reshape(3, 3)
    require_invertible(path, "R_rect_00", R_rect[:3, :3])
    fx, fy = P[0, 0], P[1, 1]
    if not (fx > 0 and fy > 0):
        raise ValueError(
            f"calibration file {path}: {p_key} has focal lengths fx {fx:g}, fy {fy:g}; "
            "both must be > 0"
        )
    # The loaders invert K (inv_K) and the ops require an invertible one.
    require_invertible(path, f"{p_key}'s intrinsics (its first 3 columns)", P[:, :3])
    width, height = calibration_field(path, data, s_key, 2)
    if not (width >= 1 and height >= 1 and width == int(width) and height == int(height)):
        raise ValueError(
            f"calibration file {path}: {s_key} (width height) is {width:g} {height:g}; "
            "the image size must be whole pixels >= 1"
        )
    return P, R_rect, (int(height), int(width))


def check_velodyne_size(path, size: int) -> None:
    """ValueError naming a velodyne file of ``size`` bytes that is not whole points."""
    if size % VELODYNE_POINT_BYTES:
        raise ValueError(
            f"velodyne file {path}: {size} bytes, not a whole number of "
            f"{VELODYNE_POINT_BYTES}-byte points (float32 x, y, z, reflectance)"
        )


def load_velodyne_points(path) -> np.ndarray:
    """[N, 4] points (x, y, z, 1) of a velodyne .bin file (float32 x, y, z,
    reflectance per point)."""
    try:
        size = os.path.getsize(path)
        points = np.fromfile(path, dtype=np.float32)
    except OSError as error:
        raise FileNotFoundError(f"cannot read velodyne file {path}: {error}") from error
    check_velodyne_size(path, size)
    points = points.reshape(-1, 4).astype(np.float64)
    # A scan holds only measured points: a non-finite coordinate means a
    # damaged file, and dropping it would hide the damage in the ground truth.
    # The reflectance is not used (it becomes 1) and is not checked.
    broken = ~np.isfinite(points[:, :3]).all(axis=1)
    if broken.any():
        raise ValueError(
            f"velodyne file {path}: {int(broken.sum())} of {len(points)} points have a "
            f"non-finite x, y or z (the first: point {int(np.argmax(broken))})"
        )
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
