"""Ground band of M_g: the lower margin (heights in (margin * y_g, 2 y_g)
above the road) against the paper's band (margin 0), on synthetic drives
with exact depth and motion masks.

For every frame, D_c is the ground-truth depth (the sky, which has none,
set to 200 m, as a network would predict it far). D_i simulates a
multi-frame network's failure: the depth of each moving object (a connected
component of the motion mask) multiplied by ``--over`` (objects moving with
the camera look far) or ``--under`` (objects coming towards it look near),
chosen at random per object, times lognormal noise (``--noise``) on every
pixel. Reported per margin, summed over the frames: M_g's recall of moving
pixels, its share of static pixels (what it exposes to false positives),
and precision / recall / IoU of M_i = (M_o or M_u) and M_g against the
ground-truth motion mask; once over all frames and once over the frames
whose plane is within 5 cm of the true height (plane_ok). Also how often
the plane fit fell back (each frame's fallback is the previous frame's
plane, as a caller would pass it).

`python -m benchmarks.ground_band` (6 drives of 20 frames at 416 x 128,
under a minute); `--data DIR` keeps the generated drives for a re-run (the
generator skips finished drives); `--json`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np
import torch
from PIL import Image

from mfdgeo import masks
from mfdgeo.data.kitti import KITTIRawDataset, load_dense_depth
from mfdgeo.data.kitti_format import frame_name
from mfdgeo.data.scene_writer import generate
from mfdgeo.data.scenes import CAMERA_HEIGHT, MAX_DEPTH


def components(mask: torch.Tensor) -> torch.Tensor:
    """Labels [H, W] (0 = background) of the 8-connected components of a bool
    [H, W] mask: every pixel takes the largest index in its component."""
    labels = torch.arange(1, mask.numel() + 1, dtype=torch.float64).reshape(mask.shape) * mask
    while True:
        grown = torch.nn.functional.max_pool2d(labels[None, None], 3, 1, 1)[0, 0] * mask
        if torch.equal(grown, labels):
            return labels.long()
        labels = grown


def frames(root: str):
    """(folder, frame index, depth [H, W], moving [H, W]) of every frame of
    every drive under ``root`` (KITTI raw layout, left camera)."""
    for date in sorted(os.listdir(root)):
        date_dir = os.path.join(root, date)
        if date == "splits" or not os.path.isdir(date_dir):
            continue
        for drive in sorted(d for d in os.listdir(date_dir) if d.endswith("_sync")):
            depth_dir = os.path.join(date_dir, drive, "proj_depth", "groundtruth", "image_02")
            count = len([f for f in os.listdir(depth_dir) if f.endswith(".png")])
            for k in range(count):
                depth = load_dense_depth(os.path.join(depth_dir, frame_name(k)))
                mask_path = os.path.join(date_dir, drive, "dynamic_mask", "image_02", frame_name(k))
                with Image.open(mask_path) as image:
                    moving = np.asarray(image.convert("L")) > 127
                yield f"{date}/{drive}", k, torch.from_numpy(depth), torch.from_numpy(moving)


def run(args, root: str) -> dict:
    generate(
        root,
        args.sequences,
        args.frames,
        args.width,
        args.height,
        seed=args.seed,
        progress=not args.json,
    )
    dataset = KITTIRawDataset(root, [], height=args.height, width=args.width)
    rng = torch.Generator().manual_seed(args.seed)
    margins = [float(m) for m in args.margins.split(",")]
    truth, ground, inconsistent = [], {m: [] for m in margins}, {m: [] for m in margins}
    heights, fallbacks, previous, previous_folder, drives = [], 0, None, None, set()
    for folder, _, depth, moving in frames(root):
        K = torch.from_numpy(dataset.normalized_intrinsics(folder, "l")).double()
        K[0] *= args.width
        K[1] *= args.height
        d_c = torch.where(depth > 0, depth.double(), torch.full_like(depth.double(), MAX_DEPTH))
        labels = components(moving)
        objects = labels.unique()[1:]
        factors = torch.where(torch.rand(len(objects), generator=rng) < 0.5, args.over, args.under)
        d_i = d_c.clone()
        for label, factor in zip(objects.tolist(), factors.tolist(), strict=True):
            d_i[labels == label] *= factor
        d_i *= torch.exp(args.noise * torch.randn(d_i.shape, generator=rng, dtype=torch.float64))
        if folder != previous_folder:  # a new drive: no previous plane
            previous = None
        result = None
        for margin in margins:  # the plane is fitted once, then reused for every margin
            planes = None if result is None else result.planes
            result = masks.depth_inconsistency_mask(
                d_i[None, None],
                d_c[None, None],
                K,
                planes=planes,
                margin=margin,
                fallback=previous,
            )
            ground[margin].append(result.ground[0, 0])
            inconsistent[margin].append(result.inconsistent[0, 0])
        plane = result.planes[0]
        fallbacks += plane.fallback
        heights.append(plane.height)
        previous, previous_folder = plane, folder
        drives.add(folder)
        truth.append(moving)
    truth, heights = torch.stack(truth), torch.tensor(heights)
    # The synthetic road is flat, 1.65 m below the camera: a plane off by more
    # than 5 cm is a wrong fit (the generator lets the camera drive over slower
    # cars, whose roofs then look like the road).
    subsets = {"all": torch.ones(len(truth), dtype=torch.bool)}
    subsets["plane_ok"] = (heights - CAMERA_HEIGHT).abs() < 0.05
    rows = []
    for subset, keep in subsets.items():
        for margin in margins:
            g, m, t = (
                torch.stack(ground[margin])[keep],
                torch.stack(inconsistent[margin])[keep],
                truth[keep],
            )
            rows.append(
                {
                    "frames": subset,
                    "margin": margin,
                    "ground_recall": masks.mask_quality(g, t)["recall"],
                    # how much of the static scene M_g exposes to false positives
                    "ground_static_share": g[~t].float().mean().item(),
                    **{f"mi_{key}": value for key, value in masks.mask_quality(m, t).items()},
                }
            )
    return {
        "frames": len(truth),
        "resolution": f"{args.width}x{args.height}",
        "drives": len(drives),
        "moving_pixel_share": truth.float().mean().item(),
        "fallbacks": fallbacks,
        "plane_ok_frames": int(subsets["plane_ok"].sum()),
        "height_median_abs_error_m": (heights - CAMERA_HEIGHT).abs().median().item(),
        "noise": args.noise,
        "over": args.over,
        "under": args.under,
        "rows": rows,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="dataset folder (default: a new temp dir)")
    parser.add_argument("--sequences", type=int, default=6)
    parser.add_argument("--frames", type=int, default=20, help="frames per drive")
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--margins", default="0.1,0", help="comma-separated, units of y_g")
    parser.add_argument("--noise", type=float, default=0.05, help="lognormal sigma of D_i")
    parser.add_argument("--over", type=float, default=3.0, help="D_i / D of 'with' objects")
    parser.add_argument("--under", type=float, default=0.5, help="D_i / D of 'towards' objects")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    # One thread: the generator runs ~20x slower with two threads on a busy two-core machine.
    torch.set_num_threads(1)
    if args.data:
        result = run(args, args.data)
    else:
        with tempfile.TemporaryDirectory(prefix="ground_band_") as root:
            result = run(args, root)
    if args.json:
        print(json.dumps(result))
        return
    print(
        f"{result['frames']} frames ({result['drives']} drives) at {result['resolution']}, "
        f"{100 * result['moving_pixel_share']:.1f} % moving pixels; D_i: x{args.over} / "
        f"x{args.under} per moving object, lognormal sigma {args.noise}; plane fit fell back "
        f"{result['fallbacks']} times, median |y_g - {CAMERA_HEIGHT}| = "
        f"{100 * result['height_median_abs_error_m']:.2f} cm; "
        f"{result['plane_ok_frames']} frames with y_g within 5 cm (plane_ok)"
    )
    print(
        f"{'frames':>8} {'margin':>7} {'M_g recall':>11} {'M_g static':>11} {'M_i prec':>9} "
        f"{'M_i recall':>11} {'M_i IoU':>8}"
    )
    for row in result["rows"]:
        print(
            f"{row['frames']:>8} {row['margin']:>7.3g} {row['ground_recall']:>11.4f} "
            f"{row['ground_static_share']:>11.4f} {row['mi_precision']:>9.4f} "
            f"{row['mi_recall']:>11.4f} {row['mi_iou']:>8.4f}"
        )


if __name__ == "__main__":
    main()
