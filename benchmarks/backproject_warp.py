"""Benchmark of mfdgeo.ops.backproject_warp: C++ kernel against the reference,
and Monodepth2's BackprojectDepth + Project3D + grid_sample for comparison.

Default: 640 x 192, B = 6, 3 channels, float32, border padding, gradients
into source, depth and T. `--json` for machines.
"""

from __future__ import annotations

import torch

import mfdgeo.ops as ops
from benchmarks._harness import Case, add_shape_arguments, base_parser, main


def make_inputs(args) -> dict:
    dtype = getattr(torch, args.dtype)
    B, C, H, W = args.batch, args.channels, args.height, args.width
    K = torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], dtype=dtype)
    T = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    T[:, 2, 3] = -0.8  # about a KITTI frame of forward motion
    T[:, 0, 3] = 0.03
    return {
        "source": torch.rand(B, C, H, W, dtype=dtype, requires_grad=True),
        "depth": (1 + 30 * torch.rand(B, 1, H, W, dtype=dtype)).requires_grad_(),
        "K": K,
        "T": T.requires_grad_(),
        "padding": args.padding,
    }


def monodepth2_warp(source, depth, K, T, padding):
    """Monodepth2's formulation (layers.py), written out for the comparison."""
    B, _, H, W = source.shape
    v, u = torch.meshgrid(
        torch.arange(H, dtype=source.dtype), torch.arange(W, dtype=source.dtype), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, -1).expand(B, 3, -1)
    K4 = torch.eye(4, dtype=source.dtype).repeat(B, 1, 1)
    K4[:, :3, :3] = K
    cam = depth.reshape(B, 1, -1) * (torch.linalg.inv(K4)[:, :3, :3] @ pix)
    cam = torch.cat([cam, torch.ones_like(cam[:, :1])], 1)
    points = (K4 @ T)[:, :3, :] @ cam
    pix = points[:, :2] / (points[:, 2:3] + 1e-7)
    pix = pix.reshape(B, 2, H, W).permute(0, 2, 3, 1)
    grid = torch.stack([pix[..., 0] / (W - 1), pix[..., 1] / (H - 1)], -1)
    grid = (grid - 0.5) * 2
    return torch.nn.functional.grid_sample(source, grid, padding_mode=padding, align_corners=True)


def run(inputs: dict, backend: str) -> torch.Tensor:
    args = (inputs["source"], inputs["depth"], inputs["K"], inputs["T"])
    if backend == "monodepth2":
        return monodepth2_warp(*args, inputs["padding"])
    return ops.backproject_warp(*args, padding=inputs["padding"], backend=backend)[0]


CASE = Case(
    name="backproject_warp",
    describe=lambda a: (
        f"B={a.batch} C={a.channels} H={a.height} W={a.width} {a.dtype} padding={a.padding}, "
        "forward + backward into source, depth and T"
    ),
    make_inputs=make_inputs,
    run=run,
)


def parser():
    p = base_parser(__doc__.splitlines()[0])
    p.set_defaults(backends="reference,cpp,monodepth2")
    add_shape_arguments(p, 6, 192, 640, channels=3)
    p.add_argument("--padding", default="border", choices=["border", "zeros"])
    return p


if __name__ == "__main__":
    main(CASE, parser())
