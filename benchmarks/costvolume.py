"""Benchmark of mfdgeo.ops.cost_volume: C++ kernel against the reference.

Default: ManyDepth's KITTI setting (B = 6, C = 64, 48 x 160, i.e. 1/4 of
640 x 192, D = 96, S = 1, float32, gradients into target and sources).
`python -m benchmarks.costvolume --help` lists the flags; `--json` for machines.
"""

from __future__ import annotations

import math

import torch

from benchmarks._harness import Case, add_shape_arguments, base_parser, main


def make_inputs(args) -> dict:
    dtype = getattr(torch, args.dtype)
    B, S, C, H, W, D = args.batch, args.sources, args.channels, args.height, args.width, args.bins
    target = torch.randn(B, C, H, W, dtype=dtype, requires_grad=True)
    sources = torch.randn(B, S, C, H, W, dtype=dtype, requires_grad=True)
    # KITTI-like intrinsics (ManyDepth's normalised K scaled to this size).
    K = torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], dtype=dtype)
    # Forward motion of about 1 m with a small yaw, per source view.
    T = torch.eye(4, dtype=dtype).repeat(B, S, 1, 1)
    for s in range(S):
        angle = 0.01 * (s + 1)
        T[:, s, 0, 0] = T[:, s, 2, 2] = math.cos(angle)
        T[:, s, 0, 2], T[:, s, 2, 0] = math.sin(angle), -math.sin(angle)
        T[:, s, 2, 3] = -1.0 * (s + 1)
        T[:, s, 0, 3] = 0.05
    bins = torch.linspace(0.1, 10.0, D, dtype=dtype)
    return {"target": target, "sources": sources, "K": K, "T": T, "bins": bins}


def run(inputs: dict, backend: str) -> torch.Tensor:
    cost, _ = __import__("mfdgeo.ops", fromlist=["cost_volume"]).cost_volume(
        inputs["target"],
        inputs["sources"],
        inputs["K"],
        inputs["T"],
        inputs["bins"],
        backend=backend,
    )
    return cost


CASE = Case(
    name="cost_volume",
    describe=lambda a: (
        f"B={a.batch} C={a.channels} H={a.height} W={a.width} D={a.bins} "
        f"S={a.sources} {a.dtype}, forward + backward into target and sources"
    ),
    make_inputs=make_inputs,
    run=run,
)


def parser():
    p = base_parser(__doc__.splitlines()[0])
    add_shape_arguments(p, 6, 48, 160, channels=64)
    p.add_argument("--bins", "-D", type=int, default=96)
    p.add_argument("--sources", "-S", type=int, default=1)
    return p


if __name__ == "__main__":
    main(CASE, parser())
