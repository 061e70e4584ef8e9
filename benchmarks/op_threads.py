"""1 thread against 2 for the C++ ops at growing sizes: where a second thread
starts to pay, which sets the kernels' grain (csrc/parallel_grain.h).

    python -m benchmarks.op_threads [--ops warp,photometric_error,cost_volume] [--json]

Forward + backward of one call (B = 1; the warp and the photometric error on
3-channel images, gradients into every input that takes one; the cost
volume with C = 16 features and 8 bins), the mean of enough calls for about
20,000 pixels, after 3 warm-up calls, alternating the thread counts at each
size. Run it with the OpenMP wait policy you train with (the command lines
set ``OMP_WAIT_POLICY=PASSIVE``).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

import mfdgeo.ops as ops

SIZES = ((6, 20), (12, 40), (24, 80), (48, 160), (96, 320), (192, 640))


def pinhole(H, W):
    return torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1.0]])


def small_motion():
    T = torch.eye(4)
    T[:3, 3] = torch.tensor([0.05, -0.02, 0.1])
    return T


def warp_call(H, W):
    source = torch.rand(1, 3, H, W, requires_grad=True)
    depth = (torch.rand(1, 1, H, W) * 10 + 1).requires_grad_(True)
    K, T = pinhole(H, W)[None], small_motion()[None].requires_grad_(True)

    def call():
        warped, _ = ops.backproject_warp(source, depth, K, T)
        warped.sum().backward()

    return call


def photometric_call(H, W):
    target, reconstructed = torch.rand(1, 3, H, W), torch.rand(1, 3, H, W, requires_grad=True)

    def call():
        ops.photometric_error(target, reconstructed).sum().backward()

    return call


def cost_volume_call(H, W):
    target = torch.rand(1, 16, H, W, requires_grad=True)
    sources = torch.rand(1, 1, 16, H, W, requires_grad=True)
    K, T = pinhole(H, W)[None], small_motion()[None, None]
    bins = torch.linspace(1.0, 20.0, 8)

    def call():
        ops.cost_volume(target, sources, K, T, bins)[0].sum().backward()

    return call


CALLS = {"warp": warp_call, "photometric_error": photometric_call, "cost_volume": cost_volume_call}


def mean_us(call, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - start) / repeats * 1e6


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ops", default=",".join(CALLS))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    records = []
    for op in args.ops.split(","):
        for H, W in SIZES:
            call = CALLS[op](H, W)
            repeats = max(5, 20000 // (H * W))
            for _ in range(3):
                call()
            times = {1: [], 2: []}
            for _ in range(2):  # alternating
                for threads in (1, 2):
                    torch.set_num_threads(threads)
                    times[threads].append(mean_us(call, repeats))
            one, two = min(times[1]), min(times[2])
            records.append(
                {"op": op, "height": H, "width": W, "one_thread_us": one, "two_threads_us": two}
            )
    policy = os.environ.get("OMP_WAIT_POLICY", "default")
    if args.json:
        print(json.dumps({"omp_wait_policy": policy, "records": records}, indent=2))
        return records
    print(f"OMP_WAIT_POLICY={policy}; forward + backward, B = 1")
    print(
        f"{'op':>18} {'size':>8} {'pixels':>7} {'1 thread us':>12} {'2 threads us':>13} {'2/1':>5}"
    )
    for r in records:
        print(
            f"{r['op']:>18} {r['height']:>3}x{r['width']:<4} {r['height'] * r['width']:7d} "
            f"{r['one_thread_us']:12.0f} {r['two_threads_us']:13.0f} "
            f"{r['two_threads_us'] / r['one_thread_us']:5.2f}"
        )
    return records


if __name__ == "__main__":
    main()
