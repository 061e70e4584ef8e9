"""Synthetic dynamic driving sequences with exact ground truth, written in the
KITTI raw layout (the library behind `python -m mfdgeo.train.synthetic --out DIR`).

Scenes are ray cast analytically (no external renderer): a road 1.65 m
below the camera, building facades on both sides, parked cars (boxes) and
moving cars. Every surface carries a multi-scale procedural texture fixed to
it (moving cars carry theirs), simple Lambert shading and 2 x 2
supersampling. The sky has no ground truth, as in KITTI. The camera drives
0.5-1.5 m per frame with small yaw changes. Two layouts (``--layout``):

- ``traffic`` (the default): a road with two lanes in the camera's direction
  beside its own and one oncoming lane; cars following in the adjacent lanes
  5-15 m ahead at 0.9-1.1x the camera's speed (nearly static in the image,
  so multi-frame matching puts them far too far away), one in the camera's
  lane further ahead, oncoming cars, cars crossing ahead and parked cars.
- ``sparse`` (this generator's first layout): one car with the camera in its
  lane 8-20 m ahead, one oncoming, one crossing, parked cars beside a
  narrower road; the car ahead moves about a pixel at 192 wide, a quarter of
  a cost-volume pixel, so matching barely sees it.

Output, for date D and drive n:

  D/calib_cam_to_cam.txt, D/calib_velo_to_cam.txt
  D/D_drive_000n_sync/image_02/data/0000000000.png ...        images
  D/D_drive_000n_sync/velodyne_points/data/0000000000.bin ... lidar scan lines
  D/D_drive_000n_sync/proj_depth/groundtruth/image_02/*.png   dense depth * 256 (uint16)
  D/D_drive_000n_sync/dynamic_mask/image_02/*.png             moving objects (0/255)
  D/D_drive_000n_sync/instance_mask/image_02/*.png            car index + 1 per pixel (0: none)
  D/D_drive_000n_sync/objects.json                            the cars: kind, size, motion
  D/D_drive_000n_sync/motion.json                             the drive's motion statistics
  D/D_drive_000n_sync/poses.txt                               camera-to-world, 12 numbers a line
  splits/synthetic/{train,val,test}_files.txt                 ManyDepth's "folder frame side"
  motion.json                                                 motion statistics of all drives

Deterministic for a seed, whatever the number of worker processes. An
interrupted run, started again with the same arguments, skips the drives it
finished (each gets a `.complete` marker) and redoes the one it was in.
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

import mfdgeo.ops as ops
from mfdgeo.geometry import camera_rays, pixel_grid

from .kitti_format import VELO_AXES_TO_CAMERA, frame_name, write_calib_file

CAMERA_HEIGHT = 1.65
FACADE_HEIGHT = 12.0
CAR_SIZE = (1.8, 1.5, 4.2)  # width, height, length
VELO_TRANSLATION = np.array([0.0, -0.08, -0.27])  # velodyne -> camera offset, KITTI-like
LIDAR_LINES = 48
LIDAR_RANGE = 120.0  # metres, a Velodyne HDL-64E's
MAX_DEPTH = 200.0  # no ground truth beyond (16-bit PNGs of depth * 256 stop at 256 m)
# The camera's own car: no other car comes nearer than this (camera coordinates, metres).
EGO_HALF_WIDTH, EGO_REAR, MIN_GAP = 1.2, 3.0, 4.0
LAYOUTS = ("traffic", "sparse")
DEFAULT_MOVING = {"traffic": 8, "sparse": 3}  # moving cars per drive
# Kinds of car, as the motion statistics and benchmarks/mask_oracle.py group them.
KINDS = ("same_direction", "oncoming", "crossing", "parked")
LANE = 3.4  # metres between lane centres (traffic layout)
# Relative speed histogram edges, metres per frame.
SPEED_EDGES = tuple(round(0.25 * i, 2) for i in range(13))
# The least value of each integer argument of generate.
MINIMUMS = {
    "sequences": 1,  # a drive for the train split
    "frames": 3,  # a split line is a frame with a neighbour on either side
    "width": 1,
    "height": 1,
    "static": 0,
    "moving": 0,
    "seed": 0,  # numpy's seed sequences take no negative numbers
    "workers": 1,
}
# A 32-bit seed: the drives' and surfaces' seeds (seed x 100 000 + a few hundred) stay
# far below 2**64, the most torch takes.
MAX_SEED = 2**32 - 1
MAX_CARS = 255  # per drive: the instance masks are 8-bit, 0 for no car


@dataclass
class Box:
    centre: np.ndarray  # world position of the bottom centre at frame 0
    velocity: np.ndarray  # metres per frame
    texture_seed: int
    tint: np.ndarray
    kind: str = "parked"
    size: tuple = field(default=CAR_SIZE)  # extent along x, y, z

    def bounds(self, frame: int):
        c = self.centre + frame * self.velocity
        w, h, length = self.size
        lo = np.array([c[0] - w / 2, c[1] - h, c[2] - length / 2])
        hi = np.array([c[0] + w / 2, c[1], c[2] + length / 2])
        return lo, hi

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0))


def texture(a: torch.Tensor, b: torch.Tensor, seed: int) -> torch.Tensor:
    """Multi-scale procedural texture of surface coordinates (metres) -> [N, 3]."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(3):
        value = torch.zeros_like(a)
        for octave in range(5):
            freq = 1.3 * 2.0**octave * (0.8 + 0.4 * float(torch.rand(1, generator=g)))
            angle = float(torch.rand(1, generator=g)) * math.pi
            phase = torch.rand(2, generator=g) * 2 * math.pi
            ra = a * math.cos(angle) + b * math.sin(angle)
            rb = -a * math.sin(angle) + b * math.cos(angle)
            value = value + torch.sin(freq * ra + phase[0]) * torch.sin(freq * rb + phase[1]) / (
                1 + octave
            )
        out.append(value)
    return 0.5 + 0.22 * torch.stack(out, dim=1)


