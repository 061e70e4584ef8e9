"""Options of ``python -m mfdgeo.cli.train``: ManyDepth's names and defaults where
ManyDepth has the option, this project's additions beside them, and the
recipes (``--recipe``), which are named presets of the options.

Everything that can be checked before training starts is checked here, and a
bad option or an inconsistent set-up ends the program with one line naming
the option or the file and exit code 2 (argparse's convention).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

# Light on purpose: only the standard library, the kinds of data, the options'
# enumerations and the recipes' table at module level, so that --help and a bad
# option never import torch (the data and the networks are imported inside the
# functions that need them).
from mfdgeo.data.kinds import KIND_TABLE, KITTI_KINDS, TRAIN_KINDS
from mfdgeo.engine.choices import (
    Adam,
    DepthBinning,
    Matching,
    MatchingPoses,
    NonFinite,
    Precision,
    Stage2Augmented,
    Teacher,
    WeightsInit,
    plain,
)
from mfdgeo.engine.recipes import RECIPES, get_recipe

# Relative to the working directory, as ManyDepth runs from its clone (its
# `kitti_data/`; SPLITS_ROOT is its `splits/`). Never the installed package's folder.
DEFAULT_DATA_PATH = "kitti_data"
# The encoders' ResNet depths built here (ManyDepth's --num_layers also takes 50).
NUM_LAYERS = (18,)
MODELS = ("encoder", "depth", "pose_encoder", "pose", "mono_encoder", "mono_depth")

MANYDEPTH_FREEZE_EPOCH = 15
SPLIT_FILES = ("train_files.txt", "val_files.txt")
# Every float option's bounds, (lower bound, whether the bound itself is
# allowed); each must also be finite. (--min_depth < --max_depth besides.)
FLOAT_BOUNDS = {
    "min_depth": (0.0, False),
    "max_depth": (0.0, False),
    "max_depth_bin_scale": (1.0, True),
    "disparity_smoothness": (0.0, True),
    "learning_rate": (0.0, False),
}


class OneLineParser(argparse.ArgumentParser):
    """Errors are one line, ``prog: error: message``, and exit code 2: the
    usage block of this many options would bury the message."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")

    def parse_checked(self, argv, problems):
        """Parses ``argv``; the first of ``problems(args)`` (lines naming an
        option or a file) ends the program with code 2."""
        args = self.parse_args(argv)
        found = problems(args)
        if found:
            self.error(found[0])
        return args


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in its help, ``(default: ...)``, except where
    the help already says it and for switches (off unless given)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (
            "default" in text.lower()
            or action.nargs == 0
            or action.required
            or action.default is argparse.SUPPRESS
        ):
            return text
        if action.default is None:
            return text + " (default: none)" if text else "(default: none)"
        return (text + " " if text else "") + "(default: %(default)s)"


def _data_options(data) -> None:
    """Adds the data's options to the group ``data``."""
    add = data.add_argument
    add("--data_path", default=DEFAULT_DATA_PATH, help="the training data")
    add(
        "--split",
        default="eigen_zhou",
        help="split files: <data_path>/splits/<split>/ or the repository's splits/<split>/",
    )
    add("--dataset", default="kitti", choices=TRAIN_KINDS, help="the data's layout")
    add("--png", action="store_true", help="the images are .png (else .jpg)")
    add("--height", type=int, default=192, help="input image height (a multiple of 32)")
    add("--width", type=int, default=640, help="input image width (a multiple of 32)")
    add(
        "--frame_ids",
        type=int,
        nargs="+",
        default=[0, -1, 1],
        help="the target and the neighbours of the photometric loss (the cost volume's "
        "frames -1 .. -num_matching_frames are loaded besides)",
    )


