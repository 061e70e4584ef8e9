"""Synthetic dynamic driving sequences with exact ground truth, written in the
KITTI raw layout (the library behind `python -m mfdgeo.cli.synthetic --out DIR`).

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

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from mfdgeo.geometry import pixel_grid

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
