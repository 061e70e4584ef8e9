"""Writing the synthetic scenes (:mod:`mfdgeo.data.scenes`) to disk in the KITTI
raw layout, with their ground truth, motion truth and split files: the library
behind ``python -m mfdgeo.cli.synthetic --out DIR`` (the layout on disk:
:mod:`mfdgeo.data.scenes`'s docstring). Deterministic for a seed, whatever the
number of worker processes; an interrupted run, started again with the same
arguments, skips the drives it finished (each gets a ``.complete`` marker)."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from mfdgeo.data.kitti_format import VELO_AXES_TO_CAMERA, frame_name, write_calib_file
from mfdgeo.data.scenes import (
    DEFAULT_MOVING,
    KINDS,
    LAYOUTS,
    LIDAR_LINES,
    LIDAR_RANGE,
    MAX_CARS,
    MAX_SEED,
    MINIMUMS,
    SPEED_EDGES,
    VELO_TRANSLATION,
    Scene,
    intrinsics,
)


def write_calibration(date_dir: str, K: np.ndarray, W: int, H: int) -> None:
    # KITTI's P_rect maps to 1-based (MATLAB) pixels, which Monodepth2's
    # ground-truth export undoes with its "- 1": shift the principal point.
    P = np.zeros((3, 4))
    P[:, :3] = K
    P[0, 2] += 1
    P[1, 2] += 1
    P_right = P.copy()
    P_right[0, 3] = -K[0, 0] * 0.54
    size = np.array([W, H], dtype=np.float64)
    write_calib_file(
        os.path.join(date_dir, "calib_cam_to_cam.txt"),
        {
            "calib_time": "synthetic",
            "R_rect_00": np.eye(3),
            "S_rect_02": size,
            "P_rect_02": P,
            "S_rect_03": size,
            "P_rect_03": P_right,
        },
    )
    write_calib_file(
        os.path.join(date_dir, "calib_velo_to_cam.txt"),
        {"calib_time": "synthetic", "R": VELO_AXES_TO_CAMERA, "T": VELO_TRANSLATION},
    )


def lidar_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Points of the true depth along LIDAR_LINES scan lines (every other
    column), in the velodyne frame, [N, 4] float32 (x, y, z, reflectance)."""
    H, W = depth.shape
    rows = np.unique(np.linspace(int(0.35 * H), H - 1, LIDAR_LINES).round().astype(int))
    v, u = np.meshgrid(rows, np.arange(0, W, 2), indexing="ij")
    d = depth[v, u]
    keep = (d > 0) & (d <= LIDAR_RANGE)
    u, v, d = u[keep], v[keep], d[keep]
    cam = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64) * d
    velo = VELO_AXES_TO_CAMERA.T @ (cam - VELO_TRANSLATION[:, None])
    return np.concatenate([velo.T, np.full((velo.shape[1], 1), 0.5)], axis=1).astype(np.float32)