def _network_options(networks) -> None:
    """Adds the networks' and the cost volume's options to the group ``networks``."""
    add = networks.add_argument
    add(
        "--num_layers",
        type=int,
        default=18,
        help="ResNet depth of the encoders (ManyDepth's option; only 18 is built here)",
    )
    add(
        "--weights_init",
        choices=WeightsInit.choices(),
        default=WeightsInit.SCRATCH.value,
        help="the encoders from ImageNet weights or from scratch (default: scratch; "
        "ManyDepth's default is pretrained, which downloads the weights: nothing can be "
        "downloaded on this project's machines, so pretrained reads --encoder_weights or "
        "torch's hub cache)",
    )
    add(
        "--encoder_weights",
        nargs="+",
        default=None,
        help="the ImageNet weights files (.pth) for --weights_init pretrained, as "
        "torchvision (resnet18) and timm (hrnet_w18, the HRNet-18 teacher) download them, at "
        "most one of each (default: none: torch's hub cache)",
    )
    add("--teacher", choices=Teacher.choices(), help="teacher backbone (default: the recipe's)")
    fusion = networks.add_mutually_exclusive_group()
    fusion.add_argument(
        "--no_fusion",
        dest="no_fusion",
        action="store_true",
        default=None,
        help="match F_2 instead of the fused F_ms (ManyDepth's network)",
    )
    fusion.add_argument(
        "--fusion",
        dest="no_fusion",
        action="store_false",
        help="match the fused F_ms (the default but for --recipe manydepth)",
    )
    grad = networks.add_mutually_exclusive_group()
    grad.add_argument(
        "--cost_volume_grad",
        dest="cost_volume_grad",
        action="store_true",
        default=None,
        help="gradients through the cost volume (the default but for the recipes without)",
    )
    grad.add_argument(
        "--no_cost_volume_grad",
        dest="cost_volume_grad",
        action="store_false",
        help="no gradients through the cost volume",
    )
    add(
        "--matching",
        choices=Matching.choices(),
        default=None,
        help="cost-volume rules (default: the recipe's)",
    )
    add("--min_depth", type=float, default=0.1, help="the depth range of the disparity")
    add("--max_depth", type=float, default=100.0, help="the depth range of the disparity")
    add("--num_depth_bins", type=int, default=96, help="the cost volume's depth bins")
    add(
        "--depth_binning",
        default=DepthBinning.LINEAR.value,
        choices=DepthBinning.choices(),
        help="cost-volume bins uniform in depth (the paper's Eq. 6) or in inverse depth",
    )
    add(
        "--max_depth_bin_scale",
        type=float,
        default=1.0,
        help="the farthest bin at this many times the adaptive range's maximum (>= 1; "
        "ManyDepth: 1)",
    )
    add("--num_matching_frames", type=int, default=1, help="earlier frames in the volume")
    add(
        "--matching_poses",
        default=MatchingPoses.POSE_NET.value,
        choices=MatchingPoses.choices(),
        help="the cost volume's poses: the pose net's (ManyDepth) or, on synthetic data only, "
        "the true ones from each drive's poses.txt in the pose net's unit (an oracle; "
        "validation matches with them too)",
    )
    add(
        "--use_future_frame",
        action="store_true",
        help="the cost volume also matches the next frame (+1), with a pose composed the "
        "same way (ManyDepth's flag)",
    )


def _method_options(method) -> None:
    """Adds the recipe's and the loss's options to the group ``method``."""
    add = method.add_argument
    add(
        "--recipe",
        default="teacher",
        choices=sorted(RECIPES),
        help="what to train: " + "; ".join(f"{r.name}: {r.help}" for r in RECIPES.values()),
    )
    add("--scales", type=int, nargs="+", default=[0, 1, 2, 3], help="scales of the loss")
    add("--disparity_smoothness", type=float, default=1e-3, help="weight of the smoothness term")
    add(
        "--no_ssim",
        action="store_true",
        help="the photometric error without SSIM: the L1 difference alone (ManyDepth's flag)",
    )
    add(
        "--no_matching_augmentation",
        action="store_true",
        help="no static-camera or zero-cost-volume augmentation",
    )
    add("--disable_automasking", action="store_true", help="no automask (ManyDepth's flag)")
    add(
        "--inconsistency_masks",
        default=None,
        help="stage 3's masks M_i (mfdgeo.cli.make_masks --out), for --recipe final "
        "(default: none)",
    )
    add(
        "--no_inconsistency_mask",
        action="store_true",
        help="final recipe without M_i (the ablation's baseline)",
    )
    add(
        "--no_robust_mask",
        action="store_true",
        help="final recipe without M_r: distil augmented samples outside M_i",
    )
    add(
        "--multi_frame_automask",
        action="store_true",
        help="also automask the multi-frame network's photometric loss (this project's earlier "
        "behaviour; ManyDepth's trainer does not, and neither does the default)",
    )
    add(
        "--stage2_augmented",
        choices=Stage2Augmented.choices(),
        default=Stage2Augmented.PHOTOMETRIC.value,
        help="--recipe inconsistent: augmented samples get the plain photometric loss (the "
        "paper's stage 2, no regularisation; the default) or are distilled from the teacher on "
        "every pixel (ManyDepth's choice)",
    )


