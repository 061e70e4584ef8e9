"""A training step on a busy machine: the trainer's step (benchmarks/train_step.py's
``mfdgeo`` configuration, float32) with and without one competing CPU-bound
process, for each thread count and OpenMP wait policy.

    python -m benchmarks.busy_machine [--recipe manydepth] [--config 192x64x4]
                                      [--threads 1,2] [--policies default,PASSIVE]
                                      [--repeats 3] [--json]

Each (threads, policy) runs in a fresh process, since the OpenMP runtime
reads ``OMP_WAIT_POLICY`` once, when torch loads it ("default": the variable
unset, libgomp's spin-then-sleep). Within that process the steps alternate
idle, busy (a ``while True: pass`` process started for the timed steps and
killed after them) and idle again; the idle time is the faster of the two
idle medians. "slow-down" is busy / idle.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

HOG = "while True: pass"


def worker(args) -> dict:
    import torch

    from benchmarks.step_inputs import step_trainer, synthetic_batch
    from benchmarks.train_step import one_step

    width, height, batch = (int(x) for x in args.config.split("x"))
    torch.set_num_threads(args.worker_threads)
    trainer = step_trainer(
        args.recipe, width, height, batch, args.bins, threads=args.worker_threads
    )
    inputs = synthetic_batch(trainer.opt)
    for _ in range(args.warmup):
        one_step(trainer, inputs)

    def median_step() -> float:
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            one_step(trainer, inputs)
            times.append(time.perf_counter() - start)
        return statistics.median(times) * 1e3

    idle = [median_step()]
    hog = subprocess.Popen([sys.executable, "-c", HOG])
    try:
        time.sleep(0.5)  # the competitor is running before the first timed step
        busy = median_step()
    finally:
        hog.kill()
        hog.wait()
    idle.append(median_step())
    return {"idle_ms": min(idle), "idle_runs_ms": idle, "busy_ms": busy}


def run_worker(args, threads: int, policy: str) -> dict:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    env.pop("OMP_NUM_THREADS", None)
    if policy != "default":
        env["OMP_WAIT_POLICY"] = policy
    argv = [
        sys.executable,
        "-m",
        "benchmarks.busy_machine",
        "--worker",
        "--worker_threads",
        str(threads),
    ]
    argv += ["--recipe", args.recipe, "--config", args.config, "--bins", str(args.bins)]
    argv += ["--repeats", str(args.repeats), "--warmup", str(args.warmup)]
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"worker ({threads} threads, {policy}) failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recipe", default="manydepth")
    p.add_argument("--config", default="192x64x4", help="WxHxB (default: the demo's)")
    p.add_argument("--bins", type=int, default=32)
    p.add_argument("--threads", default=f"1,{os.cpu_count()}")
    p.add_argument("--policies", default="default,PASSIVE")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--json", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--worker_threads", type=int, help=argparse.SUPPRESS)
    return p


def main(argv=None) -> list[dict]:
    args = parser().parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return []
    from tqdm import tqdm

    from benchmarks._harness import machine_description

    runs = [(int(t), p) for t in args.threads.split(",") for p in args.policies.split(",")]
    load_before = os.getloadavg()
    records = []
    for threads, policy in tqdm(runs, desc="busy_machine", unit="run"):
        record = {"recipe": args.recipe, "config": args.config, "threads": threads}
        record["policy"] = policy
        record.update(run_worker(args, threads, policy))
        record["slowdown"] = record["busy_ms"] / record["idle_ms"]
        records.append(record)
    fastest_idle = min(r["idle_ms"] for r in records)
    for r in records:
        r["idle_vs_fastest_idle"] = r["idle_ms"] / fastest_idle
    load = {"before": load_before, "after": os.getloadavg()}
    if args.json:
        print(json.dumps({"load_average": load, "records": records}, indent=2))
        return records
    print(
        f"{machine_description()}; {args.recipe} {args.config}, median of {args.repeats} steps; "
        f"load average before {load_before[0]:.2f}, after {load['after'][0]:.2f}"
    )
    print(f"{'threads':>7} {'policy':>8} {'idle ms':>8} {'busy ms':>8} {'slow-down':>9}")
    for r in records:
        print(
            f"{r['threads']:>7} {r['policy']:>8} {r['idle_ms']:8.0f} {r['busy_ms']:8.0f} "
            f"{r['slowdown']:8.2f}x"
        )
    return records


if __name__ == "__main__":
    main()