class Scene:
    """One sequence: static layout, cars and the camera trajectory."""

    def __init__(
        self,
        rng: np.random.Generator,
        frames: int,
        static: int,
        moving: int,
        seed: int,
        layout: str = "traffic",
    ):
        if layout not in LAYOUTS:
            raise ValueError(f"Scene: 'layout' must be one of {LAYOUTS}, got {layout!r}")
        self.seed, self.layout = seed, layout
        if layout == "sparse":
            self.left, self.right = -rng.uniform(6.5, 9.0), rng.uniform(6.5, 9.0)
        else:  # a lane either side of the camera's, an oncoming one, a parking lane each side
            self.left, self.right = -rng.uniform(11.0, 12.0), rng.uniform(9.0, 10.5)
        speed = rng.uniform(0.5, 1.5)
        yaw = np.cumsum(rng.normal(0.0, 0.004, frames))
        self.poses = []  # camera-to-world 4x4 per frame
        position = np.zeros(3)
        for k in range(frames):
            R = np.array(
                [
                    [math.cos(yaw[k]), 0, math.sin(yaw[k])],
                    [0, 1, 0],
                    [-math.sin(yaw[k]), 0, math.cos(yaw[k])],
                ]
            )
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, position
            self.poses.append(T)
            position = position + R @ np.array([0.0, 0.0, speed * rng.uniform(0.9, 1.1)])
        length = speed * frames + 60

        def parked(i: int) -> Box:
            side = -1 if i % 2 == 0 else 1
            if layout == "sparse":
                x = side * rng.uniform(2.8, 4.5)
            else:
                x = rng.uniform(6.4, 7.4) if side > 0 else -rng.uniform(9.6, 10.2)
            centre = np.array([x, CAMERA_HEIGHT, rng.uniform(6, length)])
            return Box(centre, np.zeros(3), 100 + i, rng.uniform(0.6, 1.2, 3))

        def traffic_car(i: int) -> Box:
            # A lane's second follower keeps its distance: rear 18-30 m ahead.
            kinds = (
                "left",
                "right",
                "oncoming",
                "crossing",
                "left 2",
                "right 2",
                "oncoming",
                "ahead",
            )
            kind = kinds[i % len(kinds)]
            tint, seed = rng.uniform(0.5, 1.3, 3), 200 + i
            if kind.startswith(("left", "right")):  # followers in the adjacent lanes
                x = (-LANE if kind.startswith("left") else LANE) + rng.normal(0.0, 0.2)
                rear = rng.uniform(18, 30) if kind.endswith("2") else rng.uniform(5, 15)
                centre = np.array([x, CAMERA_HEIGHT, rear + CAR_SIZE[2] / 2])
                velocity = np.array([0.0, 0.0, speed * rng.uniform(0.9, 1.1)])
                return Box(centre, velocity, seed, tint, "same_direction")
            if kind == "ahead":  # in the camera's lane, further ahead
                centre = np.array([rng.normal(0.0, 0.2), CAMERA_HEIGHT, rng.uniform(12, 25)])
                velocity = np.array([0.0, 0.0, speed * rng.uniform(0.9, 1.1)])
                return Box(centre, velocity, seed, tint, "same_direction")
            if kind == "oncoming":
                centre = np.array(
                    [-2 * LANE + rng.normal(0.0, 0.2), CAMERA_HEIGHT, rng.uniform(15, 60)]
                )
                velocity = np.array([0.0, 0.0, -rng.uniform(0.5, 1.5)])
                return Box(centre, velocity, seed, tint, "oncoming")
            start = rng.choice([-1.0, 1.0]) * rng.uniform(6, 9)  # crossing, turned sideways
            centre = np.array([start, CAMERA_HEIGHT, rng.uniform(15, 30)])
            velocity = np.array([-np.sign(start) * rng.uniform(0.3, 0.8), 0.0, 0.0])
            size = (CAR_SIZE[2], CAR_SIZE[1], CAR_SIZE[0])
            return Box(centre, velocity, seed, tint, "crossing", size)

        def moving_car(i: int) -> Box:
            kind = i % 3
            if kind == 0:  # with the camera, a little faster or slower
                centre = np.array([rng.uniform(-1.5, 1.5), CAMERA_HEIGHT, rng.uniform(8, 20)])
                velocity = np.array([0.0, 0.0, speed * rng.uniform(0.7, 1.3)])
            elif kind == 1:  # against the camera, in the other lane
                centre = np.array([rng.uniform(-3.0, -2.3), CAMERA_HEIGHT, rng.uniform(25, 45)])
                velocity = np.array([0.0, 0.0, -rng.uniform(0.5, 1.2)])
            else:  # crossing ahead
                start = rng.choice([-1.0, 1.0]) * rng.uniform(4, 6)
                centre = np.array([start, CAMERA_HEIGHT, rng.uniform(12, 25)])
                velocity = np.array([-np.sign(start) * rng.uniform(0.2, 0.5), 0.0, 0.0])
            kind_name = ("same_direction", "oncoming", "crossing")[kind]
            return Box(centre, velocity, 200 + i, rng.uniform(0.6, 1.2, 3), kind_name)

        self.boxes = []
        for i in range(static):
            self._add_clear(lambda i=i: parked(i))
        for i in range(moving):
            sample = moving_car if layout == "sparse" else traffic_car
            self._add_clear(lambda i=i, sample=sample: sample(i))

    def _add_clear(self, sample, attempts: int = 50) -> None:
        """Adds the first of ``attempts`` cars drawn by ``sample()`` that
        never enters the camera's corridor (a car the camera would drive
        into, or one a metre ahead of the lens, is no driving scene);
        none if all of them do."""
        for _ in range(attempts):
            box = sample()
            if self.clear_of_camera(box):
                self.boxes.append(box)
                return

    def clear_of_camera(self, box: Box) -> bool:
        """Whether ``box`` stays out of the camera's corridor in every frame:
        |x| < EGO_HALF_WIDTH beside it and from EGO_REAR behind to MIN_GAP
        ahead, in camera coordinates."""
        for k, pose in enumerate(self.poses):
            lo, hi = box.bounds(k)
            corners = np.array(
                [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
            )
            local = (corners - pose[:3, 3]) @ pose[:3, :3]  # world -> camera, R orthonormal
            (x0, _, z0), (x1, _, z1) = local.min(axis=0), local.max(axis=0)
            if x0 < EGO_HALF_WIDTH and x1 > -EGO_HALF_WIDTH and z0 < MIN_GAP and z1 > -EGO_REAR:
                return False
        return True

    def render(self, frame: int, K: np.ndarray, H: int, W: int, samples: int = 2):
        """Image [H, W, 3] uint8, depth [H, W] (0 = sky), moving mask [H, W]
        bool and car index + 1 [H, W] (0 where no car is seen)."""
        offsets = (torch.arange(samples, dtype=torch.float64) + 0.5) / samples - 0.5
        colour = torch.zeros(H * W, 3, dtype=torch.float64)
        for dy in offsets:
            for dx in offsets:
                colour += self._cast(frame, K, H, W, float(dx), float(dy))[0]
        colour /= samples * samples
        _, depth, moving, cars = self._cast(frame, K, H, W, 0.0, 0.0, shade=False)
        image = (colour.clamp(0, 1) * 255).round().to(torch.uint8).reshape(H, W, 3).numpy()
        return (
            image,
            depth.reshape(H, W).numpy(),
            moving.reshape(H, W).numpy(),
            cars.reshape(H, W).numpy(),
        )

    def _cast(self, frame, K, H, W, dx, dy, shade=True):
        """Colour [N, 3] (None unless shade), depth [N], moving mask [N] and
        car index + 1 [N] (0: no car) of the rays through pixel centres
        offset by (dx, dy)."""
        pixels = pixel_grid(H, W, torch.float64, "cpu")
        pixels[0] += dx
        pixels[1] += dy
        rays = torch.linalg.inv(torch.as_tensor(K)) @ pixels
        pose = torch.as_tensor(self.poses[frame])
        d = (pose[:3, :3] @ rays).T  # world directions; t along them is camera depth (ray z = 1)
        o = pose[:3, 3]
        n = d.shape[0]
        inf = torch.full((n,), float("inf"), dtype=torch.float64)
        best_t, best_id = inf.clone(), torch.full((n,), -1)
        hits = []

        def consider(t, ident):
            better = (t > 1e-3) & (t < best_t)
            best_t[better] = t[better]
            best_id[better] = ident

        t_road = torch.where(d[:, 1] > 1e-9, (CAMERA_HEIGHT - o[1]) / d[:, 1], inf)
        consider(t_road, 0)
        for ident, x_wall in ((1, self.left), (2, self.right)):
            t = (x_wall - o[0]) / d[:, 0]
            y = o[1] + t * d[:, 1]
            t = torch.where((y > CAMERA_HEIGHT - FACADE_HEIGHT) & torch.isfinite(t), t, inf)
            consider(t, ident)
        for index, box in enumerate(self.boxes):
            lo, hi = (torch.as_tensor(x) for x in box.bounds(frame))
            t1, t2 = (lo - o) / d, (hi - o) / d
            t_near = torch.minimum(t1, t2).nan_to_num(-float("inf")).max(dim=1).values
            t_far = torch.maximum(t1, t2).nan_to_num(float("inf")).min(dim=1).values
            t = torch.where((t_near <= t_far) & (t_far > 0), t_near, inf)
            consider(t, 3 + index)
            hits.append((lo, hi))
        point = o + best_t[:, None].clamp(max=1e6) * d
        # Like KITTI's: no ground truth on the sky or beyond MAX_DEPTH.
        depth = torch.where(
            (best_id >= 0) & (best_t <= MAX_DEPTH), best_t, torch.zeros_like(best_t)
        )
        moving = torch.zeros(n, dtype=torch.bool)
        for index, box in enumerate(self.boxes):
            if box.moving:
                moving |= best_id == 3 + index
        cars = torch.where(best_id >= 3, best_id - 2, 0)
        if not shade:
            return None, depth, moving, cars
        colour = self._sky(d)
        light = torch.tensor([0.3, -0.8, -0.5], dtype=torch.float64)
        light = light / light.norm()
        for ident in best_id.unique().tolist():
            if ident < 0:
                continue
            sel = best_id == ident
            p = point[sel]
            if ident == 0:
                a, b, normal, seed, tint = (
                    p[:, 0],
                    p[:, 2],
                    torch.tensor([0.0, -1.0, 0.0]),
                    1,
                    torch.tensor([0.8, 0.8, 0.85]),
                )
            elif ident in (1, 2):
                normal = torch.tensor([1.0 if ident == 1 else -1.0, 0.0, 0.0])
                a, b, seed, tint = p[:, 2], p[:, 1], 10 + ident, torch.tensor([1.0, 0.85, 0.7])
            else:
                box = self.boxes[ident - 3]
                lo, hi = hits[ident - 3]
                local = p - lo  # texture fixed to the box
                centre = (lo + hi) / 2
                rel = (p - centre) / ((hi - lo) / 2)
                axis = rel.abs().argmax(dim=1)
                normal = torch.zeros(p.shape, dtype=torch.float64)
                normal[torch.arange(p.shape[0]), axis] = rel[torch.arange(p.shape[0]), axis].sign()
                a = torch.where(axis == 0, local[:, 2], local[:, 0])
                b = torch.where(axis == 1, local[:, 2], local[:, 1])
                seed, tint = box.texture_seed, torch.as_tensor(box.tint)
            shade = 0.45 + 0.55 * (normal.to(torch.float64) @ light).clamp(min=0).reshape(-1, 1)
            colour[sel] = (
                texture(a.float(), b.float(), self.seed * 1000 + seed).double() * tint * shade
            )
        return colour, depth, moving, cars

    def objects(self) -> list[dict]:
        """The cars as objects.json lists them (index = instance id - 1)."""
        return [
            {
                "index": i,
                "kind": b.kind,
                "moving": b.moving,
                "size": list(b.size),
                "centre": b.centre.tolist(),
                "velocity": b.velocity.tolist(),
            }
            for i, b in enumerate(self.boxes)
        ]

    def relative_speed(self, box: Box, frame: int) -> float:
        """|car velocity - camera velocity| (metres per frame) from ``frame`` - 1
        to ``frame`` (frame 0: towards frame 1)."""
        k = max(frame, 1)
        camera = self.poses[k][:3, 3] - self.poses[k - 1][:3, 3]
        return float(np.linalg.norm(box.velocity - camera))

    @staticmethod
    def _sky(d: torch.Tensor) -> torch.Tensor:
        elevation = (-d[:, 1] / d.norm(dim=1)).clamp(0, 1)[:, None]
        return (
            torch.tensor([0.75, 0.85, 0.95]) * (1 - elevation)
            + torch.tensor([0.35, 0.55, 0.9]) * elevation
        )


def intrinsics(W: int, H: int) -> np.ndarray:
    """KITTI-like intrinsics (ManyDepth's normalised K at this size)."""
    return np.array([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1.0]])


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