def _schedule_options(schedule) -> None:
    """Adds the schedule's options to the group ``schedule``."""
    add = schedule.add_argument
    add("--batch_size", type=int, default=12, help="samples per step")
    add("--learning_rate", type=float, default=1e-4, help="Adam's learning rate")
    add("--num_epochs", type=int, default=20, help="epochs to train")
    add("--scheduler_step_size", type=int, default=15, help="epochs before lr x 0.1")
    add(
        "--freeze_teacher_epoch",
        type=int,
        default=None,
        help="freeze teacher and pose net at this epoch (-1: never; default: 15, ManyDepth's, "
        "or the recipe's)",
    )
    add("--freeze_teacher_step", type=int, default=-1, help="or at this step (-1: never)")
    add(
        "--unfreeze_teacher_epoch",
        type=int,
        default=None,
        help="unfreeze teacher and pose net (and the depth range) at this epoch (default: never)",
    )
    add("--max_steps", type=int, default=None, help="stop after this many steps")
    add("--pytorch_random_seed", type=int, default=None, help="the run's seed")


def _checkpoint_options(checkpoints) -> None:
    """Adds the options of the initial weights, the checkpoints, validation and
    the logs to the group ``checkpoints``."""
    add = checkpoints.add_argument
    add("--load_weights_folder", default=None, help="start from these weights")
    add(
        "--models_to_load",
        nargs="+",
        default=None,
        choices=MODELS,
        help="the networks read from --load_weights_folder (default: every one the folder holds "
        "that the recipe trains, the teacher's from --mono_weights_folder when given; "
        "ManyDepth's: encoder depth pose_encoder pose)",
    )
    add("--mono_weights_folder", default=None, help="a trained single-frame teacher")
    add("--log_dir", default=os.path.join(os.path.expanduser("~"), "tmp"), help="runs go here")
    add("--model_name", default="mdp", help="the run's folder under --log_dir")
    add("--log_frequency", type=int, default=250, help="steps between log lines")
    add("--save_frequency", type=int, default=1, help="epochs between checkpoints")
    add(
        "--checkpoint_steps",
        type=int,
        default=None,
        help="also write weights_step_{N}/ and the resume file every N steps",
    )
    add(
        "--keep_step_checkpoints",
        type=int,
        default=None,
        help="keep only the newest K weights_step_{N}/ folders (default: all)",
    )
    add(
        "--save_optimizer",
        action="store_true",
        help="also write adam.pth into each weights folder, as ManyDepth does (twice the "
        "networks' size; the resume file always holds the optimiser)",
    )
    add(
        "--num_val_images",
        type=int,
        default=200,
        help="val images scored each epoch (0: no validation)",
    )
    add("--val_steps", type=int, default=None, help="also validate every N steps (learning curves)")
    add("--resume", action="store_true", help="continue the run from its resume file")
    add(
        "--overwrite",
        action="store_true",
        help="start afresh in a run folder that holds weights or a resume file, removing them "
        "(without it, or --resume, such a folder is refused)",
    )


def _system_options(system) -> None:
    """Adds the system's and the speed's options to the group ``system``."""
    add = system.add_argument
    add(
        "--num_workers",
        type=int,
        default=None,
        help="loader processes (default: ManyDepth's 12, but at most the cores less 2, so "
        "that workers and the step's threads do not compete for the cores)",
    )
    add("--device", choices=["cpu", "cuda"], default=None, help="default: cuda when available")
    add("--no_cuda", action="store_true", help="train on the CPU: --device cpu (ManyDepth's flag)")
    add("--threads", type=int, default=None, help="torch threads of the main process")
    add("--sync_bn", action="store_true", help="synchronised BatchNorm across ranks (CUDA)")
    # Speed (benchmarks/train_step.py measured each; docs/performance.md).
    add(
        "--precision",
        choices=Precision.choices(),
        default=Precision.FLOAT32.value,
        help="bfloat16: the networks' convolutions under autocast (heads, poses, cost volume "
        "and losses stay float32); fast on CPUs with AMX / AVX-512 BF16 and on GPUs",
    )
    add(
        "--channels_last",
        action="store_true",
        help="networks in channels-last memory order (pays off with --precision bfloat16)",
    )
    add(
        "--adam",
        choices=Adam.choices(),
        default=Adam.FUSED.value,
        help="Adam's implementation: one fused kernel (default), foreach, or torch's per-tensor "
        "loop (ManyDepth's); the same update up to float rounding",
    )
    add(
        "--non_finite",
        choices=NonFinite.choices(),
        default=NonFinite.STOP.value,
        help="a non-finite loss or update: stop with one line naming the step and the first "
        "non-finite tensor, the last good checkpoint kept (default), or skip the step (its "
        "update undone) and go on, the skips counted in the log",
    )
    add(
        "--no_image_check",
        action="store_true",
        help="do not check before training that every image of the train split exists and is "
        "not empty (one stat a file; a missing one is otherwise found mid-epoch)",
    )
    add(
        "--debug",
        action="store_true",
        help="an error ends the run with its traceback instead of one line (the traceback "
        "is always written to <log_dir>/<model_name>/error.log)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="python -m mfdgeo.cli.train",
        description="Train a stage of the paper's method (or ManyDepth's recipe). ManyDepth's "
        "option names and defaults where ManyDepth has the option.",
        formatter_class=HelpFormatter,
    )
    data = p.add_argument_group("data")
    networks = p.add_argument_group("networks and the cost volume")
    method = p.add_argument_group("method (the recipe and the loss)")
    schedule = p.add_argument_group("schedule")
    checkpoints = p.add_argument_group("initial weights, checkpoints, validation and logs")
    system = p.add_argument_group("system and speed")
    _data_options(data)
    _network_options(networks)
    _method_options(method)
    _schedule_options(schedule)
    _checkpoint_options(checkpoints)
    _system_options(system)
    return p


