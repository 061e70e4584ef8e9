"""ManyDepth's weight folders: load them into this project's networks, and
write this project's ManyDepth-structured networks back in that layout.

A folder as ManyDepth's trainer writes it (``models/weights_{epoch}/``):

- ``encoder.pth``: the matching ResNet-18 (``layer0`` .. ``layer4``,
  ``reduce_conv``, the unused ``prematching_conv`` and the back-projection
  grids of its ``backprojector``) plus ``height``, ``width``,
  ``min_depth_bin`` and ``max_depth_bin``;
- ``depth.pth``: Monodepth2's depth decoder (``decoder.0`` .. ``decoder.13``);
- ``pose_encoder.pth`` and ``pose.pth``: the pose ResNet-18 on two stacked
  frames (with torchvision's unused ``fc``) and its decoder (``net.0`` ..
  ``net.3``, predicting two frames of which ManyDepth uses the first);
- optionally ``mono_encoder.pth`` and ``mono_depth.pth``: the single-frame
  ResNet-18 teacher.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mfdgeo.io import load_tensors, save_atomic

from .multiframe import MultiFrameDepthNet
from .pose import PoseNet
from .teacher import SingleFrameDepthNet

METADATA = ("height", "width", "min_depth_bin", "max_depth_bin")
MANYDEPTH_SCALES = (0, 1, 2, 3)
MANYDEPTH_POSE_FRAMES = 2
FC_SHAPES = {"encoder.fc.weight": (1000, 512), "encoder.fc.bias": (1000,)}


def _decoder_rules(scales=MANYDEPTH_SCALES) -> list[tuple[str, str]]:
    """(our prefix, ManyDepth's prefix) of Monodepth2's decoder: its ModuleList
    holds (upconv i 0, upconv i 1) for i = 4 .. 0, then one dispconv per scale."""
    rules = []
    for step in range(5):
        rules.append((f"decoder.upconv0.{step}.", f"decoder.{2 * step}."))
        rules.append((f"decoder.upconv1.{step}.", f"decoder.{2 * step + 1}."))
    for j, s in enumerate(scales):
        rules.append((f"decoder.dispconv.{s}.", f"decoder.{10 + j}."))
    return rules


# Per network: file -> ((our prefix, ManyDepth's prefix) rules, ManyDepth
# prefixes that are ignored by design because no computation reads them).
DEPTH_FILES = {
    "encoder": (
        [
            ("encoder.conv1.", "layer0.0."),
            ("encoder.bn1.", "layer0.1."),
            ("encoder.layer1.", "layer1.1."),  # layer1 = Sequential(maxpool, layer1)
            ("encoder.layer2.", "layer2."),
            ("encoder.layer3.", "layer3."),
            ("encoder.layer4.", "layer4."),
            ("reduce.", "reduce_conv."),
        ],
        ("prematching_conv.", "backprojector."),
    ),
    "depth": (_decoder_rules(), ()),
}
TEACHER_FILES = {
    "mono_encoder": ([("encoder.", "encoder.")], ("encoder.fc.",)),
    "mono_depth": (_decoder_rules(), ()),
}
POSE_FILES = {
    "pose_encoder": ([("encoder.", "encoder.")], ("encoder.fc.",)),
    "pose": (
        [
            ("decoder.squeeze.", "net.0."),
            ("decoder.pose0.", "net.1."),
            ("decoder.pose1.", "net.2."),
            ("decoder.pose2.", "net.3."),
        ],
        (),
    ),
}


def _read(path: Path) -> dict:
    state = load_tensors(
        path,
        "a state dict of a ManyDepth network",
        "copy it again from the weights folder ManyDepth wrote, or retrain",
    )
    if not isinstance(state, dict):
        raise ValueError(f"load_manydepth: '{path}' must hold a state dict, got {type(state)}")
    return state


def _convert(folder: Path, files: dict, states: dict, module: torch.nn.Module) -> dict:
    """ManyDepth's entries of ``files`` -> a state dict of ``module``; a
    ValueError lists every missing, unexpected and mis-shaped key."""
    expected = module.state_dict()
    ours, unexpected, shapes = {}, [], []
    origin = {}  # our key -> "file: ManyDepth key", for messages
    for file, (rules, ignored) in files.items():
        for key, value in states[file].items():
            if key in METADATA and file == "encoder":
                continue
            if key.startswith(ignored):
                continue
            for our_prefix, their_prefix in rules:
                if key.startswith(their_prefix):
                    name = our_prefix + key[len(their_prefix) :]
                    break
            else:
                unexpected.append(f"{file}.pth: {key}")
                continue
            if name not in expected:
                unexpected.append(f"{file}.pth: {key}")
                continue
            if tuple(value.shape) != tuple(expected[name].shape):
                shapes.append(
                    f"{file}.pth: {key} must have shape {list(expected[name].shape)}, "
                    f"got {list(value.shape)}"
                )
                continue
            ours[name] = value
            origin[name] = f"{file}.pth: {key}"
    missing = []
    for name in expected:
        if name not in ours:
            missing.append(f"{_their_name(files, name)} (for {name})")
    problems = []
    if missing:
        problems.append("missing keys: " + ", ".join(missing))
    if unexpected:
        problems.append("unexpected keys: " + ", ".join(unexpected))
    if shapes:
        problems.append("wrong shapes: " + "; ".join(shapes))
    if problems:
        raise ValueError(f"load_manydepth: '{folder}' does not fit: " + ". ".join(problems))
    return ours


def _their_name(files: dict, name: str) -> str:
    """``file.pth: ManyDepth key`` of one of our state-dict keys."""
    for file, (rules, _) in files.items():
        for our_prefix, their_prefix in rules:
            if name.startswith(our_prefix):
                return f"{file}.pth: {their_prefix}{name[len(our_prefix) :]}"
    raise KeyError(name)


def load_manydepth(folder, *, compat: bool = True) -> dict:
    """Reads a ManyDepth weights folder (all files with ``weights_only=True``).

    Args:
        folder: the folder holding ``encoder.pth``, ``depth.pth``,
            ``pose_encoder.pth``, ``pose.pth`` and optionally
            ``mono_encoder.pth`` and ``mono_depth.pth``.
        compat: build the multi-frame network with ManyDepth's matching rules
            and without cost-volume gradients, so that it gives ManyDepth's
            outputs; ``False`` uses this project's documented rules (the
            behind-camera test, among others) with the same weights.

    Returns:
        ``{"depth": MultiFrameDepthNet(fusion=False), "pose": PoseNet,
        "teacher": SingleFrameDepthNet("resnet18") or None, "min_depth_bin",
        "max_depth_bin", "height", "width"}``, the networks in eval mode. The
        cost volume's depth range is the folder's ``min_depth_bin`` /
        ``max_depth_bin``: pass them to the depth network's forward.

    Raises:
        FileNotFoundError: a required file is missing (a missing teacher is
            not an error: ``teacher`` is None).
        ValueError: a file cannot be read, or its keys do not fit: the
            message lists every missing, unexpected and mis-shaped key.
            ManyDepth's ``prematching_conv`` (defined, never called), its
            back-projection grids and torchvision's ``fc`` are ignored by design.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"load_manydepth: '{folder}' is not a folder")
    states = {}
    for file in (*DEPTH_FILES, *POSE_FILES, *TEACHER_FILES):
        path = folder / f"{file}.pth"
        if path.is_file():
            states[file] = _read(path)
        elif file not in TEACHER_FILES:
            raise FileNotFoundError(f"load_manydepth: '{path}' is missing")
    encoder = states["encoder"]
    absent = [key for key in METADATA if key not in encoder]
    if absent:
        raise ValueError(f"load_manydepth: '{folder / 'encoder.pth'}' lacks {absent}")
    reduce = encoder.get("reduce_conv.0.weight")
    if reduce is None or reduce.dim() != 4 or reduce.shape[1] <= 64:
        got = None if reduce is None else list(reduce.shape)
        raise ValueError(
            f"load_manydepth: 'encoder.pth: reduce_conv.0.weight' must have shape "
            f"[64, 64 + D, 3, 3], got {got}"
        )
    depth = MultiFrameDepthNet(
        num_depth_bins=int(reduce.shape[1]) - 64,
        fusion=False,
        cost_volume_grad=not compat,
        matching="manydepth" if compat else "mfdgeo",
    )
    depth.load_state_dict(_convert(folder, DEPTH_FILES, states, depth))
    pose_frames = states["pose"].get("net.3.weight")
    pose = PoseNet(
        num_frames_to_predict_for=MANYDEPTH_POSE_FRAMES
        if pose_frames is None
        else max(1, pose_frames.shape[0] // 6)
    )
    pose.load_state_dict(_convert(folder, POSE_FILES, states, pose))
    teacher = None
    present = [file for file in TEACHER_FILES if file in states]
    if len(present) == 1:
        raise FileNotFoundError(
            f"load_manydepth: '{folder}' has {present[0]}.pth but not its partner "
            f"({' and '.join(f'{f}.pth' for f in TEACHER_FILES)} go together)"
        )
    if present:
        teacher = SingleFrameDepthNet("resnet18")
        teacher.load_state_dict(_convert(folder, TEACHER_FILES, states, teacher))
        teacher.eval()
    return {
        "depth": depth.eval(),
        "pose": pose.eval(),
        "teacher": teacher,
        "min_depth_bin": float(encoder["min_depth_bin"]),
        "max_depth_bin": float(encoder["max_depth_bin"]),
        "height": int(encoder["height"]),
        "width": int(encoder["width"]),
    }


def _to_manydepth(files: dict, module: torch.nn.Module) -> dict:
    """Our state dict -> {file: ManyDepth-named state dict}."""
    out = {file: {} for file in files}
    for name, value in module.state_dict().items():
        for file, (rules, _) in files.items():
            match = next((r for r in rules if name.startswith(r[0])), None)
            if match is not None:
                out[file][match[1] + name[len(match[0]) :]] = value.detach().clone()
                break
        else:
            raise ValueError(
                f"save_manydepth: {type(module).__name__} has '{name}', which ManyDepth's "
                "networks do not have"
            )
    return out


def _backprojection_grids(num_bins: int, height: int, width: int) -> dict:
    """ManyDepth's BackprojectDepth parameters at the matching resolution
    (1/4): its pixel grid, which ManyDepth's own code reads back."""
    h, w = height // 4, width // 4
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    ones = torch.ones(num_bins, 1, h * w)
    pixels = torch.stack([u.reshape(-1), v.reshape(-1)])[None].repeat(num_bins, 1, 1)
    return {
        "backprojector.id_coords": torch.stack([u, v]),
        "backprojector.ones": ones,
        "backprojector.pix_coords": torch.cat([pixels, ones], 1),
    }


def save_manydepth(
    folder,
    depth: MultiFrameDepthNet,
    pose: PoseNet,
    teacher: SingleFrameDepthNet | None = None,
    *,
    height: int,
    width: int,
    min_depth_bin: float,
    max_depth_bin: float,
) -> None:
    """Writes ``depth``, ``pose`` and optionally a ResNet-18 ``teacher`` as a
    ManyDepth weights folder, so that ManyDepth's own evaluation and
    ``test_simple`` read it; :func:`load_manydepth` reads it back exactly.

    The depth network must be ManyDepth's structure (``fusion=False``, the
    four scales), the teacher a ``"resnet18"`` one. ManyDepth also expects the
    keys that it ignores: ``prematching_conv`` and ``fc`` are written as
    zeros, the back-projection grids with their true values, and a one-frame
    pose decoder is padded to ManyDepth's two frames with zeros.
    """
    if depth.fusion is not None:
        raise ValueError("save_manydepth: argument 'depth' must have fusion=False (ManyDepth's)")
    if tuple(depth.decoder.scales) != MANYDEPTH_SCALES:
        raise ValueError(
            f"save_manydepth: argument 'depth' must predict scales {MANYDEPTH_SCALES}, "
            f"got {depth.decoder.scales}"
        )
    if teacher is not None and (
        teacher.backbone != "resnet18" or tuple(teacher.decoder.scales) != MANYDEPTH_SCALES
    ):
        raise ValueError(
            "save_manydepth: argument 'teacher' must be SingleFrameDepthNet('resnet18') with "
            f"scales {MANYDEPTH_SCALES}"
        )
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = _to_manydepth(DEPTH_FILES, depth)
    files["encoder"].update(
        {
            "prematching_conv.0.weight": torch.zeros(16, 64, 1, 1),
            "prematching_conv.0.bias": torch.zeros(16),
            **_backprojection_grids(depth.num_depth_bins, height, width),
            "height": int(height),
            "width": int(width),
            "min_depth_bin": float(min_depth_bin),
            "max_depth_bin": float(max_depth_bin),
        }
    )
    files.update(_to_manydepth(POSE_FILES, pose))
    for key in ("net.3.weight", "net.3.bias"):
        value = files["pose"][key]
        frames = value.shape[0] // 6
        if frames < MANYDEPTH_POSE_FRAMES:
            padding = value.new_zeros((6 * (MANYDEPTH_POSE_FRAMES - frames), *value.shape[1:]))
            files["pose"][key] = torch.cat([value, padding])
    fc = {key: torch.zeros(shape) for key, shape in FC_SHAPES.items()}
    files["pose_encoder"].update(fc)
    if teacher is not None:
        files.update(_to_manydepth(TEACHER_FILES, teacher))
        files["mono_encoder"].update(fc)
    for file, state in files.items():
        save_atomic(state, folder / f"{file}.pth")