# --- the ops demo's scene ------------------------------------------------------


def render(K: torch.Tensor, center_z: float, H: int, W: int):
    """Image [3, H, W] and depth [H, W] seen from a camera at (0, 0, center_z)
    looking along +z (x right, y down), by intersecting each pixel's ray with
    the road (y = +1.65), two facades (x = -6, x = +7) and a far wall (z = 40)."""
    rays = camera_rays(torch.linalg.inv(K), H, W)
    rx, ry, rz = rays  # rz == 1: the ray parameter is the depth
    inf = torch.full_like(rx, float("inf"))
    t_road = torch.where(ry > 1e-9, CAMERA_HEIGHT / ry.clamp(min=1e-9), inf)
    t_left = torch.where(rx < -1e-9, -6.0 / rx.clamp(max=-1e-9), inf)
    t_right = torch.where(rx > 1e-9, 7.0 / rx.clamp(min=1e-9), inf)
    t_wall = (40.0 - center_z) / rz
    hits = torch.stack([t_road, t_left, t_right, t_wall])
    depth, surface = hits.min(dim=0)
    x, y, z = rx * depth, ry * depth, center_z + rz * depth  # world coordinates
    coords = [(x, z), (z, y), (z, y), (x, y)]  # each surface's own 2-D coordinates
    image = torch.zeros(3, H * W, dtype=torch.float64)
    for index, (a, b) in enumerate(coords):
        mask = surface == index
        image[:, mask] = texture(a[mask], b[mask], seed=index).T
    return image.reshape(3, H, W).float(), depth.reshape(H, W).float()


