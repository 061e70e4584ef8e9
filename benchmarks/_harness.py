"""Shared timing / memory harness of the op benchmarks.

Each benchmark script defines a `Case`: how to build inputs from the parsed
arguments and how to run the op with a backend. Timings are medians over
repeats of forward (with autograd recording, as in training) and backward,
for every backend and thread count, in one run of the script. Each backend
runs in a fresh subprocess, peak memory of one forward + backward first, so
that one backend's freed pages (and the allocator state it leaves) cannot
hide or slow another's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from mfdgeo.models.layers import cpu_has_bfloat16  # noqa: F401 (the benchmarks' import)


@dataclass
class Case:
    name: str
    describe: Callable[[argparse.Namespace], str]
    # make_inputs(args) -> dict of tensors (leaf tensors that need grad set requires_grad)
    make_inputs: Callable[[argparse.Namespace], dict]
    # run(inputs, backend) -> tensor whose backward is timed
    run: Callable[[dict, str], torch.Tensor]


def base_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--threads",
        default=f"1,{os.cpu_count()}",
        help="comma-separated thread counts (default: 1 and all cores)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--backends", default="reference,cpp")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    parser.add_argument(
        "--no-memory", action="store_true", help="skip the peak-memory subprocesses"
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object instead of a table"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return parser


def add_shape_arguments(parser, batch: int, height: int, width: int, channels: int | None = None):
    """The tensor-shape flags every benchmark takes: -B, (-C,) -H, -W."""
    parser.add_argument("--batch", "-B", type=int, default=batch)
    if channels is not None:
        parser.add_argument("--channels", "-C", type=int, default=channels)
    parser.add_argument("--height", "-H", type=int, default=height)
    parser.add_argument("--width", "-W", type=int, default=width)


def image_pair_inputs(args) -> dict:
    """Two random images of the shape flags, both needing gradients (the ssim
    and photometric_error benchmarks)."""
    dtype = getattr(torch, args.dtype)
    shape = (args.batch, args.channels, args.height, args.width)
    return {
        "target": torch.rand(shape, dtype=dtype, requires_grad=True),
        "reconstructed": torch.rand(shape, dtype=dtype, requires_grad=True),
    }


def describe_image_pair(a) -> str:
    return (
        f"B={a.batch} C={a.channels} H={a.height} W={a.width} {a.dtype}, "
        "forward + backward into both images"
    )


def run_image_pair_benchmark(name: str, op: Callable, description: str) -> None:
    """The benchmark of an op on two images, ``op(target, reconstructed,
    backend=...)``: 640 x 192, B = 6, 3 channels by default."""
    case = Case(
        name,
        describe_image_pair,
        image_pair_inputs,
        lambda i, b: op(i["target"], i["reconstructed"], backend=b),
    )
    parser = base_parser(description)
    add_shape_arguments(parser, 6, 192, 640, channels=3)
    main(case, parser)


def _status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Linux: writing 5 to clear_refs resets VmHWM (peak RSS) to the current RSS."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
        return True
    except OSError:
        return False


def peak_growth_mb(fn: Callable[[], object]) -> float | None:
    """Peak RSS growth over the current RSS while ``fn()`` runs (None where
    Linux's /proc cannot tell)."""
    before = _status_kb("VmRSS")
    if before is None or not _reset_peak_rss():
        return None
    fn()
    return (_status_kb("VmHWM") - before) / 1024.0


# For the processes that measure memory: glibc returns freed blocks at once,
# so that a peak is that of the measured call, not left over from an earlier one.
PROMPT_FREE_ENV = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}


def compare(records: dict, fast: str, slow: str, ratio: str, value: str, higher_is_faster=False):
    """Adds to ``records[fast]`` the speed ratio ``ratio`` of ``value`` against
    ``records[slow]`` (> 1: faster) and ``memory_ratio`` (peak_mb, < 1: less)."""
    if fast not in records or slow not in records:
        return
    a, b = records[fast], records[slow]
    a[ratio] = a[value] / b[value] if higher_is_faster else b[value] / a[value]
    if a.get("peak_mb") and b.get("peak_mb"):
        a["memory_ratio"] = a["peak_mb"] / b["peak_mb"]


def _peak_memory_mb(case: Case, inputs: dict, backend: str) -> float | None:
    """Peak RSS growth over the inputs during one forward + backward."""

    def step():
        out = case.run(inputs, backend)
        out.backward(torch.ones_like(out))

    return peak_growth_mb(step)