def render_sequence(job: dict) -> int:
    """Renders and writes one drive; returns its number of frames. A drive
    whose folder holds the `.complete` marker is skipped, so an interrupted
    run resumes where it stopped."""
    torch.set_num_threads(job["threads"])
    root, frames, K = job["root"], job["frames"], job["K"]
    marker = os.path.join(root, ".complete")
    if os.path.isfile(marker):
        return frames
    dirs = {
        "image": os.path.join(root, "image_02", "data"),
        "velo": os.path.join(root, "velodyne_points", "data"),
        "depth": os.path.join(root, "proj_depth", "groundtruth", "image_02"),
        "mask": os.path.join(root, "dynamic_mask", "image_02"),
        "instances": os.path.join(root, "instance_mask", "image_02"),
    }
    for path in dirs.values():
        os.makedirs(path, exist_ok=True)
    # Each drive has its own random stream: the output does not depend on
    # how drives are spread over workers or on what was resumed.
    rng = np.random.default_rng([job["seed"], job["index"]])
    scene = Scene(
        rng, frames, job["static"], job["moving"], job["seed"] * 100 + job["index"], job["layout"]
    )
    with open(os.path.join(root, "poses.txt"), "w") as handle:
        for pose in scene.poses:
            handle.write(" ".join(f"{x:.9e}" for x in pose[:3].reshape(-1)) + "\n")
    with open(os.path.join(root, "objects.json"), "w") as handle:
        json.dump({"layout": scene.layout, "cars": scene.objects()}, handle, indent=1)
    motion = {"frames": [], "cars": empty_car_stats()}
    for k in range(frames):
        image, depth, moving_mask, cars = scene.render(k, K, job["height"], job["width"])
        Image.fromarray(image).save(os.path.join(dirs["image"], frame_name(k)))
        depth_png = np.clip(depth * 256.0, 0, 65535).round().astype(np.uint16)
        Image.fromarray(depth_png).save(os.path.join(dirs["depth"], frame_name(k)))
        mask_png = (moving_mask * 255).astype(np.uint8)
        Image.fromarray(mask_png).save(os.path.join(dirs["mask"], frame_name(k)))
        Image.fromarray(cars.astype(np.uint8)).save(os.path.join(dirs["instances"], frame_name(k)))
        lidar_points(depth, K).tofile(os.path.join(dirs["velo"], frame_name(k, ".bin")))
        motion["frames"].append({"frame": k, "moving_share": float(moving_mask.mean())})
        ids, counts = np.unique(cars[cars > 0], return_counts=True)
        for ident, pixels in zip(ids.tolist(), counts.tolist(), strict=True):
            box = scene.boxes[ident - 1]
            add_car_frame(motion["cars"][box.kind], scene.relative_speed(box, k), pixels)
    with open(os.path.join(root, "motion.json"), "w") as handle:
        json.dump(motion, handle, indent=1)
    open(marker, "w").close()
    return frames


def empty_car_stats() -> dict:
    """Per kind: car-frames in which the car is seen, its pixels, and a
    histogram of its speed relative to the camera over SPEED_EDGES (the last
    bin holds everything faster)."""
    return {
        kind: {"car_frames": 0, "pixels": 0, "speed_histogram": [0] * len(SPEED_EDGES)}
        for kind in KINDS
    }


def add_car_frame(stats: dict, speed: float, pixels: int) -> None:
    stats["car_frames"] += 1
    stats["pixels"] += int(pixels)
    stats["speed_histogram"][int(np.searchsorted(SPEED_EDGES, speed, side="right")) - 1] += 1


def motion_statistics(drive_roots) -> dict:
    """The motion statistics of drives (their motion.json files): the share
    of moving pixels per frame (summary and histogram) and, per kind of car,
    how often it is seen, its pixels and the histogram of its speed relative
    to the camera (metres per frame; the camera drives 0.5-1.5)."""
    shares, cars = [], empty_car_stats()
    for root in drive_roots:
        with open(os.path.join(root, "motion.json")) as handle:
            drive = json.load(handle)
        shares += [f["moving_share"] for f in drive["frames"]]
        for kind, stats in drive["cars"].items():
            total = cars[kind]
            total["car_frames"] += stats["car_frames"]
            total["pixels"] += stats["pixels"]
            histogram = zip(total["speed_histogram"], stats["speed_histogram"], strict=True)
            total["speed_histogram"] = [a + b for a, b in histogram]
    share_edges = [0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0]
    shares = np.asarray(shares, dtype=np.float64)
    return {
        "frames": int(shares.size),
        "moving_share": {
            "mean": float(shares.mean()),
            "median": float(np.median(shares)),
            "p90": float(np.quantile(shares, 0.9)),
            "max": float(shares.max()),
            "frames_without_motion": int((shares == 0).sum()),
            "histogram_edges": share_edges,
            "histogram": np.histogram(shares, bins=share_edges)[0].tolist(),
        },
        "speed_edges_m_per_frame": list(SPEED_EDGES),
        "cars": cars,
    }


