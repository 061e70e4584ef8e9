"""Multi-frame depth of one frame pair (B = 1): frames per second and peak
memory of ``mfdgeo.engine.networks.predict_depth`` (pose net, multi-frame network
with fusion, 96 bins, the same call as ``mfdgeo.cli.predict``), in the
configurations of benchmarks/train_step.py, and of the teacher alone:

- ``mfdgeo``: C++ ops; ``--mfdgeo_args`` sets the networks' speed options
  (default: bfloat16 autocast and channels-last where the CPU has bfloat16
  instructions, float32 elsewhere);
- ``manydepth-style``: reference ops (``use_backend("reference")``), float32
  NCHW;
- ``teacher``: the HRNet-18 teacher alone (mono mode), with mfdgeo's options.

    python -m benchmarks.inference [--sizes 640x192,1024x320] [--repeats 10] [--threads 2]
                                   [--precision auto|float32|bfloat16] [--json]

Each (size, configuration) runs in its own process; peak memory is the peak
RSS growth of one call over the loaded networks (freed blocks returned to
the system at once, as in train_step.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from benchmarks._harness import (
    PROMPT_FREE_ENV,
    compare,
    cpu_has_bfloat16,
    machine_description,
    peak_growth_mb,
)

ROOT = Path(__file__).resolve().parents[1]

SIZES = "640x192,1024x320"
MODES = ("mfdgeo", "manydepth-style", "teacher")


def networks(mode: str, width: int, height: int, precision: str):
    from mfdgeo.engine.networks import build_networks
    from mfdgeo.models import use_bfloat16

    torch.manual_seed(0)
    opt = {
        "recipe": "final",
        "teacher": "hrnet18",
        "no_fusion": False,
        "num_depth_bins": 96,
        "height": height,
        "width": width,
        "min_depth": 0.1,
        "max_depth": 100.0,
    }
    nets = build_networks(opt).eval()
    nets.min_depth_bin, nets.max_depth_bin = 1.0, 60.0
    if mode != "manydepth-style" and precision == "bfloat16":
        for net in nets.modules().values():
            use_bfloat16(net).to(memory_format=torch.channels_last)
    return nets


def worker(args) -> dict:
    import mfdgeo.ops
    from mfdgeo.engine.networks import predict_depth

    torch.set_num_threads(args.threads)
    W, H = args.width, args.height
    nets = networks(args.worker_mode, W, H, args.resolved_precision)
    g = torch.Generator().manual_seed(0)
    target, previous = torch.rand(1, 3, H, W, generator=g), torch.rand(1, 3, H, W, generator=g)
    K = torch.tensor([[[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1.0]]])
    backend = (
        mfdgeo.ops.use_backend("reference")
        if args.worker_mode == "manydepth-style"
        else contextlib.nullcontext()
    )
    mode = "teacher" if args.worker_mode == "teacher" else "multi_frame"

    def call():
        return predict_depth(nets, target, K, {-1: previous}, mode=mode)["depth"]

    with backend:
        call()  # warm-up: the kernels, oneDNN's plans
        if args.memory:
            return {"peak_mb": peak_growth_mb(call)}
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
    median = statistics.median(times)
    return {"ms": median * 1e3, "min_ms": min(times) * 1e3, "fps": 1.0 / median}


def run_worker(mode: str, size, args, memory: bool) -> dict:
    argv = [
        sys.executable,
        "-m",
        "benchmarks.inference",
        "--worker_mode",
        mode,
        "--width",
        str(size[0]),
        "--height",
        str(size[1]),
        "--threads",
        str(args.threads),
        "--repeats",
        str(args.repeats),
        "--precision",
        args.resolved_precision,
    ]
    env = {**os.environ, **(PROMPT_FREE_ENV if memory else {})}
    if memory:
        argv.append("--memory")
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"worker ({mode}, {size}) failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default=SIZES)
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--precision",
        choices=["auto", "float32", "bfloat16"],
        default="auto",
        help="the mfdgeo networks' precision (auto: bfloat16 where the CPU has it)",
    )
    p.add_argument("--no_memory", action="store_true", help="skip the peak-memory processes")
    p.add_argument("--json", action="store_true")
    p.add_argument("--worker_mode", choices=MODES, help=argparse.SUPPRESS)
    p.add_argument("--width", type=int, help=argparse.SUPPRESS)
    p.add_argument("--height", type=int, help=argparse.SUPPRESS)
    p.add_argument("--memory", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.resolved_precision = args.precision
    if args.precision == "auto":
        args.resolved_precision = "bfloat16" if cpu_has_bfloat16() else "float32"
    if args.worker_mode:
        print(json.dumps(worker(args)))
        return []
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    modes = args.modes.split(",")
    bar = tqdm(total=len(sizes) * len(modes), desc="inference", unit="run")
    records = []
    for size in sizes:
        by_mode = {}
        for mode in modes:
            record = {
                "config": mode,
                "width": size[0],
                "height": size[1],
                "batch": 1,
                "threads": args.threads,
                "precision": "float32" if mode == "manydepth-style" else args.resolved_precision,
            }
            record.update(run_worker(mode, size, args, memory=False))
            record["peak_mb"] = None
            if not args.no_memory:
                record.update(run_worker(mode, size, args, memory=True))
            by_mode[mode] = record
            records.append(record)
            bar.update(1)
        compare(by_mode, "mfdgeo", "manydepth-style", "fps_ratio", "fps", higher_is_faster=True)
    bar.close()
    if args.json:
        print(json.dumps(records, indent=2))
        return records
    print(f"{machine_description()}; {args.threads} threads, B = 1, median of {args.repeats} calls")
    print(
        f"{'size':>9} {'config':>15} {'precision':>9} {'ms':>7} {'fps':>6} {'peak MB':>8} "
        f"{'fps ratio':>9} {'memory':>7}"
    )
    for r in records:
        ratio = f"{r['fps_ratio']:.2f}x" if "fps_ratio" in r else ""
        mem = f"{r['memory_ratio']:.2f}x" if "memory_ratio" in r else ""
        peak = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.0f}"
        print(
            f"{r['width']:>4}x{r['height']:<4} {r['config']:>15} {r['precision']:>9} "
            f"{r['ms']:7.0f} {r['fps']:6.2f} {peak:>8} {ratio:>9} {mem:>7}"
        )
    return records


if __name__ == "__main__":
    main()
