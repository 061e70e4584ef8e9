"""onnxruntime against torch: milliseconds per frame (B = 1) of the models
that ``mfdgeo-export`` writes, and of the same networks in torch:

- ``mono``: the HRNet-18 teacher (``--mode mono``);
- ``multi``: the pose net and the multi-frame network with fusion and 96
  bins (``--mode multi``).

Torch runs the library's inference (``predict_depth``, the C++ cost volume,
float32 NCHW, as ``mfdgeo.cli.predict``); onnxruntime runs the exported graph
(the plain-torch cost volume, GridSample) on its CPU provider with every
graph optimisation. Both on ``--threads`` threads (torch's intra-op threads,
onnxruntime's intra-op pool; one inter-op thread).

    python -m benchmarks.onnx_inference [--size 640x192] [--threads N] [--repeats 20]
                                        [--modes mono,multi] [--json]

Random weights (seed 0), saved as a weights folder and exported once in this
process (the export time is reported, not timed against anything); each
(mode, runtime) is timed in its own process, a warm-up call first, the
median of ``--repeats`` calls reported, so that one runtime's threads (torch's
spinning OpenMP workers) never compete with the other's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks._harness import machine_description

ROOT = Path(__file__).resolve().parents[1]
MODES = ("mono", "multi")
RUNTIMES = ("torch", "onnxruntime")
# The instruction sets that decide both runtimes' convolution kernels.
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")
OPTIONS = {
    "recipe": "final",
    "teacher": "hrnet18",
    "no_fusion": False,
    "num_depth_bins": 96,
    "min_depth": 0.1,
    "max_depth": 100.0,
}


def cpu_flags() -> list[str]:
    """The CPU_FLAGS this machine has (Linux's /proc/cpuinfo; [] elsewhere)."""
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return [flag for flag in CPU_FLAGS if flag in have]
    except OSError:
        pass
    return []


def prepare(root: Path, width: int, height: int, modes) -> dict:
    """Writes the weights folder and each mode's ONNX model under ``root``;
    returns {mode: export seconds}."""
    from mfdgeo.engine.checkpoint import save_weights
    from mfdgeo.engine.networks import build_networks
    from mfdgeo.tasks.export import export_graph

    torch.manual_seed(0)
    options = {**OPTIONS, "height": height, "width": width}
    nets = build_networks(options).eval()
    nets.min_depth_bin, nets.max_depth_bin = 1.0, 60.0
    save_weights(root / "weights", nets, options)
    seconds = {}
    for mode in modes:
        start = time.perf_counter()
        export_graph(nets, mode, root / f"{mode}.onnx", height, width, batch=1)
        seconds[mode] = time.perf_counter() - start
    return seconds


def worker(args) -> dict:
    """Times one (mode, runtime); also returns its disparity's max abs
    difference from the other runtime's, as a check that both ran the same
    network (computed outside the timed calls)."""
    from mfdgeo.engine.checkpoint import load_networks
    from mfdgeo.tasks.export import INPUTS, example_inputs, graph_of

    torch.set_num_threads(args.threads)
    root = Path(args.root)
    nets = load_networks(root / "weights")
    graph = graph_of(nets, args.mode)
    names = INPUTS[args.mode]
    inputs = example_inputs(args.mode, 1, args.height, args.width, seed=1)
    with torch.no_grad():
        reference = graph(*(inputs[name] for name in names))[0].numpy()
    if args.worker == "torch":

        def call():
            with torch.no_grad():
                return graph(*(inputs[name] for name in names))[0].numpy()

    else:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = args.threads
        options.inter_op_num_threads = 1
        session = ort.InferenceSession(
            str(root / f"{args.mode}.onnx"), options, providers=["CPUExecutionProvider"]
        )
        feed = {name: inputs[name].numpy() for name in names}

        def call():
            return session.run(["disp"], feed)[0]

    difference = float(abs(call() - reference).max())  # the warm-up call
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return {"ms": statistics.median(times) * 1e3, "min_ms": min(times) * 1e3, "diff": difference}


def run_worker(runtime: str, mode: str, root: Path, args) -> dict:
    argv = [sys.executable, "-m", "benchmarks.onnx_inference", "--worker", runtime]
    argv += ["--mode", mode, "--root", str(root), "--size", args.size]
    argv += ["--threads", str(args.threads), "--repeats", str(args.repeats)]
    done = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"worker ({runtime}, {mode}) failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def table(records: list[dict], args, load: dict, exports: dict) -> str:
    import onnxruntime as ort

    lines = [
        f"{machine_description()}, onnxruntime {ort.__version__}; CPU flags: "
        f"{', '.join(cpu_flags()) or 'none of ' + ', '.join(CPU_FLAGS)}",
        f"{args.threads} threads, B = 1, {args.size}, median of {args.repeats} calls; load "
        f"average before {load['before'][0]:.2f}, after {load['after'][0]:.2f}; export "
        + ", ".join(f"{mode} {seconds:.0f} s" for mode, seconds in exports.items()),
        "",
        "| mode | torch ms/frame | onnxruntime ms/frame | torch / onnxruntime | max abs diff |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for r in records:
        lines.append(
            f"| {r['mode']} | {r['torch_ms']:.1f} | {r['onnxruntime_ms']:.1f} | "
            f"{r['ratio']:.2f}x | {r['max_abs_diff']:.2g} |"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="640x192", help="WxH, multiples of 32")
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--json", action="store_true")
    p.add_argument("--worker", choices=RUNTIMES, help=argparse.SUPPRESS)
    p.add_argument("--mode", choices=MODES, help=argparse.SUPPRESS)
    p.add_argument("--root", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.width, args.height = (int(x) for x in args.size.split("x"))
    if args.worker:
        print(json.dumps(worker(args)))
        return []
    modes = args.modes.split(",")
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        exports = prepare(root, args.width, args.height, modes)
        load_before = os.getloadavg()
        for mode in modes:
            timed = {runtime: run_worker(runtime, mode, root, args) for runtime in RUNTIMES}
            records.append(
                {
                    "mode": mode,
                    "size": args.size,
                    "batch": 1,
                    "threads": args.threads,
                    "torch_ms": timed["torch"]["ms"],
                    "onnxruntime_ms": timed["onnxruntime"]["ms"],
                    "ratio": timed["torch"]["ms"] / timed["onnxruntime"]["ms"],
                    "max_abs_diff": timed["onnxruntime"]["diff"],
                    "export_s": exports[mode],
                }
            )
        load = {"before": load_before, "after": os.getloadavg()}
    if args.json:
        print(json.dumps({"load_average": load, "records": records}, indent=2))
    else:
        print(table(records, args, load, exports))
    return records


if __name__ == "__main__":
    main()
