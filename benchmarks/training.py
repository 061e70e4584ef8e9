"""Training throughput of each recipe: samples per second and peak memory of
``python -m train.train`` on generated synthetic data, and the cost of a
resume (a run of 2N steps against N steps, then --resume for N more).

    python benchmarks/training.py [--steps 6] [--threads 2] [--json]

Each (recipe, resolution) runs in its own process, so that its peak resident
memory is its own. Samples/s is the median over the steps after the first
two (warm-up: the first also starts the loader's worker), from the run's
metrics.jsonl.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [(640, 192, 2), (416, 128, 4)]  # width, height, batch: KITTI's size, the synthetic data's
RECIPES = ("teacher", "manydepth", "inconsistent")


def train_args(data, log_dir, name, recipe, width, height, batch, steps, threads, extra=()):
    return [
        "--dataset", "synthetic", "--split", "synthetic", "--data_path", str(data),
        "--log_dir", str(log_dir), "--model_name", name, "--recipe", recipe,
        "--height", str(height), "--width", str(width), "--batch_size", str(batch),
        "--num_workers", "1", "--threads", str(threads), "--log_frequency", "1",
        "--max_steps", str(steps), "--num_val_images", "0", "--num_epochs", "100", *extra,
    ]  # fmt: skip


def child(argv) -> None:
    """Runs the trainer in this process and prints its peak memory."""
    sys.path.insert(0, str(ROOT))
    from train.train import main

    main(argv)
    print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def run(argv) -> tuple[float, dict]:
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, __file__, "--child", *argv], cwd=ROOT, capture_output=True, text=True
    )
    if done.returncode:
        raise RuntimeError(done.stderr[-3000:])
    return time.perf_counter() - start, json.loads(done.stdout.strip().splitlines()[-1])


def samples_per_second(run_dir: Path) -> float:
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rates = [line["samples_per_s"] for line in lines if "samples_per_s" in line][2:]
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args, rest = parser.parse_known_args()
    sys.path.insert(0, str(ROOT))
    from train.synthetic import generate

    records = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for width, height, batch in CONFIGS:
            data = tmp / f"data_{width}"
            # 2 training drives of 14 lines: one epoch holds every timed step.
            generate(str(data), sequences=4, frames=16, width=width, height=height,
                     progress=False, workers=2)  # fmt: skip
            teacher = None
            for recipe in RECIPES:
                name = f"{recipe}_{width}"
                extra = ["--mono_weights_folder", str(teacher)] if recipe == "inconsistent" else []
                seconds, child_out = run(train_args(data, tmp, name, recipe, width, height, batch,
                                                    args.steps, args.threads, extra))  # fmt: skip
                if recipe == "teacher":
                    teacher = tmp / name / "models" / "weights_0"
                records.append({
                    "recipe": recipe, "width": width, "height": height, "batch": batch,
                    "threads": args.threads, "samples_per_s": samples_per_second(tmp / name),
                    "peak_mb": child_out["peak_mb"], "wall_s": seconds,
                })  # fmt: skip
        # Resume: 2N steps in one run against N steps, killed by the limit, then N more.
        width, height, batch = CONFIGS[1]
        data = tmp / f"data_{width}"
        n = args.steps
        whole, _ = run(train_args(data, tmp, "whole", "manydepth", width, height, batch, 2 * n,
                                  args.threads))  # fmt: skip
        first, _ = run(train_args(data, tmp, "split", "manydepth", width, height, batch, n,
                                  args.threads))  # fmt: skip
        second, _ = run(train_args(data, tmp, "split", "manydepth", width, height, batch, 2 * n,
                                   args.threads, ["--resume"]))  # fmt: skip
        resume = {
            "recipe": "manydepth", "width": width, "height": height, "batch": batch,
            "steps": 2 * n, "uninterrupted_s": whole, "resumed_s": first + second,
        }  # fmt: skip
    if args.json:
        print(json.dumps({"training": records, "resume": resume}, indent=2))
        return
    print(f"{'recipe':>12} {'size':>9} {'batch':>5} {'samples/s':>9} {'peak MB':>8}")
    for r in records:
        print(f"{r['recipe']:>12} {r['width']:>4}x{r['height']:<4} {r['batch']:>5} "
              f"{r['samples_per_s']:9.2f} {r['peak_mb']:8.0f}")  # fmt: skip
    print(
        f"resume ({resume['steps']} steps of manydepth at {width}x{height}): uninterrupted "
        f"{resume['uninterrupted_s']:.1f} s, stopped at half and resumed "
        f"{resume['resumed_s']:.1f} s (two process starts, one resume load)"
    )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2:])
    else:
        main()
