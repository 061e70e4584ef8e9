"""Frames per second of ``mfdgeo-predict --video`` and where its time goes:
the command line itself on an H.264 video at the networks' size, the model
loaded once, each frame decoded, matched against the one before it, its
depth coloured beside it and encoded into the output mp4.

    python -m benchmarks.predict_video [--frames 60] [--size 640x192]
                                       [--networks manydepth,final] [--threads 2] [--json]

The networks are random-weight folders as in benchmarks/predict_sequence.py
(96 bins). The input video is smooth random texture panning across the
frame, encoded once by mfdgeo's own writer. Each run is a fresh process;
frames/s is what predict prints at the end (the frames over the loop's wall
time, start-up excluded), and the shares are its decode / predict / draw /
encode seconds over that time. The goal (issue 31): decoding and encoding
together under 15 %.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.predict_sequence import K_NORMALISED, NETWORKS, write_weights

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = re.compile(
    r"predict: (\d+) frames in ([0-9.]+) s, ([0-9.]+) frames/s \(decode ([0-9.]+) s, "
    r"predict ([0-9.]+) s, draw ([0-9.]+) s, encode ([0-9.]+) s\)"
)
PARTS = ("decode", "predict", "draw", "encode")


def write_video(path: Path, count: int, width: int, height: int) -> None:
    import numpy as np
    import torch
    import torch.nn.functional as F

    from mfdgeo.data.video import Mp4Writer

    g = torch.Generator().manual_seed(0)
    coarse = torch.rand(1, 3, 12, 40, generator=g)
    with Mp4Writer(path, rate=10) as writer:
        for i in range(count):
            shifted = torch.roll(coarse, shifts=i, dims=-1)
            image = F.interpolate(
                shifted, size=(height, width), mode="bicubic", align_corners=False
            )
            writer.write((image[0].clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8))


def run_predict(weights: Path, video: Path, out: Path, threads: int) -> dict:
    argv = [sys.executable, "-m", "mfdgeo.cli.predict", "--video", str(video), "--out", str(out)]
    argv += ["--model_path", str(weights), "--intrinsics_json_path", str(video.parent / "K.json")]
    argv += ["--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"predict failed:\n{done.stderr[-3000:]}")
    match = SUMMARY.search(done.stderr)
    frames, seconds, fps, *parts = match.groups()
    return {
        "frames": int(frames),
        "seconds": float(seconds),
        "frames_per_s": float(fps),
        "seconds_by_part": dict(zip(PARTS, map(float, parts), strict=True)),
    }


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--size", default="640x192", help="the video's and the networks' WxH")
    p.add_argument("--networks", default=",".join(NETWORKS))
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    width, height = (int(x) for x in args.size.split("x"))
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_video(root / "video.mp4", args.frames, width, height)
        (root / "K.json").write_text(json.dumps(K_NORMALISED))
        load_before = os.getloadavg()
        for network in args.networks.split(","):
            write_weights(root / network, network, width, height)
            timing = run_predict(root / network, root / "video.mp4", root / "out.mp4", args.threads)
            share = {k: v / timing["seconds"] for k, v in timing["seconds_by_part"].items()}
            records.append({"network": network, "size": args.size, "threads": args.threads,
                            **timing, "share": share})  # fmt: skip
        load = {"before": load_before, "after": os.getloadavg()}
    if args.json:
        print(json.dumps({"load_average": load, "records": records}, indent=2))
        return records
    from benchmarks._harness import machine_description

    print(
        f"{machine_description()}; {args.threads} threads, {args.frames} frames of {args.size} "
        f"H.264; load average before {load_before[0]:.2f}, after {load['after'][0]:.2f}"
    )
    print("| network | frames/s | decode | predict | draw | encode | decode + encode |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in records:
        s = r["share"]
        print(
            f"| {r['network']} | {r['frames_per_s']:.2f} | {s['decode']:.1%} | "
            f"{s['predict']:.1%} | {s['draw']:.1%} | {s['encode']:.1%} | "
            f"**{s['decode'] + s['encode']:.1%}** |"
        )
    return records


if __name__ == "__main__":
    main()
