"""Training throughput of each recipe: samples per second and peak memory of
``python -m mfdgeo.cli.train`` on generated synthetic data, and the cost of a
resume (a run of 2N steps against N steps, then --resume for N more).

    python -m benchmarks.training [--steps 6] [--threads 2] [--num_workers 1]
                                  [--configs 640x192x2,416x128x4] [--recipes teacher,...]
                                  [--extra="--precision bfloat16"] [--no_resume] [--json]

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
CONFIGS = "640x192x2,416x128x4"  # width x height x batch: KITTI's size, the synthetic data's
RECIPES = ("teacher", "manydepth", "inconsistent")


def train_args(
    data, log_dir, name, recipe, width, height, batch, steps, threads, extra=(), workers=1
):
    return [
        "--dataset",
        "synthetic",
        "--split",
        "synthetic",
        "--data_path",
        str(data),
        "--log_dir",
        str(log_dir),
        "--model_name",
        name,
        "--recipe",
        recipe,
        "--height",
        str(height),
        "--width",
        str(width),
        "--batch_size",
        str(batch),
        "--num_workers",
        str(workers),
        "--threads",
        str(threads),
        "--log_frequency",
        "1",
        "--max_steps",
        str(steps),
        "--num_val_images",
        "0",
        "--num_epochs",
        "100",
        *extra,
    ]


def child(argv) -> None:
    """Runs the trainer in this process and prints its peak memory."""
    from mfdgeo.cli.train import main

    main(argv)
    print(json.dumps({"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def run(argv) -> tuple[float, dict]:
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.training", "--child", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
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
    parser.add_argument("--num_workers", type=int, default=1, help="loader workers")
    parser.add_argument("--recipes", default=",".join(RECIPES))
    parser.add_argument("--extra", default="", help="more trainer options, e.g. --precision")
    parser.add_argument("--configs", default=CONFIGS, help="WxHxB,... (the last one: resume)")
    parser.add_argument("--no_resume", action="store_true", help="skip the resume timing")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    configs = [tuple(int(x) for x in c.split("x")) for c in args.configs.split(",")]
    from mfdgeo.data.scene_writer import generate
    from mfdgeo.engine.recipes import get_recipe

    records = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for width, height, batch in configs:
            data = tmp / f"data_{width}"
            # 2 training drives of 14 lines: one epoch holds every timed step.
            generate(
                str(data),
                sequences=4,
                frames=16,
                width=width,
                height=height,
                progress=False,
                workers=2,
            )
            teacher = None
            recipes = args.recipes.split(",")
            if "inconsistent" in recipes and "teacher" not in recipes:
                recipes.insert(0, "teacher")  # its teacher
            for recipe in recipes:
                name = f"{recipe}_{width}"
                spec = get_recipe(recipe)
                extra = (
                    ["--mono_weights_folder", str(teacher)] if spec.needs_teacher_weights else []
                )
                extra += ["--no_inconsistency_mask"] if spec.reads_masks else []
                extra += args.extra.split()
                seconds, child_out = run(
                    train_args(
                        data,
                        tmp,
                        name,
                        recipe,
                        width,
                        height,
                        batch,
                        args.steps,
                        args.threads,
                        extra,
                        args.num_workers,
                    )
                )
                if not spec.multi_frame:  # the teacher run, for those that need one
                    teacher = tmp / name / "models" / "weights_0"
                records.append(
                    {
                        "recipe": recipe,
                        "width": width,
                        "height": height,
                        "batch": batch,
                        "threads": args.threads,
                        "num_workers": args.num_workers,
                        "samples_per_s": samples_per_second(tmp / name),
                        "peak_mb": child_out["peak_mb"],
                        "wall_s": seconds,
                    }
                )
        resume = None if args.no_resume else time_resume(tmp, configs[-1], args)
    if args.json:
        print(json.dumps({"training": records, "resume": resume}, indent=2))
        return
    print(f"{'recipe':>12} {'size':>9} {'batch':>5} {'samples/s':>9} {'peak MB':>8}")
    for r in records:
        print(
            f"{r['recipe']:>12} {r['width']:>4}x{r['height']:<4} {r['batch']:>5} "
            f"{r['samples_per_s']:9.2f} {r['peak_mb']:8.0f}"
        )
    if resume:
        print(
            f"resume ({resume['steps']} steps of manydepth at {resume['width']}x"
            f"{resume['height']}): uninterrupted {resume['uninterrupted_s']:.1f} s, stopped at "
            f"half and resumed {resume['resumed_s']:.1f} s (two process starts, one resume load)"
        )


def time_resume(tmp: Path, config, args) -> dict:
    """2N steps of manydepth in one run against N steps, stopped by --max_steps,
    then --resume for N more (on the data of the last config)."""
    width, height, batch = config
    data = tmp / f"data_{width}"
    n = args.steps
    common = (width, height, batch)
    whole, _ = run(train_args(data, tmp, "whole", "manydepth", *common, 2 * n, args.threads))
    first, _ = run(train_args(data, tmp, "split", "manydepth", *common, n, args.threads))
    second, _ = run(
        train_args(data, tmp, "split", "manydepth", *common, 2 * n, args.threads, ["--resume"])
    )
    return {
        "recipe": "manydepth",
        "width": width,
        "height": height,
        "batch": batch,
        "steps": 2 * n,
        "uninterrupted_s": whole,
        "resumed_s": first + second,
    }


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2:])
    else:
        main()
