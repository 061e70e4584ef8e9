"""Frames per second of ``python -m mfdgeo.cli.predict --sequence``: the
command line itself, the model loaded once, every frame predicted from the
one before it and its files written (ManyDepth's .npy and .jpeg).

    python -m benchmarks.predict_sequence [--frames 30] [--size 640x192]
                                          [--networks manydepth,final]
                                          [--precisions float32,bfloat16] [--json]

Each network is a weights folder of random weights in this project's layout
at ``--size`` (96 bins): ``manydepth`` is ManyDepth's recipe (ResNet-18
teacher, no fusion, ManyDepth's matching rules), ``final`` the paper's
(multi-scale fusion, HRNet-18 teacher). The frames are KITTI-sized
(1242 x 375) PNGs of smooth random texture, written once. Each run is a
fresh process; its start-up (imports and loading, which predict prints) is
taken out: frames/s = frames / (wall time - start-up). The same process
runs every precision's frames, so both see the same machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

NETWORKS = {
    "manydepth": {"recipe": "manydepth", "teacher": "resnet18", "no_fusion": True},
    "final": {"recipe": "final", "teacher": "hrnet18", "no_fusion": False},
}
KITTI_SIZE = (375, 1242)
K_NORMALISED = [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]


def write_weights(folder: Path, network: str, width: int, height: int) -> None:
    import torch

    from mfdgeo.engine.checkpoint import save_weights
    from mfdgeo.engine.networks import build_networks

    torch.manual_seed(0)
    options = {
        **NETWORKS[network],
        "num_depth_bins": 96,
        "height": height,
        "width": width,
        "min_depth": 0.1,
        "max_depth": 100.0,
        "scales": [0, 1, 2, 3],
        "matching": "manydepth" if network == "manydepth" else "mfdgeo",
        "cost_volume_grad": network != "manydepth",
    }
    nets = build_networks(options)
    nets.min_depth_bin, nets.max_depth_bin = 0.5, 40.0
    save_weights(folder, nets, options)


def write_frames(folder: Path, count: int) -> None:
    import numpy as np
    import torch
    import torch.nn.functional as F
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)
    coarse = torch.rand(1, 3, 24, 80, generator=g)
    for i in range(count):
        shifted = torch.roll(coarse, shifts=i, dims=-1)  # a camera panning across the texture
        image = F.interpolate(shifted, size=KITTI_SIZE, mode="bicubic", align_corners=False)
        pixels = (image[0].clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        Image.fromarray(pixels).save(folder / f"{i:010d}.png")


def run_predict(weights: Path, frames: Path, out: Path, precision: str, threads: int) -> dict:
    argv = [sys.executable, "-m", "mfdgeo.cli.predict", "--sequence", str(frames)]
    argv += ["--model_path", str(weights), "--intrinsics_json_path", str(frames.parent / "K.json")]
    argv += ["--output_dir", str(out), "--precision", precision, "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    start = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"predict failed:\n{done.stderr[-3000:]}")
    startup = float(re.search(r"start-up ([0-9.]+) s", done.stderr).group(1))
    return {"wall_s": wall, "startup_s": startup}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--size", default="640x192", help="the networks' WxH")
    p.add_argument("--networks", default=",".join(NETWORKS))
    p.add_argument("--precisions", default="float32,bfloat16")
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    width, height = (int(x) for x in args.size.split("x"))
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_frames(root / "frames", args.frames)
        (root / "K.json").write_text(json.dumps(K_NORMALISED))
        load_before = os.getloadavg()
        for network in args.networks.split(","):
            weights = root / network
            write_weights(weights, network, width, height)
            for precision in args.precisions.split(","):
                out = root / f"out_{network}_{precision}"
                timing = run_predict(weights, root / "frames", out, precision, args.threads)
                seconds = timing["wall_s"] - timing["startup_s"]
                records.append(
                    {
                        "network": network,
                        "precision": precision,
                        "size": args.size,
                        "frames": args.frames,
                        "threads": args.threads,
                        **timing,
                        "frames_per_s": args.frames / seconds,
                    }
                )
        load = {"before": load_before, "after": os.getloadavg()}
    if args.json:
        print(json.dumps({"load_average": load, "records": records}, indent=2))
        return records
    from benchmarks._harness import cpu_has_bfloat16, machine_description

    print(
        f"{machine_description()} (bfloat16 instructions: {cpu_has_bfloat16()}); "
        f"{args.threads} threads, {args.frames} frames of {KITTI_SIZE[1]}x{KITTI_SIZE[0]}; "
        f"load average before {load_before[0]:.2f}, after {load['after'][0]:.2f}"
    )
    print(f"{'network':>10} {'precision':>9} {'start-up s':>10} {'wall s':>7} {'frames/s':>8}")
    for r in records:
        print(
            f"{r['network']:>10} {r['precision']:>9} {r['startup_s']:10.1f} {r['wall_s']:7.1f} "
            f"{r['frames_per_s']:8.2f}"
        )
    return records


if __name__ == "__main__":
    main()
