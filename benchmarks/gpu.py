"""The GPU benchmark of issue 32: the Triton kernels against plain torch on one
CUDA device, time and peak memory.

- Each op, forward + backward, at KITTI's training size (640 x 192, batch 12;
  the cost volume at a quarter of it, 64 channels, 96 bins): ``triton``
  against the torch formulations a user runs today (the cost volume's
  ``chunked`` path, which mfdgeo used on GPUs before, and ``manydepth``, the
  reference that warps every bin at once and keeps it, as ManyDepth's
  match_features does; Monodepth2's warp and SSIM for the other ops).
- A whole training step of the ``manydepth`` and ``final`` recipes at the
  same size: ``triton`` (the trainer's defaults, every op on its Triton
  kernel), ``chunked`` (mfdgeo before: the chunked cost volume, the other ops
  in torch) and ``manydepth-style`` (every op in torch, float32, torch's
  per-tensor Adam and the pose net run twice, as in benchmarks/train_step.py).

Times are medians of ``--repeats`` runs after ``--warmup`` (CUDA-synchronised;
the first runs compile the kernels); peak memory is torch's peak allocation
during one forward + backward (one step) above what was allocated before.

    python -m benchmarks.gpu [--parts ops,steps] [--repeats 10] [--json OUT]
    python -m benchmarks.gpu --tiny --device cpu   # a smoke run in Triton's interpreter
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import sys
import time

import torch

RECIPES = ("manydepth", "final")
STEP_CONFIGS = ("triton", "chunked", "manydepth-style")


def sizes(tiny: bool) -> dict:
    if tiny:
        return {"B": 1, "H": 32, "W": 48, "C": 4, "D": 4, "step": (96, 64, 1, 4)}
    return {"B": 12, "H": 192, "W": 640, "C": 64, "D": 96, "step": (640, 192, 12, 96)}


def synchronize(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextlib.contextmanager
def peak_memory(device, record: dict):
    """Peak allocation above the current one, in MB (CUDA only)."""
    if device.type != "cuda":
        yield
        return
    synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    before = torch.cuda.memory_allocated(device)
    yield
    synchronize(device)
    record["peak_mb"] = (torch.cuda.max_memory_allocated(device) - before) / 2**20


def timed(device, fn) -> float:
    synchronize(device)
    start = time.perf_counter()
    fn()
    synchronize(device)
    return (time.perf_counter() - start) * 1e3


# --- the ops -----------------------------------------------------------------


def op_cases(size: dict, device, dtype):
    """(op, {config: fn(inputs) -> output to backpropagate}, make_inputs)."""
    import mfdgeo.ops as ops

    B, H, W = size["B"], size["H"], size["W"]
    h, w, C, D = max(H // 4, 4), max(W // 4, 4), size["C"], size["D"]
    g = torch.Generator().manual_seed(0)

    def K_at(width, height):
        K = torch.tensor(
            [[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1]]
        )
        return K.to(device, dtype)

    def pose():
        T = torch.eye(4).repeat(B, 1, 1)
        angle = 0.01
        T[:, 0, 0] = T[:, 2, 2] = math.cos(angle)
        T[:, 0, 2], T[:, 2, 0] = math.sin(angle), -math.sin(angle)
        T[:, 2, 3], T[:, 0, 3] = -1.0, 0.05
        return T.to(device, dtype)

    def leaf(*shape, scale=1.0, offset=0.0):
        x = torch.rand(*shape, generator=g) * scale + offset
        return x.to(device, dtype).requires_grad_()

    def cost_volume_inputs():
        return {
            "target": leaf(B, C, h, w),
            "sources": leaf(B, 1, C, h, w),
            "K": K_at(w, h),
            "T": pose()[:, None],
            "bins": torch.linspace(0.1, 10.0, D, device=device, dtype=dtype),
        }

    def cost_volume(backend):
        return lambda i: ops.cost_volume(
            i["target"], i["sources"], i["K"], i["T"], i["bins"], backend=backend
        )[0]

    def warp_inputs():
        return {
            "source": leaf(B, 3, H, W),
            "depth": leaf(B, 1, H, W, scale=20.0, offset=1.0),
            "K": K_at(W, H),
            "T": pose(),
        }

    def warp(backend):
        return lambda i: ops.backproject_warp(
            i["source"], i["depth"], i["K"], i["T"], backend=backend
        )[0]

    def image_inputs():
        return {"x": leaf(B, 3, H, W), "y": leaf(B, 3, H, W)}

    def image_op(op, backend):
        return lambda i: op(i["x"], i["y"], backend=backend)

    torch_cost_volume = {"chunked": cost_volume("chunked"), "manydepth": cost_volume("reference")}
    cases = [
        ("cost_volume", {"triton": cost_volume("triton"), **torch_cost_volume}, cost_volume_inputs),
        ("backproject_warp", {"triton": warp("triton"), "torch": warp("reference")}, warp_inputs),
    ]
    for op in (ops.ssim, ops.photometric_error):
        configs = {"triton": image_op(op, "triton"), "torch": image_op(op, "reference")}
        cases.append((op.__name__, configs, image_inputs))
    return cases


def run_op(fn, make_inputs, device, repeats, warmup) -> dict:
    inputs = make_inputs()
    leaves = [x for x in inputs.values() if x.requires_grad]
    record: dict = {}
    forward, backward = [], []
    outputs = []
    for i in range(warmup + repeats):
        t_forward = timed(device, lambda: outputs.append(fn(inputs)))
        grad = torch.ones_like(outputs[-1])
        t_backward = timed(device, lambda: torch.autograd.grad(outputs.pop(), leaves, grad))  # noqa: B023 (called at once)
        if i >= warmup:
            forward.append(t_forward)
            backward.append(t_backward)
    with peak_memory(device, record):
        torch.autograd.grad(fn(inputs).sum(), leaves)
    record.update(
        forward_ms=statistics.median(forward),
        backward_ms=statistics.median(backward),
        total_ms=statistics.median(f + b for f, b in zip(forward, backward, strict=True)),
    )
    return record


def bench_ops(args, device, dtype) -> list[dict]:
    rows = []
    for op, configs, make_inputs in op_cases(sizes(args.tiny), device, dtype):
        for config, fn in configs.items():
            record = run_op(fn, make_inputs, device, args.repeats, args.warmup)
            rows.append({"part": "op", "name": op, "config": config, **record})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            if device.type == "cuda":
                torch.cuda.empty_cache()
    return rows


# --- the training step -------------------------------------------------------


@contextlib.contextmanager
def step_config(config: str):
    """``chunked``: the ops as mfdgeo ran them on a GPU before the Triton
    kernels ("auto" without Triton); ``manydepth-style``: every op in torch."""
    import mfdgeo.ops as ops
    from mfdgeo.ops import _triton

    if config == "triton":
        yield
    elif config == "chunked":
        usable = _triton.usable_for
        _triton.usable_for = lambda tensor: False
        try:
            yield
        finally:
            _triton.usable_for = usable
    else:
        with ops.use_backend("reference"):
            yield


def bench_step(recipe: str, config: str, args, device) -> dict:
    from benchmarks.step_inputs import step_trainer, synthetic_batch
    from benchmarks.train_step import one_step

    width, height, batch, bins = sizes(args.tiny)["step"]
    manydepth_style = config == "manydepth-style"
    trainer = step_trainer(
        recipe,
        width,
        height,
        batch,
        bins,
        ["--device", device.type],
        manydepth_style=manydepth_style,
    )
    batch_inputs = synthetic_batch(trainer.opt)
    record: dict = {}
    times = []

    def step():
        one_step(trainer, batch_inputs)

    with step_config(config):
        for i in range(args.warmup + args.step_repeats):
            elapsed = timed(device, step)
            if i >= args.warmup:
                times.append(elapsed)
        with peak_memory(device, record):
            step()
    record["step_ms"] = statistics.median(times)
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return record


def bench_steps(args, device) -> list[dict]:
    rows = []
    for recipe in args.recipes.split(","):
        for config in args.step_configs.split(","):
            record = bench_step(recipe, config, args, device)
            rows.append({"part": "step", "name": recipe, "config": config, **record})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def format_table(rows: list[dict]) -> str:
    header = "what | config | forward ms | backward ms | total ms | peak MB | Triton's speed-up"
    lines = [f"| {header} | Triton's memory / this |", "|---" * 8 + "|"]
    by_name: dict = {}
    for row in rows:
        by_name.setdefault((row["part"], row["name"]), {})[row["config"]] = row
    for (part, name), configs in by_name.items():
        triton = configs.get("triton", next(iter(configs.values())))
        key = "total_ms" if part == "op" else "step_ms"
        for config, row in configs.items():
            speedup = row[key] / triton[key]
            memory = (
                f"{triton['peak_mb'] / row['peak_mb']:.2f}"
                if "peak_mb" in row and row["peak_mb"] > 0
                else "-"
            )
            cells = [
                f"{name} ({'op' if part == 'op' else 'training step'})",
                config,
                f"{row['forward_ms']:.2f}" if "forward_ms" in row else "-",
                f"{row['backward_ms']:.2f}" if "backward_ms" in row else "-",
                f"{row[key]:.2f}",
                f"{row['peak_mb']:.0f}" if "peak_mb" in row else "-",
                "1" if config == "triton" else f"{speedup:.2f}x",
                "1" if config == "triton" else memory,
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default="ops,steps", help="ops, steps or both (default)")
    p.add_argument("--device", default="cuda", help="cuda (default), or cpu with --tiny")
    p.add_argument("--repeats", type=int, default=10, help="timed op runs (median)")
    p.add_argument("--step_repeats", type=int, default=5, help="timed training steps (median)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--recipes", default=",".join(RECIPES), help="the steps' recipes")
    p.add_argument(
        "--step_configs", default=",".join(STEP_CONFIGS), help="the steps' configurations"
    )
    p.add_argument("--tiny", action="store_true", help="tiny sizes: a smoke run")
    p.add_argument("--json", help="also write the rows to this file")
    return p


def main(argv=None) -> list[dict]:
    args = parser().parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser().error("--device cuda: torch sees no CUDA device (use --tiny --device cpu)")
    parts = set(args.parts.split(","))
    if not parts <= {"ops", "steps"}:
        parser().error(f"argument --parts must name ops and/or steps, got {args.parts!r}")
    if device.type == "cuda":
        print(f"device: {torch.cuda.get_device_name(device)}", flush=True)
    import triton

    print(f"torch {torch.__version__}, triton {triton.__version__}", flush=True)
    rows = []
    if "ops" in parts:
        rows += bench_ops(args, device, torch.float32)
    if "steps" in parts:
        rows += bench_steps(args, device)
    print(format_table(rows), flush=True)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=1)
    return rows


if __name__ == "__main__":
    main()
