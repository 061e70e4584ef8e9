"""Why M_i finds what it finds: its parts on moving and static pixels of
trained networks, against the data's ground-truth motion masks.

For every ``--every``-th line of the training split, D_c is the teacher's
depth (stage 1) and D_i the multi-frame network's (stage 2, matching frame
-1), as stage 3 (``mfdgeo.tasks.inconsistency``) computes them. Reported over all those frames:
the share of moving and of static pixels in M_o (over-estimated), M_u
(under-estimated), M_g (near the ground) and M_i, and the quantiles of the
median-aligned ratio D_i* / D_c on moving pixels. M_o needs a ratio above
alpha = 2 and M_u one below beta = 0.85: a stage-2 network that agrees with
its teacher on the moving cars leaves M_i empty, whatever the ground mask.

``python -m benchmarks.mask_diagnosis --teacher_folder runs/full/teacher/models/weights_4
--inconsistent_folder runs/full/inconsistent/models/weights_2 --data_path data/full``
(``--json`` for a JSON object).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mfdgeo.data.loading import build_dataset, data_motion_masks
from mfdgeo.engine import checkpoint
from mfdgeo.engine.networks import iter_depth
from mfdgeo.masks import depth_inconsistency_mask
from mfdgeo.tasks.inconsistency import mask_inputs

PARTS = ("over", "under", "ground", "inconsistent")
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


@torch.no_grad()
def diagnose(
    teacher_folder,
    inconsistent_folder,
    data_path,
    split="synthetic",
    every=12,
    alpha=2.0,
    beta=0.85,
) -> dict:
    teacher = checkpoint.load_networks(teacher_folder)
    inconsistent = checkpoint.load_networks(inconsistent_folder)
    h, w = inconsistent.height, inconsistent.width
    lines = Path(data_path) / "splits" / split / "train_files.txt"
    dataset = build_dataset("synthetic", data_path, lines, h, w, frames=(0, -1), num_scales=1)
    motion = data_motion_masks(data_path, dataset.entries)
    if motion is None:
        raise FileNotFoundError(f"{data_path} has no dynamic_mask folders (ground-truth motion)")
    counts = {part: [0, 0] for part in PARTS}  # [moving, static] pixels in the part
    pixels, ratios, frames = [0, 0], [], 0
    indices = range(0, len(dataset), every)
    samples = (dataset[index] for index in indices)
    keys = (("color", 0, 0), ("color", -1, 0), ("K", 0))
    batches = ({key: sample[key][None] for key in keys} for sample in samples)
    predicted = iter_depth(inconsistent, batches, device="cpu")
    for index, (batch, multi) in zip(indices, predicted, strict=True):
        # D_c and D_i exactly as stage 3 predicts them
        d_c, d_i, _, K = mask_inputs(teacher, batch, multi, device="cpu")
        masks = depth_inconsistency_mask(d_i, d_c, K, alpha, beta)
        moving = torch.from_numpy(np.asarray(motion[index])).float()[None, None]
        moving = F.interpolate(moving, size=(h, w), mode="nearest")[0, 0].bool()
        pixels[0] += int(moving.sum())
        pixels[1] += int((~moving).sum())
        for part in PARTS:
            found = getattr(masks, part)[0, 0].bool()
            counts[part][0] += int((found & moving).sum())
            counts[part][1] += int((found & ~moving).sum())
        ratios.append((masks.aligned / d_c)[0, 0][moving].numpy())
        frames += 1
    ratio = np.concatenate(ratios) if ratios else np.zeros(0)
    return {
        "frames": frames,
        "moving_pixels": pixels[0],
        "static_pixels": pixels[1],
        **{f"{part}_of_moving": counts[part][0] / max(pixels[0], 1) for part in PARTS},
        **{f"{part}_of_static": counts[part][1] / max(pixels[1], 1) for part in PARTS},
        "moving_ratio_quantiles": {f"{q:.2f}": float(np.quantile(ratio, q)) for q in QUANTILES}
        if ratio.size
        else {},
        "alpha": alpha,
        "beta": beta,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--teacher_folder", required=True)
    p.add_argument("--inconsistent_folder", required=True)
    p.add_argument("--data_path", required=True)
    p.add_argument("--split", default="synthetic")
    p.add_argument("--every", type=int, default=12, help="every N-th training line")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error(f"--every must be >= 1, got {args.every}")
    torch.set_num_threads(1)
    result = diagnose(
        args.teacher_folder, args.inconsistent_folder, args.data_path, args.split, args.every
    )
    if args.json:
        print(json.dumps(result))
        return result
    print(
        f"{result['frames']} frames, {result['moving_pixels']} moving and "
        f"{result['static_pixels']} static pixels"
    )
    print("part          of moving  of static")
    for part in PARTS:
        moving, static = result[f"{part}_of_moving"], result[f"{part}_of_static"]
        print(f"{part:12s}  {moving:9.3f}  {static:9.3f}")
    quantiles = "  ".join(f"{k}: {v:.3f}" for k, v in result["moving_ratio_quantiles"].items())
    print(f"D_i* / D_c on moving pixels, quantiles  {quantiles}")
    return result


if __name__ == "__main__":
    main()
