"""Training-step cost of the multi-frame depth network: gradients through the
cost volume on (mfdgeo's default) or off (ManyDepth), fusion block on or off.

Each "backend" below is a network configuration; all use the C++ cost
volume. Default: B = 2, 640 x 192, one source view, 96 bins, float32; the
timed backward is that of the mean finest disparity. `--json` for machines.
"""

from __future__ import annotations

import torch

from benchmarks._harness import Case, add_shape_arguments, base_parser, main
from mfdgeo.models import MultiFrameDepthNet

CONFIGS = {
    "grad_on": {"cost_volume_grad": True},
    "grad_off": {"cost_volume_grad": False},
    "grad_on_nofusion": {"cost_volume_grad": True, "fusion": False},
    "grad_off_nofusion": {"cost_volume_grad": False, "fusion": False},
}
_nets: dict = {}


def make_inputs(args) -> dict:
    B, H, W = args.batch, args.height, args.width
    T = torch.eye(4).repeat(B, 1, 1, 1)
    T[..., 2, 3] = 0.8  # the previous frame's camera, 0.8 m behind
    return {
        "target": torch.rand(B, 3, H, W),
        "sources": torch.rand(B, 1, 3, H, W),
        "K": torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]]).expand(
            B, 3, 3
        ),
        "T": T,
    }


def run(inputs: dict, backend: str) -> torch.Tensor:
    if backend not in _nets:
        torch.manual_seed(0)
        _nets[backend] = MultiFrameDepthNet(**CONFIGS[backend])
    out = _nets[backend](inputs["target"], inputs["sources"], inputs["K"], inputs["T"], 0.1, 10.0)
    return out[("disp", 0)].mean()


CASE = Case(
    name="multiframe_training_step",
    describe=lambda a: f"B={a.batch} H={a.height} W={a.width} S=1 D=96 float32, forward + backward",
    make_inputs=make_inputs,
    run=run,
)


def parser():
    p = base_parser(__doc__.splitlines()[0])
    p.set_defaults(backends=",".join(CONFIGS), threads="2", repeats=3)
    add_shape_arguments(p, 2, 192, 640)
    return p


if __name__ == "__main__":
    main(CASE, parser())
