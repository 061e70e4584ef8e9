"""The checks of ``python -m mfdgeo.cli.train``'s options that can run before
anything loads (:func:`problems`): each problem is a line naming the option
or the file, in a fixed order; the first is the one a command line reports
(:func:`mfdgeo.engine.options.parse_options`) and the one
:meth:`TrainConfig.for_recipe <mfdgeo.engine.config.TrainConfig.for_recipe>`
raises.

Light on purpose, as the options: the data and the networks are imported
inside the checks that need them.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from mfdgeo.data.kinds import KIND_TABLE, KITTI_KINDS, TRAIN_FILES, VAL_FILES, DatasetKind
from mfdgeo.engine import choices as enums
from mfdgeo.engine.recipes import get_recipe

# The encoders' ResNet depths built here (ManyDepth's --num_layers also takes 50).
NUM_LAYERS = (18,)
SPLIT_FILES = (TRAIN_FILES, VAL_FILES)
# Every float option's bounds, (lower bound, whether the bound itself is
# allowed); each must also be finite. (--min_depth < --max_depth besides.)
FLOAT_BOUNDS = {
    "min_depth": (0.0, False),
    "max_depth": (0.0, False),
    "max_depth_bin_scale": (1.0, True),
    "disparity_smoothness": (0.0, True),
    "learning_rate": (0.0, False),
}


def split_folder(opt: argparse.Namespace) -> Path | None:
    """Where the split files are (:func:`mfdgeo.data.loading.find_split_folder`)."""
    from mfdgeo.data.loading import find_split_folder

    return find_split_folder(opt.data_path, opt.split)


def _gigabytes(size: int) -> str:
    return f"{size / 1e9:.1f}" if size < 1e10 else f"{size / 1e9:.0f}"


def memory_bytes() -> int:
    """The machine's physical memory."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def memory_problems(opt: argparse.Namespace, available: int | None = None) -> list[str]:
    """Sizes whose tensors cannot fit in memory, found before anything is
    built (an allocator's message mid-start-up names no option). Lower
    bounds, so a refusal is never wrong: the first convolution's output of
    one encoder (64 float32 channels at half size: 64 bytes a pixel) and,
    for a multi-frame recipe, the cost volume (a float32 per bin and cell at
    a quarter of the size)."""
    available = memory_bytes() if available is None else available
    found, batch = [], opt.batch_size
    activations = batch * 64 * opt.height * opt.width
    if activations > available:
        found.append(
            f"--height {opt.height} --width {opt.width}: the first layer's activations alone "
            f"need about {_gigabytes(activations)} GB (--batch_size {batch} x 64 channels x "
            f"{opt.height // 2} x {opt.width // 2} x 4 bytes); this machine has "
            f"{_gigabytes(available)} GB"
        )
    cells = (opt.height // 4) * (opt.width // 4)
    volume = batch * opt.num_depth_bins * cells * 4
    if get_recipe(opt.recipe).multi_frame and volume > available:
        found.append(
            f"--num_depth_bins {opt.num_depth_bins}: the cost volume alone needs about "
            f"{_gigabytes(volume)} GB (--batch_size {batch} x {opt.num_depth_bins} bins x "
            f"{opt.height // 4} x {opt.width // 4} cells x 4 bytes); this machine has "
            f"{_gigabytes(available)} GB"
        )
    return found


def _kind(opt: argparse.Namespace):
    """The row of ``--dataset`` in the kinds' table (None for an unknown kind)."""
    return KIND_TABLE.get(opt.dataset)


def _network_problems(opt: argparse.Namespace) -> list[str]:
    """The encoders, their initial weights and the device flags."""
    found = []
    if opt.num_layers not in NUM_LAYERS:
        found.append(
            f"--num_layers {opt.num_layers} is not supported: only "
            f"{', '.join(map(str, NUM_LAYERS))} (ResNet-18 encoders; ResNet-50 would need a "
            "bottleneck ResNet, which is not built here)"
        )
    if opt.no_cuda and opt.device == "cuda":
        found.append("--no_cuda (train on the CPU) contradicts --device cuda")
    missing = [path for path in opt.encoder_weights or () if not Path(path).is_file()]
    if missing:
        found.append(f"--encoder_weights: no such file {missing[0]}")
    if opt.encoder_weights is not None and opt.weights_init != enums.WeightsInit.PRETRAINED:
        found.append("--encoder_weights is read only with --weights_init pretrained")
    return found


def _size_problems(opt: argparse.Namespace) -> list[str]:
    """The image size and the counts that must be at least one."""
    found = []
    for name in ("height", "width"):
        if getattr(opt, name) <= 0 or getattr(opt, name) % 32:
            found.append(f"--{name} must be a positive multiple of 32, got {getattr(opt, name)}")
    for name in ("batch_size", "num_epochs", "num_depth_bins", "save_frequency", "log_frequency"):
        if getattr(opt, name) < 1:
            found.append(f"--{name} must be >= 1, got {getattr(opt, name)}")
    return found


def _schedule_problems(opt: argparse.Namespace) -> list[str]:
    """The schedule's and the float options' bounds, and how the run starts
    (--resume or --overwrite)."""
    found = []
    if opt.scheduler_step_size < 1:
        found.append(f"--scheduler_step_size must be >= 1 (epochs), got {opt.scheduler_step_size}")
    for name, (low, allowed) in FLOAT_BOUNDS.items():
        value = getattr(opt, name)
        if not (low <= value if allowed else low < value) or not math.isfinite(value):
            bound = "positive" if (low, allowed) == (0.0, False) else f">= {low:g}"
            found.append(f"--{name} must be {bound} and finite, got {value}")
    if opt.resume and opt.overwrite:
        found.append("--resume continues the run folder's run, --overwrite replaces it: not both")
    for name in ("freeze_teacher_epoch", "freeze_teacher_step"):
        if getattr(opt, name) < -1:
            found.append(f"--{name} must be >= 0, or -1 for never, got {getattr(opt, name)}")
    return found


def _run_folder_problems(opt: argparse.Namespace) -> list[str]:
    """--log_dir and the run folder under it: folders, not files."""
    run_dir = Path(opt.log_dir) / opt.model_name
    for path, name in ((Path(opt.log_dir), "--log_dir"), (run_dir, "--model_name")):
        blocking = next((p for p in (path, *path.parents) if p.exists()), None)
        if blocking is not None and not blocking.is_dir():
            return [f"{name}: {blocking} is a file, not a folder"]
    return []


def _count_problems(opt: argparse.Namespace) -> list[str]:
    """The counts of workers, frames, steps, checkpoints and images."""
    found = []
    for name in ("num_workers", "num_matching_frames"):
        if getattr(opt, name) < 0:
            found.append(f"--{name} must be >= 0, got {getattr(opt, name)}")
    for name in ("max_steps", "checkpoint_steps", "val_steps", "keep_step_checkpoints"):
        if getattr(opt, name) is not None and getattr(opt, name) < 1:
            found.append(f"--{name} must be >= 1, got {getattr(opt, name)}")
    if opt.num_val_images < 0:
        found.append(f"--num_val_images must be >= 0, got {opt.num_val_images}")
    return found


def _data_problems(opt: argparse.Namespace) -> list[str]:
    """What the data's kind has (true poses, triplets) and the system's
    options (--sync_bn's device, --threads)."""
    found, kind = [], _kind(opt)
    if opt.matching_poses == enums.MatchingPoses.TRUTH and not (kind and kind.has_true_poses):
        found.append(
            f"--matching_poses truth needs --dataset synthetic (its drives' poses.txt), got "
            f"--dataset {opt.dataset}"
        )
    if opt.sync_bn and opt.device != "cuda":
        found.append("--sync_bn needs --device cuda (torch's SyncBatchNorm has no CPU kernel)")
    if (
        kind
        and kind.triplets
        and (opt.num_matching_frames > 1 or sorted(opt.frame_ids) != [-1, 0, 1])
    ):
        found.append(
            f"--dataset {opt.dataset} holds triplets: --frame_ids must be 0 -1 1 and "
            f"--num_matching_frames 1, got {opt.frame_ids} and {opt.num_matching_frames}"
        )
    if opt.threads is not None and opt.threads < 1:
        found.append(f"--threads must be >= 1, got {opt.threads}")
    return found


def _loss_problems(opt: argparse.Namespace) -> list[str]:
    """The depth range, the loss's scales and its frames."""
    found = []
    if not 0 < opt.min_depth < opt.max_depth:
        found.append(
            f"--min_depth and --max_depth must satisfy 0 < min < max, got {opt.min_depth} "
            f"and {opt.max_depth}"
        )
    if any(s < 0 or s > 3 for s in opt.scales) or 0 not in opt.scales:
        found.append(f"--scales must include 0 and lie in 0..3, got {opt.scales}")
    if 0 not in opt.frame_ids:
        found.append(f"--frame_ids must include 0 (the target frame), got {opt.frame_ids}")
    elif not [f for f in opt.frame_ids if f != 0]:
        found.append(
            f"--frame_ids {' '.join(map(str, opt.frame_ids))}: --recipe {opt.recipe}'s "
            "photometric loss needs the target 0 and at least one neighbour (ManyDepth's: 0 -1 1)"
        )
    return found


def _recipe_problems(opt: argparse.Namespace) -> list[str]:
    """What the recipe needs: a cost volume's frames, stage 3's masks, a
    teacher's weights, and a schedule that unfreezes after it freezes."""
    found, recipe, kind = [], get_recipe(opt.recipe), _kind(opt)
    if recipe.multi_frame and opt.num_matching_frames < 1:
        found.append(
            f"--recipe {opt.recipe} needs at least one frame in its cost volume: "
            f"--num_matching_frames must be >= 1, got {opt.num_matching_frames}"
        )
    if recipe.reads_masks and kind and not kind.kitti_layout:
        found.append(
            f"--recipe {opt.recipe} reads stage 3's masks for KITTI-layout data "
            f"({', '.join(KITTI_KINDS)}); --dataset {opt.dataset} has no mask loader yet"
        )
    if recipe.reads_masks and not opt.no_inconsistency_mask:
        if opt.inconsistency_masks is None:
            found.append(
                f"--recipe {opt.recipe} needs stage 3's masks: --inconsistency_masks DIR "
                "(or --no_inconsistency_mask)"
            )
        elif not Path(opt.inconsistency_masks).is_dir():
            found.append(f"--inconsistency_masks: no such folder {opt.inconsistency_masks}")
    if recipe.needs_teacher_weights and opt.mono_weights_folder is None:
        found.append(
            f"--recipe {opt.recipe} distils from a frozen stage-1 teacher: "
            "--mono_weights_folder is required"
        )
    if opt.unfreeze_teacher_epoch is not None and opt.unfreeze_teacher_epoch <= max(
        opt.freeze_teacher_epoch, 0
    ):
        found.append(
            f"--unfreeze_teacher_epoch ({opt.unfreeze_teacher_epoch}) must come after "
            f"--freeze_teacher_epoch ({opt.freeze_teacher_epoch})"
        )
    return found


def _device_problems(opt: argparse.Namespace) -> list[str]:
    """--device: CUDA only where torch sees a device."""
    from mfdgeo.engine.device import resolve_device

    try:
        resolve_device(opt.device)
    except ValueError as error:
        return [str(error)]
    return []


def _path_problems(opt: argparse.Namespace) -> list[str]:
    """The data, the weights folders and the split's files exist."""
    found = []
    for name in ("data_path",):
        if not Path(getattr(opt, name)).is_dir():
            found.append(f"--{name}: no such folder {getattr(opt, name)}")
    for name in ("load_weights_folder", "mono_weights_folder"):
        folder = getattr(opt, name)
        if folder is not None and not Path(folder).is_dir():
            found.append(f"--{name}: no such folder {folder}")
    if opt.dataset != DatasetKind.FOLDER and opt.intrinsics_json_path is not None:
        found.append(f"--intrinsics_json_path is for --dataset folder, got --dataset {opt.dataset}")
    if opt.frame_stride < 1 or (opt.dataset != DatasetKind.FOLDER and opt.frame_stride != 1):
        found.append(
            f"--frame_stride must be >= 1, and is for --dataset folder, got {opt.frame_stride} "
            f"with --dataset {opt.dataset}"
        )
    if opt.dataset == DatasetKind.FOLDER and opt.intrinsics_json_path is not None:
        if not Path(opt.intrinsics_json_path).is_file():
            found.append(f"--intrinsics_json_path: no such file {opt.intrinsics_json_path}")
    # A folder's missing split files are written when the run starts (mfdgeo.data.folder).
    if Path(opt.data_path).is_dir() and opt.dataset != DatasetKind.FOLDER:
        from mfdgeo.data.loading import SPLITS_ROOT

        folder = split_folder(opt)
        if folder is None:
            found.append(
                f"--split {opt.split}: no {SPLIT_FILES[0]} in "
                f"{Path(opt.data_path) / 'splits' / opt.split} or "
                f"{SPLITS_ROOT / opt.split}"
            )
        else:
            found += [
                f"--split {opt.split}: missing file {folder / name}"
                for name in SPLIT_FILES[1:]
                if not (folder / name).is_file()
            ]
    return found


# The checks after the memory's, in the order of their lines.
CHECKS = (
    _schedule_problems,
    _run_folder_problems,
    _count_problems,
    _data_problems,
    _loss_problems,
    _recipe_problems,
    _device_problems,
    _path_problems,
)


def problems(opt: argparse.Namespace) -> list[str]:
    """Everything wrong with the options, each a line naming the option or
    file, in a fixed order (the first is the one reported). The memory's
    check runs only when the networks' and the sizes' checks found nothing."""
    found = _network_problems(opt) + _size_problems(opt)
    if not found:
        found += memory_problems(opt)
    for check in CHECKS:
        found += check(opt)
    return found