def ops_demo(H: int = 96, W: int = 320, D: int = 96, log=print) -> dict:
    """The ops demo (``python -m mfdgeo.train.demo``): a cost volume of two
    frames of :func:`render`'s scene over ``D`` bins, both backends timed on
    the same call, its lowest-cost depth against the true depth, and the
    photometric error of a warp with the true depth and with twice it;
    ``log`` gets the lines of the report. Returns the figures."""
    K = torch.tensor(
        [[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], dtype=torch.float64
    )

    log(ops.backend_info())
    start = time.perf_counter()
    target, depth = render(K, center_z=0.0, H=H, W=W)
    source, _ = render(K, center_z=-1.0, H=H, W=W)
    log(f"rendered 2 frames of {W}x{H} in {time.perf_counter() - start:.2f} s")

    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = 1.0  # target -> previous camera: the previous camera is 1 m behind
    bins = torch.linspace(2.0, 40.0, D)
    results = {}
    for backend in ("cpp", "reference") if ops.backend_info().backend == "cpp" else ("reference",):
        inputs = (target[None], source[None], K.float(), T, bins)
        ops.cost_volume(*inputs, backend=backend)  # warm-up: thread pool, allocator
        start = time.perf_counter()
        cost, count = ops.cost_volume(*inputs, backend=backend)
        results[backend] = (time.perf_counter() - start, cost, count)
    elapsed, cost, count = results["cpp" if "cpp" in results else "reference"]
    _, confidence, estimate = ops.postprocess_cost_volume(cost, count, bins)

    # Pixels far from the epipole (the image centre) have parallax to measure.
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    parallax = ((u - W / 2) ** 2 + (v - H / 2) ** 2).sqrt() > 0.15 * W
    scored = confidence[0, 0] & parallax
    rel = ((estimate[0, 0] - depth).abs() / depth)[scored]
    log(
        f"cost volume: D={D} bins in [{bins[0]:.0f}, {bins[-1]:.0f}] m, "
        f"{int(confidence.sum())} confident pixels"
    )
    log(
        f"lowest-cost depth on {int(scored.sum())} confident pixels with parallax: "
        f"median |error|/depth = {rel.median():.3f}, within 10%: {(rel < 0.1).float().mean():.1%}"
    )
    for backend, (seconds, c, _) in results.items():
        same = "" if backend == "cpp" else f", max |cost - cpp| = {(c - cost).abs().max():.2e}"
        log(f"{backend:>9}: forward {seconds * 1e3:8.1f} ms{same}")
    if len(results) == 2:
        log(f"speed-up on this call: {results['reference'][0] / results['cpp'][0]:.1f}x")

    # The photometric half: warp the previous frame into the target with the
    # rendered depth, and with a depth twice too far, and score both.
    errors = {}
    for name, scale in (("true depth", 1.0), ("depth x 2", 2.0)):
        warped, valid = ops.backproject_warp(source[None], scale * depth[None, None], K.float(), T)
        error = ops.photometric_error(target[None], warped)
        errors[name] = float(error[valid].mean())
    log(
        "photometric error of the warped previous frame: "
        + ", ".join(f"{name} {value:.4f}" for name, value in errors.items())
    )
    return {
        "photometric_error_true_depth": errors["true depth"],
        "photometric_error_wrong_depth": errors["depth x 2"],
        "median_rel_error": float(rel.median()),
        "within_10_percent": float((rel < 0.1).float().mean()),
        "scored_pixels": int(scored.sum()),
        "max_backend_difference": max(
            float((c - cost).abs().max()) for _, c, _ in results.values()
        ),
    }