def _worker(case: Case, args, threads: list[int]) -> None:
    """One backend in a fresh process: memory first (nothing freed before it
    can hide its peak), then the timings at every thread count."""
    backend = args.worker
    import mfdgeo.ops

    mfdgeo.ops.backend_info()  # load the kernels first: their loading is not the op's memory
    torch.manual_seed(args.seed)
    inputs = case.make_inputs(args)
    peak = None if args.no_memory else _peak_memory_mb(case, inputs, backend)
    rows = []
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        fwd, bwd = _time_backend(case, inputs, backend, args.repeats, args.warmup)
        rows.append(
            {
                "backend": backend,
                "threads": n_threads,
                "forward_ms": fwd,
                "backward_ms": bwd,
                "total_ms": fwd + bwd,
                "peak_mb": peak,
            }
        )
    print(json.dumps(rows))


def _run_worker(backend: str, argv: list[str]) -> list[dict]:
    # The script itself (python -m benchmarks.<name>) in a fresh process.
    cmd = [sys.executable, "-m", sys.modules["__main__"].__spec__.name, *argv]
    cmd += ["--worker", backend]
    result = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"benchmark worker for backend {backend!r} failed:\n{result.stderr}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def _time_backend(case: Case, inputs: dict, backend: str, repeats: int, warmup: int):
    forward, backward = [], []
    for i in range(warmup + repeats):
        for tensor in inputs.values():
            if isinstance(tensor, torch.Tensor):
                tensor.grad = None
        start = time.perf_counter()
        out = case.run(inputs, backend)
        fwd = (time.perf_counter() - start) * 1e3
        grad = torch.ones_like(out)
        start = time.perf_counter()
        out.backward(grad)
        bwd = (time.perf_counter() - start) * 1e3
        if i >= warmup:
            forward.append(fwd)
            backward.append(bwd)
    return statistics.median(forward), statistics.median(backward)


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"


def main(case: Case, parser: argparse.ArgumentParser, argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    threads = sorted({int(t) for t in args.threads.split(",") if t.strip()})
    if args.worker:
        _worker(case, args, threads)
        return {}
    import mfdgeo.ops

    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    worker_argv = [a for a in argv if a != "--json"]
    rows = [row for backend in backends for row in _run_worker(backend, worker_argv)]
    rows.sort(key=lambda r: (r["threads"], backends.index(r["backend"])))
    memory = {r["backend"]: r["peak_mb"] for r in rows}
    report = {
        "op": case.name,
        "setting": case.describe(args),
        "machine": machine_description(),
        "backend_info": str(mfdgeo.ops.backend_info()),
        "repeats": args.repeats,
        "rows": rows,
        "ratios": _ratios(rows, memory, threads),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_table(report))
    return report


def _ratios(rows, memory, threads) -> dict:
    by = {(r["backend"], r["threads"]): r for r in rows}
    top = max(threads)
    ratios = {}
    ref, cpp = by.get(("reference", top)), by.get(("cpp", top))
    if ref and cpp:
        ratios[f"speedup_forward_{top}t"] = ref["forward_ms"] / cpp["forward_ms"]
        ratios[f"speedup_backward_{top}t"] = ref["backward_ms"] / cpp["backward_ms"]
        ratios[f"speedup_total_{top}t"] = ref["total_ms"] / cpp["total_ms"]
    for backend in ("cpp", "chunked"):
        if memory.get("reference") and memory.get(backend):
            ratios[f"memory_{backend}_over_reference"] = memory[backend] / memory["reference"]
    one = by.get(("cpp", 1))
    if one and cpp and top > 1:
        ratios[f"cpp_scaling_{top}t_over_1t"] = one["total_ms"] / cpp["total_ms"]
    return ratios


def format_table(report: dict) -> str:
    lines = [
        f"{report['op']}: {report['setting']}",
        f"machine: {report['machine']}",
        f"{report['backend_info']}",
        f"median of {report['repeats']} repeats; peak memory = peak RSS growth of one forward+"
        "backward in a fresh process",
        "",
    ]
    width = max([10] + [len(r["backend"]) for r in report["rows"]])
    lines.append(
        f"{'backend':<{width}} {'threads':>7} {'forward ms':>11} {'backward ms':>12} "
        f"{'fwd+bwd ms':>11} {'peak MB':>9}"
    )
    for r in report["rows"]:
        peak = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.1f}"
        lines.append(
            f"{r['backend']:<{width}} {r['threads']:>7} {r['forward_ms']:>11.2f} "
            f"{r['backward_ms']:>12.2f} {r['total_ms']:>11.2f} {peak:>9}"
        )
    if report["ratios"]:
        lines.append("")
        for key, value in report["ratios"].items():
            lines.append(f"{key}: {value:.3g}" + ("" if key.startswith("memory") else "x"))
    return "\n".join(lines)
