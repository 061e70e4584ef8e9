"""The networks of a run, built from its options, and depth inference with
them: one path (:func:`iter_depth`, :func:`batch_depth`, :func:`predict_depth`)
shared by the trainer, the evaluation, the mask generation and prediction, so
that all of them compute depth the same way."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from mfdgeo.engine.choices import VARIANTS as _VARIANTS
from mfdgeo.engine.choices import (
    DepthBinning,
    DepthMode,
    Matching,
    MatchingPoses,
    Mode,
    Teacher,
    WeightsInit,
    plain,
)
from mfdgeo.engine.recipes import is_multi_frame
from mfdgeo.geometry import AdaptiveDepthRange, disp_to_depth
from mfdgeo.models import MultiFrameDepthNet, PoseNet, SingleFrameDepthNet


@dataclass(frozen=True, kw_only=True)
class Architecture:
    """The options that fix a run's networks (:data:`ARCHITECTURE`, which
    opt.json keeps and loading rebuilds from), typed. A default is what an
    opt.json of an earlier version, written before the option, meant; the
    multi-frame network's ``no_fusion`` and ``num_depth_bins`` have none
    (None for a recipe without one)."""

    recipe: str
    teacher: Teacher
    no_fusion: bool | None = None
    num_depth_bins: int | None = None
    matching: Matching = Matching.MFDGEO
    height: int
    width: int
    min_depth: float = 0.1
    max_depth: float = 100.0
    scales: tuple[int, ...] = (0, 1, 2, 3)
    cost_volume_grad: bool = True
    depth_binning: DepthBinning = DepthBinning.LINEAR
    max_depth_bin_scale: float = 1.0

    def __post_init__(self):
        for name, kind in (
            ("teacher", Teacher),
            ("matching", Matching),
            ("depth_binning", DepthBinning),
        ):
            object.__setattr__(self, name, kind.parse(getattr(self, name), f"--{name}"))
        object.__setattr__(self, "scales", tuple(self.scales))

    @classmethod
    def from_options(cls, opt) -> Architecture:
        """The architecture of a run's options: a TrainConfig, a Namespace or
        a dict (opt.json's); an Architecture is returned as it is. KeyError
        naming an option that has no default and is missing (the recipe, the
        teacher, the size; the multi-frame network's fusion and bins)."""
        if isinstance(opt, Architecture):
            return opt
        values = _option_values(opt)
        given = {name: values[name] for name in ARCHITECTURE if name in values}
        required = ["recipe"]
        if is_multi_frame(given.get("recipe")):
            required += ["num_depth_bins", "no_fusion"]
        for name in (*required, "teacher", "height", "width"):
            if name not in given:
                raise KeyError(name)
        return cls(**given)

    from_config = from_options

    @property
    def multi_frame(self) -> bool:
        """The run has the multi-frame network (its recipe's)."""
        return is_multi_frame(self.recipe)

    @property
    def teacher_scales(self) -> tuple[int, ...]:
        """The teacher's decoder scales: a ResNet-18 teacher's are the
        loss's (ManyDepth's), an HRNet-18 teacher has the full size only."""
        return self.scales if self.teacher == Teacher.RESNET18 else (0,)

    def as_dict(self) -> dict:
        """Plain values (scales as a list), as opt.json keeps them."""
        values = plain({name: getattr(self, name) for name in ARCHITECTURE})
        return {**values, "scales": list(self.scales)}


# Options that fix the architecture: opt.json keeps them, loading rebuilds from them.
ARCHITECTURE = tuple(f.name for f in fields(Architecture))


def _option_values(opt) -> dict:
    """A run's options (a TrainConfig, a Namespace or a dict) as a dict of
    plain values."""
    if isinstance(opt, dict):
        return dict(opt)
    if hasattr(opt, "as_dict"):  # a TrainConfig or an Architecture
        return opt.as_dict()
    return dict(vars(opt))


class BinBound:
    """A bound of :attr:`Networks.bins` as an attribute of the networks."""

    def __init__(self, name: str):
        self.name = name

    def __get__(self, nets, owner=None):
        return self if nets is None else getattr(nets.bins, self.name)

    def __set__(self, nets, value: float) -> None:
        setattr(nets.bins, self.name, float(value))


@dataclass
class Networks:
    """A run's networks (None where the run has none: a teacher run has no
    multi-frame network) and what inference needs besides them."""

    depth: MultiFrameDepthNet | None
    pose: PoseNet | None
    teacher: SingleFrameDepthNet | None
    # The cost volume's bins: the one home of their range (a trainer's
    # adaptive range is this object; loading and saving read it).
    bins: AdaptiveDepthRange = field(default_factory=AdaptiveDepthRange)
    height: int = 192
    width: int = 640
    min_depth: float = 0.1
    max_depth: float = 100.0
    options: dict = field(default_factory=dict)

    # The bounds of the bins, read and written through ``bins``.
    min_depth_bin = BinBound("min_depth_bin")
    max_depth_bin = BinBound("max_depth_bin")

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
    """The architecture options of ``opt`` (a Namespace or a dict) that it
    holds, as it holds them."""
    values = opt if isinstance(opt, dict) else vars(opt)
    return {name: values[name] for name in ARCHITECTURE if name in values}


def build_networks(config, options: dict | None = None) -> Networks:
    """Fresh networks of ``config``: an :class:`Architecture`, or a run's
    options (a TrainConfig, a Namespace or a dict, as opt.json holds them),
    read by :meth:`Architecture.from_options`. ``options`` become the
    networks' ``options`` (default: those of ``config``, plain values)."""
    arch = Architecture.from_options(config)
    depth = None
    if arch.multi_frame:
        depth = MultiFrameDepthNet(
            num_depth_bins=arch.num_depth_bins,
            fusion=not arch.no_fusion,
            cost_volume_grad=arch.cost_volume_grad,
            matching=arch.matching.value,
            scales=arch.scales,
            binning=arch.depth_binning.value,
            max_bin_scale=arch.max_depth_bin_scale,
        )
    return Networks(
        depth=depth,
        pose=PoseNet(),
        teacher=SingleFrameDepthNet(arch.teacher.value, scales=arch.teacher_scales),
        height=arch.height,
        width=arch.width,
        min_depth=arch.min_depth,
        max_depth=arch.max_depth,
        options=_option_values(config) if options is None else dict(options),
    )


def disparity_to_depth(disp: torch.Tensor, size, min_depth: float, max_depth: float):
    """Monodepth2: a sigmoid disparity, upsampled bilinearly to ``size``
    (H, W) first, to depth [B, 1, H, W]."""
    if disp.shape[-2:] != tuple(size):
        disp = F.interpolate(disp, size=tuple(size), mode="bilinear", align_corners=False)
    return disp_to_depth(disp, min_depth, max_depth)[1]


def matching_chain(offsets) -> list[int]:
    """Every frame a cost volume matching ``offsets`` reads besides the
    target: its poses are composed frame to frame, so -3 needs -1 and -2
    too, and +2 needs +1. Earlier frames first (-1, -2, ..., then 1, 2, ...)."""
    earliest, latest = min(min(offsets), 0), max(max(offsets), 0)
    return list(range(-1, earliest - 1, -1)) + list(range(1, latest + 1))


def matching_poses(pose: PoseNet, frames: dict, offsets) -> torch.Tensor:
    """T (target -> source) for each frame of ``offsets`` (-1, -2, ... and
    with --use_future_frame +1) as ManyDepth builds the cost volume's poses:
    frame to frame, each step (f + 1 -> f for an earlier frame, f - 1 -> f
    for a later one) from the pose net, composed towards the target.
    ``frames`` {offset: [B, 3, H, W]} holds 0 and :func:`matching_chain`.
    Returns [B, len(offsets), 4, 4]."""
    out = {}
    for direction in (-1, 1):
        composed = None
        for f in (f for f in matching_chain(offsets) if f * direction > 0):
            step = pose(frames[f - direction], frames[f], direction)  # T_{f-dir -> f}
            composed = step if composed is None else step @ composed
            out[f] = composed
    return torch.stack([out[f] for f in offsets], dim=1)


def broken_chains(missing: dict, offsets) -> torch.Tensor:
    """[B, len(offsets)] bool: the pose of each frame of ``offsets`` passes
    through a missing frame (``missing`` {offset: [B] bool} for the
    :func:`matching_chain`), so it cannot be composed: ManyDepth zeroes it."""
    broken = {}
    for f in matching_chain(offsets):
        inner = f + 1 if f < 0 else f - 1
        broken[f] = missing[f] | broken[inner] if inner else missing[f]
    return torch.stack([broken[f] for f in offsets], dim=1)


# Where the cost volume's poses come from (--matching_poses): the pose net, as
# in ManyDepth, or the synthetic data's truth (an oracle, for diagnosis).
MATCHING_POSES = MatchingPoses.choices()


def truth_in_network_unit(true_T: torch.Tensor, net_T: torch.Tensor) -> torch.Tensor:
    """True poses ``true_T`` [B, S, 4, 4] (metres) in the networks' unit of
    length: their rotation, and their translation scaled by the median over
    the batch of |t| of the pose net's ``net_T`` over |t| of the truth (the
    depth bins follow the teacher's depth, whose unit is the pose net's).
    Pairs without motion (|t| = 0 in either) do not vote."""
    true_t, net_t = true_T[..., :3, 3], net_T[..., :3, 3].to(true_T.dtype)
    true_norm, net_norm = true_t.norm(dim=-1), net_t.norm(dim=-1)
    moving = (true_norm > 0) & (net_norm > 0)
    scale = true_norm.new_ones(())
    if moving.any():
        scale = (net_norm[moving] / true_norm[moving]).median()
    out = true_T.clone()
    out[..., :3, 3] = true_t * scale
    return out


# --- inference: one path for every tool ---------------------------------------
#
# ManyDepth's flags say "mono" for three different things (the teacher, an
# empty cost volume in test_simple's --mode mono, the median-scaling protocol
# of evaluate_depth's --eval_mono); the library has one name for each.
# The names a mode is made of (DepthMode's values; a parsed mode: Mode).
MODES = DepthMode.choices()
# The multi-frame variants, which combine: "zero_cost_volume+static_camera" is
# ManyDepth's evaluation with both of its flags.
VARIANTS = plain(_VARIANTS)

# ManyDepth's command-line names -> the library's modes: the one place they meet.
# predict --mode (ManyDepth's test_simple): its "mono" is the empty cost volume.
PREDICT_MODES = {"multi": "multi_frame", "mono": "zero_cost_volume", "teacher": "teacher"}


def evaluation_mode(
    eval_teacher: bool = False, zero_cost_volume: bool = False, static_camera: bool = False
) -> str:
    """evaluate's flags (ManyDepth's evaluate_depth) -> the library's mode:
    --eval_teacher is the teacher; --zero_cost_volume and --static_camera are
    variants of the multi-frame network, together or alone. (--eval_mono names
    the median-scaling protocol and selects no network.)"""
    if eval_teacher:
        return "teacher"
    flags = {"zero_cost_volume": zero_cost_volume, "static_camera": static_camera}
    return "+".join(name for name, on in flags.items() if on) or "multi_frame"


def mode_flags(mode, caller: str = "predict_depth") -> frozenset[DepthMode]:
    """What ``mode`` asks for: {"teacher"}, the empty set (the multi-frame
    network as it is) or its variants of VARIANTS (:attr:`Mode.flags`, str
    members). ``mode`` is a :class:`Mode`, a name of MODES or variants joined
    by "+" (in any order). ValueError naming ``caller``."""
    return Mode.parse(mode, caller).flags


@torch.no_grad()
def predict_depth(
    nets: Networks,
    target,
    K,
    previous=None,
    mode: str = "multi_frame",
    offsets=None,
    true_poses=None,
) -> dict:
    """Depth of ``target`` [B, 3, H, W] (at the networks' resolution): the
    per-tensor core of :func:`batch_depth` and :func:`iter_depth`.

    Args:
        K: [B, 3, 3] or [B, 4, 4] intrinsics of ``target``.
        previous: {offset: [B, 3, H, W]} the neighbour frames (multi-frame
            modes but static_camera), holding :func:`matching_chain` of
            ``offsets`` (every frame from -1 down to the earliest, and up to
            the latest with +1): the poses are composed frame to frame.
        mode: ``"teacher"`` (the single-frame teacher), ``"multi_frame"``
            (the multi-frame network) or its variants (:func:`mode_flags`):
            ``"zero_cost_volume"`` (ManyDepth's flag: zero poses, an empty
            cost volume), ``"static_camera"`` (ManyDepth's: every lookup frame
            is the target, before the poses are predicted; ``previous`` is not
            read), ``"lowest_cost"`` (the depth is the cost volume's
            lowest-cost depth, upsampled nearest to the target's size).
        offsets: the frames matched against (default ``[-1]``; ``[1, -1]``
            is ManyDepth's --use_future_frame).
        true_poses: {offset: [B, 4, 4]} true T target -> source of each
            offset (the synthetic data's, metres): the cost volume matches
            with them in the networks' unit (:func:`truth_in_network_unit`)
            instead of the pose net's (``--matching_poses truth``).

    Returns:
        {"depth": [B, 1, H, W], "disp": the network's sigmoid disparity
        ("disp", 0), [B, 1, H, W] (None in mode lowest_cost)} and, in
        multi-frame modes, the cost volume's
        "lowest_cost" and "confidence" [B, 1, H/4, W/4] and "poses" [B, S, 4, 4].
    """
    flags = mode_flags(mode)
    size = target.shape[-2:]
    if "teacher" in flags:
        if nets.teacher is None:
            raise ValueError("predict_depth: mode 'teacher' needs a teacher, this run has none")
        disp = nets.teacher(target)[("disp", 0)]
        depth = disparity_to_depth(disp, size, nets.min_depth, nets.max_depth)
        return {"depth": depth, "disp": disp}
    if nets.depth is None or nets.pose is None:
        raise ValueError(
            f"predict_depth: mode {str(mode)!r} needs a multi-frame network and a pose net"
        )
    offsets = list(offsets or [-1])
    chain = matching_chain(offsets)
    if "static_camera" in flags:  # the poses too are predicted between copies of the target
        frames = {0: target, **{f: target for f in chain}}
    else:
        frames = {0: target, **(previous or {})}
        missing = [f for f in chain if f not in frames]
        if missing:
            raise ValueError(f"predict_depth: argument 'previous' lacks frames {missing}")
    poses = matching_poses(nets.pose, frames, offsets)
    if true_poses is not None and "static_camera" not in flags:
        truth = torch.stack([true_poses[f].to(poses) for f in offsets], dim=1)
        poses = truth_in_network_unit(truth, poses)
    lookups = torch.stack([frames[f] for f in offsets], dim=1)
    if "zero_cost_volume" in flags:
        poses = torch.zeros_like(poses)
    K3 = K[..., :3, :3]
    outputs = nets.depth(target, lookups, K3, poses, nets.min_depth_bin, nets.max_depth_bin)
    disp = outputs[("disp", 0)]
    depth = disparity_to_depth(disp, size, nets.min_depth, nets.max_depth)
    if "lowest_cost" in flags:
        depth = F.interpolate(outputs["lowest_cost"], size=tuple(size), mode="nearest")
        disp = None  # the depth is not the network's
    return {
        "depth": depth,
        "disp": disp,
        "lowest_cost": outputs["lowest_cost"],
        "confidence": outputs["confidence"],
        "poses": poses,
    }


@torch.no_grad()
def batch_depth(nets: Networks, batch: dict, mode: str = "multi_frame", *, device, offsets=(-1,)):
    """:func:`predict_depth` of one batch in the loaders' keys (("color", f, 0),
    ("K", 0); "missing" flags are the caller's to read; ("true_pose", f) where
    the networks were trained with ``--matching_poses truth`` and the loader
    has them), moved to ``device``:
    a single batch (predict's frames), or a second network's depth of the
    batch that an :func:`iter_depth` loop yields."""
    flags = mode_flags(mode, "batch_depth")
    target = batch[("color", 0, 0)].to(device)
    previous = None
    if not flags & {"teacher", "static_camera"}:
        previous = {f: batch[("color", f, 0)].to(device) for f in matching_chain(offsets)}
    K = batch[("K", 0)].to(device)
    true_poses = None
    if (
        nets.options.get("matching_poses") == MatchingPoses.TRUTH
        and ("true_pose", offsets[0]) in batch
    ):
        true_poses = {f: batch[("true_pose", f)].to(device) for f in offsets}
    return predict_depth(
        nets, target, K, previous, mode=mode, offsets=list(offsets), true_poses=true_poses
    )


def iter_depth(
    nets: Networks,
    loader,
    mode: str = "multi_frame",
    *,
    device,
    offsets=(-1,),
    progress: bool = False,
    desc: str | None = None,
):
    """The one inference loop: (batch, :func:`batch_depth` of it) for every
    batch of ``loader`` (a DataLoader or any iterable of batch dicts), in
    order, with a progress bar (``desc``) when ``progress``. The networks'
    train / eval mode is the caller's to set."""
    mode_flags(mode, "iter_depth")  # a bad mode fails here, not at the first batch

    def batches():
        for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress):
            yield batch, batch_depth(nets, batch, mode, device=device, offsets=offsets)

    return batches()


# --- ImageNet initialisation (--weights_init pretrained) ---------------------

WEIGHTS_INIT = WeightsInit.choices()


def initialise_encoders(nets: Networks, weights_init: str, encoder_weights=None) -> dict:
    """ManyDepth's ``--weights_init``: ``"scratch"`` leaves the networks as
    built; ``"pretrained"`` copies ImageNet weights into every encoder of the
    run, in place (call it right after :func:`build_networks`, before the
    networks move to a device and before any weights folder or resume state
    is loaded, so that those win; build_networks never calls it):
    the pose encoder, the multi-frame encoder (conv1 .. layer4, ManyDepth's
    ``ResnetEncoderMatching``) and a ResNet-18 teacher from torchvision's
    resnet18 file, an HRNet-18 teacher from timm's hrnet_w18 file
    (:mod:`mfdgeo.models.pretrained`). Decoders, the reduce convolution and
    the fusion block stay random.

    ``encoder_weights``: None, one path or a list of paths (at most one per
    kind, told apart by their keys); a kind without a path comes from torch's
    hub cache, else a download. A path of a kind no network uses is refused.

    Returns {network name: what it got}, e.g. {"pose": "resnet18 ImageNet
    weights from <file> (102 encoder tensors)"} or "scratch" for each.
    """
    from mfdgeo.models.pretrained import (
        detect_kind,
        imagenet_source,
        imagenet_state,
        init_from_imagenet,
        read_checkpoint,
    )

    if weights_init not in WEIGHTS_INIT:
        raise ValueError(f"--weights_init must be one of {WEIGHTS_INIT}, got {weights_init!r}")
    modules = nets.modules()
    if weights_init == "scratch":
        return {name: "scratch" for name in modules}
    kinds = {name: "resnet18" for name in modules}
    if nets.teacher is not None:
        kinds["teacher"] = nets.teacher.backbone
    paths = encoder_weights
    if paths is None:
        paths = []
    elif isinstance(paths, (str, bytes)) or not isinstance(paths, (list, tuple)):
        paths = [paths]
    given = {}
    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"--encoder_weights: no file {path}")
        state = read_checkpoint(path)
        kind = detect_kind(state)
        if kind is None:
            raise ValueError(
                f"--encoder_weights: {path} is neither torchvision's resnet18 nor timm's "
                f"hrnet_w18 ImageNet checkpoint (no layer4.* or stage2.* keys)"
            )
        if kind in given:
            raise ValueError(f"--encoder_weights: two {kind} files, {given[kind][0]} and {path}")
        if kind not in kinds.values():
            raise ValueError(f"--encoder_weights: {path} is a {kind} file, no network uses one")
        given[kind] = (str(path), state)
    states = {}
    for kind in sorted(set(kinds.values())):
        if kind in given:
            states[kind] = (given[kind][1], given[kind][0])
        else:
            state = imagenet_state(kind)
            states[kind] = (state, imagenet_source(state))
    report = {}
    for name, net in modules.items():
        state, source = states[kinds[name]]
        loaded = init_from_imagenet(net, state, source)
        tensors = f"{len(loaded)} encoder tensors"
        report[name] = f"{kinds[name]} ImageNet weights from {source} ({tensors})"
    return report
