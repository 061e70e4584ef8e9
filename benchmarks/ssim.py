"""Benchmark of mfdgeo.ops.ssim and mfdgeo.ops.photometric_error: C++ kernels
against the references (the photometric reference is Monodepth2's composition
of SSIM, L1 and the channel mean).

Default: 640 x 192, B = 6, 3 channels, float32, gradients into both images.
`--op ssim`, `--op photometric_error` or `--op both` (default); `--json` for machines.
"""

from __future__ import annotations

import json
import sys

import torch
from _harness import Case, add_shape_arguments, base_parser, format_table, main

import mfdgeo.ops as ops


def make_inputs(args) -> dict:
    dtype = getattr(torch, args.dtype)
    shape = (args.batch, args.channels, args.height, args.width)
    return {
        "target": torch.rand(shape, dtype=dtype, requires_grad=True),
        "reconstructed": torch.rand(shape, dtype=dtype, requires_grad=True),
    }


def describe(a) -> str:
    return (
        f"B={a.batch} C={a.channels} H={a.height} W={a.width} {a.dtype}, "
        "forward + backward into both images"
    )


CASES = {
    "ssim": Case(
        "ssim",
        describe,
        make_inputs,
        lambda i, b: ops.ssim(i["target"], i["reconstructed"], backend=b),
    ),
    "photometric_error": Case(
        "photometric_error",
        describe,
        make_inputs,
        lambda i, b: ops.photometric_error(i["target"], i["reconstructed"], backend=b),
    ),
}


def parser():
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--op", default="both", choices=["ssim", "photometric_error", "both"])
    add_shape_arguments(p, 6, 192, 640, channels=3)
    return p


if __name__ == "__main__":
    args, _ = parser().parse_known_args()
    names = list(CASES) if args.op == "both" else [args.op]
    if args.worker or len(names) == 1:
        main(CASES[names[0]], parser())
        sys.exit()
    reports = []
    for name in names:
        argv = [a for a in sys.argv[1:] if a != "--json"] + ["--op", name, "--json"]
        reports.append(main(CASES[name], parser(), argv, quiet=True))
    if args.json:
        print(json.dumps(reports, indent=2))
    else:
        print("\n\n".join(format_table(r) for r in reports))
