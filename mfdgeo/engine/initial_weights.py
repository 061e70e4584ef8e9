"""A run's initial weights: ``--mono_weights_folder`` (ManyDepth's
load_mono_model: the teacher and the pose net) and ``--load_weights_folder``
with ``--models_to_load`` (ManyDepth's part names), from this project's
weights folders or ManyDepth's own."""

from __future__ import annotations

import sys

import torch

from mfdgeo.engine import checkpoint
from mfdgeo.engine.networks import Networks

# --models_to_load names -> (network, which half: its body or its decoder)
PARTS = {
    "encoder": ("depth", "body"), "depth": ("depth", "decoder"),
    "pose_encoder": ("pose", "body"), "pose": ("pose", "decoder"),
    "mono_encoder": ("teacher", "body"), "mono_depth": ("teacher", "decoder"),
}  # fmt: skip
MONO_MODELS = ("mono_encoder", "mono_depth", "pose_encoder", "pose")  # ManyDepth's load_mono_model


def _part_state(net: torch.nn.Module, half: str) -> dict:
    return {
        k: v for k, v in net.state_dict().items() if k.startswith("decoder.") == (half == "decoder")
    }


def _first_pose_frames(part: dict, expected: dict) -> dict:
    """A pose decoder that predicts more frames than ``expected``'s (ManyDepth's
    predicts two, 12 channels, and its loss reads the first only), cut to the
    first ones: a manydepth run folder warm-starts the 6-channel decoder
    training builds."""
    part = dict(part)
    for key in ("decoder.pose2.weight", "decoder.pose2.bias"):
        if key in part and key in expected:
            have, want = part[key].shape, expected[key].shape
            if have[1:] == want[1:] and have[0] > want[0] and have[0] % 6 == 0:
                part[key] = part[key][: want[0]]
    return part


def copy_parts(source: Networks, target: Networks, models, folder) -> list[str]:
    """Copies the ManyDepth-named parts ``models`` of ``source``'s networks
    into ``target``'s; returns the names copied. A part the folder lacks, or
    that does not fit, raises ValueError naming the folder."""
    copied = []
    for name in models:
        net_name, half = PARTS[name]
        src, dst = getattr(source, net_name), getattr(target, net_name)
        if dst is None:
            continue  # e.g. encoder / depth for the teacher recipe
        if src is None:
            raise ValueError(f"{folder}: has no {name}.pth to load")
        part, expected = _part_state(src, half), _part_state(dst, half)
        if name == "pose":
            part = _first_pose_frames(part, expected)
        wrong = sorted(set(part) ^ set(expected)) + [
            k for k in set(part) & set(expected) if part[k].shape != expected[k].shape
        ]
        if wrong:
            raise ValueError(
                f"{folder}: {name}.pth does not fit this run's network (keys or shapes differ: "
                f"{wrong[:5]}{' ...' if len(wrong) > 5 else ''})"
            )
        dst.load_state_dict({**dst.state_dict(), **part})
        copied.append(name)
    return copied


def load_initial_weights(nets: Networks, config, rank: int) -> bool:
    """Copies the run's initial weights into ``nets`` (and the bins' range of a
    folder with a multi-frame network); returns whether the teacher came
    pre-trained. Rank 0 says what it loaded."""
    pretrained_teacher = False
    if config.mono_weights_folder:
        loaded = checkpoint.load_networks(config.mono_weights_folder)
        copy_parts(loaded, nets, MONO_MODELS, config.mono_weights_folder)
        pretrained_teacher = True
    if config.load_weights_folder:
        folder = config.load_weights_folder
        loaded = checkpoint.load_networks(folder)
        requested = config.models_to_load or parts_held(loaded, nets, config)
        copied = copy_parts(loaded, nets, requested, folder)
        if rank == 0:
            lacking = [name for name in requested if name not in copied]
            note = (
                f"; not {' '.join(lacking)}: --recipe {config.recipe} has no such network"
                if lacking
                else ""
            )
            print(
                f"--load_weights_folder: loaded {' '.join(copied) or 'nothing'} from "
                f"{folder}{note}",
                file=sys.stderr,
            )
        if any(PARTS[name][0] == "teacher" for name in copied):
            pretrained_teacher = True
        if loaded.depth is not None and nets.depth is not None:
            nets.bins.min_depth_bin = loaded.min_depth_bin
            nets.bins.max_depth_bin = loaded.max_depth_bin
    return pretrained_teacher


def parts_held(loaded: Networks, nets: Networks, config) -> list[str]:
    """The default --models_to_load: every part ``loaded`` holds that this
    recipe trains, less the teacher's when --mono_weights_folder gave it."""
    return [
        name
        for name, (net, _) in PARTS.items()
        if getattr(loaded, net) is not None
        and getattr(nets, net) is not None
        and not (net == "teacher" and config.mono_weights_folder)
    ]