def argument_problems(
    *,
    sequences,
    frames,
    width,
    height,
    static,
    moving,
    seed,
    workers,
    layout,
    spell=lambda name: f"argument '{name}'",
) -> list[str]:
    """What is wrong with :func:`generate`'s arguments (``moving`` None: the
    layout's), each a line naming the argument as ``spell(name)`` writes it:
    generate's "argument 'frames'", the command line's "--frames". Checked
    before anything is written."""
    if layout not in LAYOUTS:  # it decides the default of moving
        return [f"{spell('layout')} must be one of {LAYOUTS}, got {layout!r}"]
    moving = DEFAULT_MOVING[layout] if moving is None else moving
    values = {
        "sequences": sequences,
        "frames": frames,
        "width": width,
        "height": height,
        "static": static,
        "moving": moving,
        "seed": seed,
        "workers": workers,
    }
    found = []
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            found.append(f"{spell(name)} must be an integer, got {value!r}")
        elif value < MINIMUMS[name]:
            found.append(f"{spell(name)} must be >= {MINIMUMS[name]}, got {value}")
    if found:  # the sums and bounds below need valid integers
        return found
    if seed > MAX_SEED:
        found.append(f"{spell('seed')} must be <= {MAX_SEED}, got {seed}")
    if static + moving > MAX_CARS:
        found.append(
            f"{spell('static')} + {spell('moving')} must be <= {MAX_CARS} (8-bit instance "
            f"masks), got {static} + {moving}"
        )
    return found


def generate(
    out: str,
    sequences: int = 3,
    frames: int = 40,
    width: int = 416,
    height: int = 128,
    static: int = 6,
    moving: int | None = None,
    seed: int = 0,
    date: str = "2011_01_01",
    progress=True,
    workers: int = 1,
    layout: str = "traffic",
) -> dict:
    """Writes the dataset with ``workers`` processes (one thread each; a
    drive per task); ``moving`` defaults to the layout's (DEFAULT_MOVING).
    Returns {"frames": n, "seconds": t, "split_dir": path, "motion":
    :func:`motion_statistics`} (also written to ``out/motion.json``). A bad
    argument raises ValueError naming it (:func:`argument_problems`) before
    anything is written."""
    found = argument_problems(
        sequences=sequences,
        frames=frames,
        width=width,
        height=height,
        static=static,
        moving=moving,
        seed=seed,
        workers=workers,
        layout=layout,
    )
    if found:
        raise ValueError(f"generate: {found[0]}")
    moving = DEFAULT_MOVING[layout] if moving is None else moving
    K = intrinsics(width, height)
    date_dir = os.path.join(out, date)
    os.makedirs(date_dir, exist_ok=True)
    write_calibration(date_dir, K, width, height)
    drives = [f"{date}_drive_{s + 1:04d}_sync" for s in range(sequences)]
    jobs = [
        {
            "root": os.path.join(date_dir, drive),
            "frames": frames,
            "K": K,
            "width": width,
            "height": height,
            "static": static,
            "moving": moving,
            "seed": seed,
            "index": s,
            "layout": layout,
            "threads": 1 if workers > 1 else torch.get_num_threads(),
        }
        for s, drive in enumerate(drives)
    ]
    start = time.perf_counter()
    with tqdm(
        total=sequences * frames, desc="rendering", unit="frame", disable=not progress
    ) as bar:
        if workers > 1:
            with ProcessPoolExecutor(workers) as pool:
                for done in pool.map(render_sequence, jobs):
                    bar.update(done)
        else:
            for job in jobs:
                bar.update(render_sequence(job))
    lines = [[f"{date}/{drive} {k} l" for k in range(1, frames - 1)] for drive in drives]
    split_dir = os.path.join(out, "splits", "synthetic")
    os.makedirs(split_dir, exist_ok=True)
    test = lines[-1:] if sequences > 1 else []
    val = lines[-2:-1] if sequences > 2 else []
    train = lines[: len(lines) - len(test) - len(val)]
    for name, part in (("train", train), ("val", val), ("test", test)):
        with open(os.path.join(split_dir, f"{name}_files.txt"), "w") as handle:
            handle.write("".join(line + "\n" for seq in part for line in seq))
    motion = {"layout": layout, **motion_statistics([job["root"] for job in jobs])}
    with open(os.path.join(out, "motion.json"), "w") as handle:
        json.dump(motion, handle, indent=1)
    return {
        "frames": sequences * frames,
        "seconds": time.perf_counter() - start,
        "split_dir": split_dir,
        "motion": motion,
    }
