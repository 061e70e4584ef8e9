"""One optimiser step of each recipe: the trainer's own step (networks, losses,
warps and masks at 4 scales, Adam) on synthetic tensors, in two configurations
measured in the same run:

- ``mfdgeo``: the C++ ops, the trainer's defaults (float32, fused Adam, the
  loss pass's poses reused by the cost volume) and ``--mfdgeo_args`` (e.g.
  ``--precision bfloat16 --channels_last``; ``auto`` adds those where the CPU
  has bfloat16 instructions);
- ``manydepth-style``: every op through its pure-torch reference
  (``mfdgeo.ops.use_backend("reference")``) on plain contiguous float32 NCHW
  tensors, float32, torch's per-tensor Adam, the pose net run a second time
  for the cost volume: what a user copying ManyDepth runs today.

    python -m benchmarks.train_step [--configs 640x192x2,192x64x4] [--recipes final,...]
                                    [--repeats 5] [--threads 2] [--profile] [--json]
                                    [--mfdgeo_args="--precision float32"]
                                    [--manydepth_args="..."]

Every (recipe, size, configuration) runs in fresh processes: one for the
timings (forward = the networks and the loss, backward, optimiser step;
median and minimum of --repeats steps after --warmup), one for the peak
memory. The timing processes of a recipe and size are started together and
step in turn, one step of each configuration in each round, so that a
change of the machine's load falls on both; the load average is reported.
The memory process measures (peak RSS growth of one step over the weights and Adam's state, with
glibc returning freed blocks at once so that the peak is that of the step
and not of an earlier one). ``--profile`` adds each part's share of one
step from the torch profiler: forward ops by the part that called them,
backward ops by the forward op that made them (autograd sequence numbers).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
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
from benchmarks.step_inputs import step_trainer, synthetic_batch

ROOT = Path(__file__).resolve().parents[1]

CONFIGS = "640x192x2,192x64x4"  # KITTI's size at B = 2; the demo's size and batch
BINS = {(640, 192): 96, (192, 64): 32}  # ManyDepth's bins; the demo preset's
RECIPES = ("teacher", "inconsistent", "final", "manydepth")
MODES = ("mfdgeo", "manydepth-style")
PARTS = ("networks", "cost volume", "warps", "photometric errors", "mask logic", "optimiser")
SCOPE = "part: "  # record_function names of the profiled parts


def make_trainer(args):
    manydepth_style = args.worker_mode != "mfdgeo"
    given = args.manydepth_args if manydepth_style else mfdgeo_options(args.mfdgeo_args)
    size = (args.recipe, args.width, args.height, args.batch, args.bins)
    return step_trainer(
        *size, shlex.split(given), manydepth_style=manydepth_style, threads=args.threads
    )


def mfdgeo_options(given: str) -> str:
    """``auto``: bfloat16 autocast and channels-last where the CPU has
    bfloat16 instructions (the fastest measured here), else the defaults."""
    if given != "auto":
        return given
    return "--precision bfloat16 --channels_last" if cpu_has_bfloat16() else ""


def backend_scope(mode: str):
    import mfdgeo.ops

    return contextlib.nullcontext() if mode == "mfdgeo" else mfdgeo.ops.use_backend("reference")


def one_step(trainer, batch, timings: list | None = None, annotate=contextlib.nullcontext):
    start = time.perf_counter()
    result = trainer.compute_loss(batch)
    forward = time.perf_counter()
    trainer.backward(result.loss)
    backward = time.perf_counter()
    with annotate():
        trainer.optimizer_step(result.outputs, result.teacher_trains)
    end = time.perf_counter()
    if timings is not None:
        timings.append(
            {
                "forward_ms": (forward - start) * 1e3,
                "backward_ms": (backward - forward) * 1e3,
                "optimiser_ms": (end - backward) * 1e3,
                "step_ms": (end - start) * 1e3,
            }
        )


def summarise(timings: list[dict], shares=None) -> dict:
    record = {}
    for key in timings[0]:
        values = [t[key] for t in timings]
        record[key] = statistics.median(values)
        record[key.replace("_ms", "_min_ms")] = min(values)
    record["shares"] = shares
    return record


def interleaved_worker(args) -> None:
    """Warms up, prints "ready", then times one step for each "step" line on
    stdin (printing its timings as JSON) and the profile for "profile"."""
    trainer = make_trainer(args)
    batch = synthetic_batch(trainer.opt)
    with backend_scope(args.worker_mode):
        for _ in range(args.warmup):
            one_step(trainer, batch)
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "profile":
                print(json.dumps(profile_step(trainer, batch)), flush=True)
                continue
            timings = []
            one_step(trainer, batch, timings)
            print(json.dumps(timings[0]), flush=True)


def memory_worker(args) -> dict:
    trainer = make_trainer(args)
    batch = synthetic_batch(trainer.opt)
    with backend_scope(args.worker_mode):
        one_step(trainer, batch)  # Adam's state and one-time set-up are not the step's
        return {"peak_mb": peak_growth_mb(lambda: one_step(trainer, batch))}


# --- the profile's breakdown ---------------------------------------------------------


def _scoped(fn, part: str):
    def wrapped(*a, **k):
        with torch.profiler.record_function(SCOPE + part):
            return fn(*a, **k)

    return wrapped


@contextlib.contextmanager
def annotated_parts(trainer):
    """Wraps the step's callees in profiler scopes: each network's forward,
    the ops (looked up on mfdgeo.ops at call time), the objectives' mask
    functions. Undone on exit."""
    import mfdgeo.engine.objectives as objectives
    import mfdgeo.ops

    patches = [
        (mfdgeo.ops, "cost_volume", "cost volume"),
        (mfdgeo.ops, "backproject_warp", "warps"),
        (mfdgeo.ops, "photometric_error", "photometric errors"),
    ]
    for name in (
        "automask_manydepth",
        "automask_monodepth2",
        "manydepth_consistency_mask",
        "robust_mask",
        "min_reprojection",
        "upsample_nearest",
    ):
        patches.append((objectives, name, "mask logic"))
    for net in trainer.nets.modules().values():
        patches.append((net, "forward", "networks"))
    originals = [(obj, name, getattr(obj, name)) for obj, name, _ in patches]
    try:
        for obj, name, part in patches:
            setattr(obj, name, _scoped(getattr(obj, name), part))
        yield
    finally:
        for obj, name, original in originals:
            if name == "forward":
                del obj.forward  # back to the class's method
            else:
                setattr(obj, name, original)


def _scope_of(event) -> str | None:
    while event is not None:
        if event.name.startswith(SCOPE):
            return event.name[len(SCOPE) :]
        event = event.cpu_parent
    return None


def profile_step(trainer, batch) -> dict:
    """{part: share of the step's self CPU time}. A backward op takes the part
    of the forward op with its autograd sequence number; what no part claims
    (losses, upsampling, glue) is "other"."""
    from torch.profiler import ProfilerActivity, profile

    def optimiser_scope():
        return torch.profiler.record_function(SCOPE + "optimiser")

    with annotated_parts(trainer), profile(activities=[ProfilerActivity.CPU]) as prof:
        one_step(trainer, batch, annotate=optimiser_scope)
    events = list(prof.events())
    forward_part = {}
    for e in events:  # the outermost forward op of each autograd node
        if e.sequence_nr >= 0 and not e.name.startswith("autograd::") and e.fwd_thread == 0:
            if e.sequence_nr not in forward_part:
                forward_part[e.sequence_nr] = _scope_of(e)
    totals = dict.fromkeys((*PARTS, "other"), 0.0)
    for e in events:
        if e.name.startswith(SCOPE):
            continue  # the scopes' own time is the profiler's overhead
        part, node = _scope_of(e), e
        while part is None and node is not None:
            if node.name.startswith("autograd::engine::evaluate_function"):
                part = forward_part.get(node.sequence_nr)
                break
            node = node.cpu_parent
        totals[part or "other"] += e.self_cpu_time_total
    whole = sum(totals.values()) or 1.0
    return {k: v / whole for k, v in totals.items()}


# --- the driver -----------------------------------------------------------------------


def worker_argv(kind: str, mode: str, recipe: str, size, args) -> list[str]:
    width, height, batch = size
    argv = [
        sys.executable,
        "-m",
        "benchmarks.train_step",
        "--worker",
        kind,
        "--worker_mode",
        mode,
        "--recipe",
        recipe,
        "--width",
        str(width),
        "--height",
        str(height),
        "--batch",
        str(batch),
        "--bins",
        str(BINS.get((width, height), 96)),
        "--threads",
        str(args.threads),
        "--repeats",
        str(args.repeats),
        "--warmup",
        str(args.warmup),
        f"--mfdgeo_args={args.mfdgeo_args}",
        f"--manydepth_args={args.manydepth_args}",
    ]
    if args.profile:
        argv.append("--profile")
    return argv


def run_interleaved(modes, recipe: str, size, args) -> dict:
    """{mode: timing record}: one process per mode, stepping in turn."""
    workers = {}
    try:
        for mode in modes:
            argv = worker_argv("interleaved", mode, recipe, size, args)
            workers[mode] = subprocess.Popen(
                argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT
            )
        for mode, worker in workers.items():
            if worker.stdout.readline().strip() != "ready":
                raise RuntimeError(f"timing worker ({recipe}, {mode}) failed to start")
        timings = {mode: [] for mode in modes}
        for _ in range(args.repeats):
            for mode, worker in workers.items():
                worker.stdin.write("step\n")
                worker.stdin.flush()
                timings[mode].append(json.loads(worker.stdout.readline()))
        shares = dict.fromkeys(modes)
        if args.profile:
            for mode, worker in workers.items():
                worker.stdin.write("profile\n")
                worker.stdin.flush()
                shares[mode] = json.loads(worker.stdout.readline())
    finally:
        for worker in workers.values():
            if worker.stdin:
                worker.stdin.close()
            worker.wait()
    return {mode: summarise(timings[mode], shares[mode]) for mode in modes}


def run_worker(kind: str, mode: str, recipe: str, size, args) -> dict:
    argv = worker_argv(kind, mode, recipe, size, args)
    env = {**os.environ, **(PROMPT_FREE_ENV if kind == "memory" else {})}
    done = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"{kind} worker ({recipe}, {mode}) failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def format_table(records: list[dict]) -> str:
    lines = [
        f"{'recipe':>12} {'size':>9} {'B':>2} {'config':>15} {'fwd ms':>8} {'bwd ms':>8} "
        f"{'opt ms':>7} {'step ms':>8} {'min ms':>8} {'peak MB':>8} {'speed-up':>8} {'memory':>7}"
    ]
    for r in records:
        ratio = r.get("speedup")
        ratio = "" if ratio is None else f"{ratio:.2f}x"
        mem = r.get("memory_ratio")
        mem = "" if mem is None else f"{mem:.2f}x"
        peak = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.0f}"
        lines.append(
            f"{r['recipe']:>12} {r['width']:>4}x{r['height']:<4} {r['batch']:>2} "
            f"{r['config']:>15} {r['forward_ms']:8.0f} {r['backward_ms']:8.0f} "
            f"{r['optimiser_ms']:7.0f} {r['step_ms']:8.0f} {r['step_min_ms']:8.0f} {peak:>8} "
            f"{ratio:>8} {mem:>7}"
        )
    shares = [r for r in records if r.get("shares")]
    if shares:
        lines += [
            "",
            "share of the step's CPU time (torch profiler, one step):",
            f"{'recipe':>12} {'size':>9} {'config':>15} "
            + " ".join(f"{p[:11]:>11}" for p in (*PARTS, "other")),
        ]
        for r in shares:
            lines.append(
                f"{r['recipe']:>12} {r['width']:>4}x{r['height']:<4} {r['config']:>15} "
                + " ".join(f"{100 * r['shares'][p]:10.1f}%" for p in (*PARTS, "other"))
            )
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", default=CONFIGS, help="WxHxB,... (default %(default)s)")
    p.add_argument("--recipes", default=",".join(RECIPES))
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--profile", action="store_true", help="each part's share of the step")
    p.add_argument("--no_memory", action="store_true", help="skip the peak-memory processes")
    p.add_argument(
        "--mfdgeo_args",
        default="",
        help="trainer options of the mfdgeo run (default: none, float32; auto: --precision "
        "bfloat16 --channels_last where the CPU has bfloat16, else none)",
    )
    p.add_argument("--manydepth_args", default="", help="extra trainer options of the other")
    p.add_argument("--json", action="store_true")
    # One worker's arguments (internal).
    p.add_argument("--worker", choices=["memory", "interleaved"], help=argparse.SUPPRESS)
    p.add_argument("--worker_mode", choices=MODES, help=argparse.SUPPRESS)
    p.add_argument("--recipe", help=argparse.SUPPRESS)
    for name in ("width", "height", "batch", "bins"):
        p.add_argument(f"--{name}", type=int, help=argparse.SUPPRESS)
    return p


def main(argv=None) -> list[dict]:
    args = parser().parse_args(argv)
    if args.worker:
        torch.set_num_threads(args.threads)
        if args.worker == "interleaved":
            interleaved_worker(args)
            return []
        print(json.dumps(memory_worker(args)))
        return []
    sizes = [tuple(int(x) for x in c.split("x")) for c in args.configs.split(",")]
    recipes, modes = args.recipes.split(","), args.modes.split(",")
    bar = tqdm(total=len(sizes) * len(recipes) * len(modes), desc="train_step", unit="run")
    records = []
    load_before = os.getloadavg()
    for size in sizes:
        for recipe in recipes:
            pair = {}
            bar.set_postfix_str(f"{recipe} {size[0]}x{size[1]} timing")
            timed = run_interleaved(modes, recipe, size, args)
            for mode in modes:
                bar.set_postfix_str(f"{recipe} {size[0]}x{size[1]} {mode} memory")
                record = {
                    "recipe": recipe,
                    "config": mode,
                    "width": size[0],
                    "height": size[1],
                    "batch": size[2],
                    "threads": args.threads,
                    "bins": BINS.get(size[:2], 96),
                }
                record.update(timed[mode])
                record["peak_mb"] = None
                if not args.no_memory:
                    record.update(run_worker("memory", mode, recipe, size, args))
                pair[mode] = record
                records.append(record)
                bar.update(1)
            compare(pair, "mfdgeo", "manydepth-style", "speedup", "step_ms")
    bar.close()
    load = {"before": load_before, "after": os.getloadavg()}
    for record in records:
        record["load_average"] = load
        record["omp_wait_policy"] = os.environ.get("OMP_WAIT_POLICY", "default")
    if args.json:
        print(json.dumps(records, indent=2))
    else:
        print(
            f"{machine_description()}; {args.threads} threads, median of {args.repeats} steps "
            f"in turn; load average before {load_before[0]:.2f}, after {load['after'][0]:.2f}"
        )
        print(format_table(records))
    return records


if __name__ == "__main__":
    main()