def default_num_workers(cores: int | None = None) -> int:
    """ManyDepth's 12 loader processes where the machine has 14 cores or more,
    else the cores less 2 (0 on 2 cores). Measured on 2 cores (the final
    recipe at 192 x 64, B = 4, bfloat16, 2 threads): 4.9 samples/s with the
    loading in the main process, 3.9 with 1 or 2 workers, 4.5 with 12."""
    if cores is None:
        cores = os.cpu_count() or 1
    return max(0, min(12, cores - 2))


def apply_recipe(opt: argparse.Namespace) -> argparse.Namespace:
    """Options left unset (None) take their recipe's value, then the
    project's defaults; the device defaults to CUDA when there is one."""
    preset = get_recipe(opt.recipe).defaults
    for name in ("teacher", "no_fusion", "cost_volume_grad", "matching", "freeze_teacher_epoch"):
        if getattr(opt, name) is None:
            setattr(opt, name, plain(preset.get(name)))
    opt.teacher = opt.teacher or Teacher.HRNET18.value
    if opt.num_workers is None:
        opt.num_workers = default_num_workers()
    opt.no_fusion = bool(opt.no_fusion)
    opt.matching = opt.matching or Matching.MFDGEO.value
    if opt.freeze_teacher_epoch is None:
        opt.freeze_teacher_epoch = MANYDEPTH_FREEZE_EPOCH
    opt.cost_volume_grad = True if opt.cost_volume_grad is None else opt.cost_volume_grad
    if opt.no_cuda and opt.device is None:
        opt.device = "cpu"  # ManyDepth's --no_cuda
    if opt.device is None:
        from mfdgeo.engine.networks import resolve_device

        opt.device = resolve_device(None)
    return opt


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
    if opt.encoder_weights is not None and opt.weights_init != WeightsInit.PRETRAINED:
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
    if opt.matching_poses == MatchingPoses.TRUTH and not (kind and kind.has_true_poses):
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
    from mfdgeo.engine.networks import resolve_device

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
    if Path(opt.data_path).is_dir():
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


def parse_options(argv=None) -> argparse.Namespace:
    """Parses, applies the recipe and checks; a problem exits with code 2
    and one line naming the first problem's option or file."""
    parser = build_parser()
    opt = apply_recipe(parser.parse_args(argv))
    found = problems(opt)
    if found:
        parser.error(found[0])
    return opt


def to_argv(values: dict) -> list[str]:
    """The command line that :func:`parse_options` turns into ``values``
    (option name -> value; None leaves the option at its default, as do
    absent names). ValueError naming an unknown option."""
    actions = {}
    for action in build_parser()._actions:
        actions.setdefault(action.dest, []).append(action)
    argv = []
    for name, value in values.items():
        if name not in actions:
            raise ValueError(f"to_argv: unknown option {name!r}")
        if value is None:
            continue
        flags = {type(a).__name__: a.option_strings[0] for a in actions[name]}
        if "_StoreTrueAction" in flags or "_StoreFalseAction" in flags:
            if value and "_StoreTrueAction" in flags:
                argv.append(flags["_StoreTrueAction"])
            elif not value and "_StoreFalseAction" in flags:
                argv.append(flags["_StoreFalseAction"])
            elif value and "_StoreTrueAction" not in flags:
                raise ValueError(f"to_argv: option {name!r} cannot be switched on")
            continue
        flag = flags["_StoreAction"]
        if isinstance(value, (list, tuple)):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    return argv
