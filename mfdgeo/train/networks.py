"""The networks of a run, built from its options, and depth inference with
them: shared by the trainer, ``mfdgeo.train.evaluate``, ``mfdgeo.train.predict`` and the
mask generation, so that all of them compute depth the same way."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from mfdgeo.geometry import disp_to_depth
from mfdgeo.models import MultiFrameDepthNet, PoseNet, SingleFrameDepthNet

# Options that fix the architecture: opt.json keeps them, loading rebuilds from them.
ARCHITECTURE = (
    "recipe", "teacher", "no_fusion", "num_depth_bins", "matching", "height", "width",
    "min_depth", "max_depth", "scales", "cost_volume_grad", "depth_binning",
    "max_depth_bin_scale",
)  # fmt: skip
MULTI_FRAME_RECIPES = ("manydepth", "inconsistent", "final")


@dataclass
class Networks:
    """A run's networks (None where the run has none: a teacher run has no
    multi-frame network) and what inference needs besides them."""

    depth: MultiFrameDepthNet | None
    pose: PoseNet | None
    teacher: SingleFrameDepthNet | None
    min_depth_bin: float = 0.1
    max_depth_bin: float = 10.0
    height: int = 192
    width: int = 640
    min_depth: float = 0.1
    max_depth: float = 100.0
    options: dict = field(default_factory=dict)

    def modules(self) -> dict:
        return {
            name: net
            for name, net in (("depth", self.depth), ("pose", self.pose), ("teacher", self.teacher))
            if net is not None
        }

    def to(self, device) -> Networks:
        for net in self.modules().values():
            net.to(device)
        return self

    def eval(self) -> Networks:
        for net in self.modules().values():
            net.eval()
        return self


def architecture(opt) -> dict:
    """The architecture options of ``opt`` (a Namespace or a dict)."""
    values = opt if isinstance(opt, dict) else vars(opt)
    return {name: values[name] for name in ARCHITECTURE if name in values}


def build_networks(opt) -> Networks:
    """Fresh networks for the options (Namespace or dict) of a run."""
    arch = architecture(opt)
    scales = tuple(arch.get("scales", (0, 1, 2, 3)))
    depth = None
    if arch["recipe"] in MULTI_FRAME_RECIPES:
        depth = MultiFrameDepthNet(
            num_depth_bins=arch["num_depth_bins"],
            fusion=not arch["no_fusion"],
            cost_volume_grad=arch.get("cost_volume_grad", True),
            matching=arch.get("matching", "mfdgeo"),
            scales=scales,
            binning=arch.get("depth_binning", "linear"),
            max_bin_scale=arch.get("max_depth_bin_scale", 1.0),
        )
    teacher_scales = scales if arch["teacher"] == "resnet18" else (0,)
    return Networks(
        depth=depth,
        pose=PoseNet(),
        teacher=SingleFrameDepthNet(arch["teacher"], scales=teacher_scales),
        height=arch["height"],
        width=arch["width"],
        min_depth=arch.get("min_depth", 0.1),
        max_depth=arch.get("max_depth", 100.0),
        options=dict(opt if isinstance(opt, dict) else vars(opt)),
    )


def disparity_to_depth(disp: torch.Tensor, size, min_depth: float, max_depth: float):
    """Monodepth2: a sigmoid disparity, upsampled bilinearly to ``size``
    (H, W) first, to depth [B, 1, H, W]."""
    if disp.shape[-2:] != tuple(size):
        disp = F.interpolate(disp, size=tuple(size), mode="bilinear", align_corners=False)
    return disp_to_depth(disp, min_depth, max_depth)[1]


def matching_poses(pose: PoseNet, frames: dict, offsets) -> torch.Tensor:
    """T (target -> source) for each earlier frame of ``offsets`` (-1, -2, ...)
    as ManyDepth builds the cost volume's poses: frame to frame, each step
    (f + 1 -> f) from the pose net, composed towards the target.
    ``frames`` {offset: [B, 3, H, W]} holds 0 and every offset down to the
    earliest. Returns [B, len(offsets), 4, 4]."""
    composed, out = None, {}
    for f in range(-1, min(offsets) - 1, -1):
        step = pose(frames[f + 1], frames[f], -1)  # T_{f+1 -> f}
        composed = step if composed is None else step @ composed
        out[f] = composed
    return torch.stack([out[f] for f in offsets], dim=1)


@torch.no_grad()
def predict_depth(
    nets: Networks, target, K, previous=None, mode: str = "multi", zero_cost_volume=False,
    static_camera=False, offsets=None,
) -> dict:  # fmt: skip
    """Depth of ``target`` [B, 3, H, W] (at the networks' resolution).

    Args:
        K: [B, 3, 3] or [B, 4, 4] intrinsics of ``target``.
        previous: {offset: [B, 3, H, W]} earlier frames (multi mode), holding
            every offset from -1 down to the earliest of ``offsets``.
        mode: ``"multi"`` (the multi-frame network) or ``"mono"`` (the teacher).
        zero_cost_volume: ManyDepth's evaluation flag: match with zero poses
            (an empty cost volume).
        static_camera: ManyDepth's flag: the lookup frames are the target.
        offsets: the frames matched against (default ``[-1]``).

    Returns:
        {"depth": [B, 1, H, W]} and, in multi mode, "lowest_cost",
        "confidence" and "poses" [B, S, 4, 4].
    """
    size = target.shape[-2:]
    if mode == "mono":
        if nets.teacher is None:
            raise ValueError("predict_depth: mode 'mono' needs a teacher, this run has none")
        disp = nets.teacher(target)[("disp", 0)]
        return {"depth": disparity_to_depth(disp, size, nets.min_depth, nets.max_depth)}
    if mode != "multi":
        raise ValueError(f"predict_depth: argument 'mode' must be 'multi' or 'mono', got {mode!r}")
    if nets.depth is None or nets.pose is None:
        raise ValueError("predict_depth: mode 'multi' needs a multi-frame network and a pose net")
    offsets = list(offsets or [-1])
    frames = {0: target, **(previous or {})}
    missing = [f for f in range(-1, min(offsets) - 1, -1) if f not in frames]
    if missing:
        raise ValueError(f"predict_depth: argument 'previous' lacks frames {missing}")
    poses = matching_poses(nets.pose, frames, offsets)
    lookups = torch.stack([target if static_camera else frames[f] for f in offsets], dim=1)
    if zero_cost_volume:
        poses = torch.zeros_like(poses)
    K3 = K[..., :3, :3]
    outputs = nets.depth(target, lookups, K3, poses, nets.min_depth_bin, nets.max_depth_bin)
    return {
        "depth": disparity_to_depth(outputs[("disp", 0)], size, nets.min_depth, nets.max_depth),
        "lowest_cost": outputs["lowest_cost"],
        "confidence": outputs["confidence"],
        "poses": poses,
    }
