"""Options of ``python -m mfdgeo.cli.train``: ManyDepth's names and defaults where
ManyDepth has the option, this project's additions beside them, and the
recipes (``--recipe``), which are named presets of the options.

Everything that can be checked before training starts is checked
(:mod:`mfdgeo.engine.option_checks`), and a bad option or an inconsistent
set-up ends the program with one line naming the option or the file and exit
code 2 (argparse's convention).
"""

from __future__ import annotations

import argparse
import os

# Light on purpose: only the standard library, the kinds of data, the options'
# enumerations and the recipes' table at module level, so that --help and a bad
# option never import torch (the data and the networks are imported inside the
# functions that need them).
from mfdgeo.data.kinds import TRAIN_KINDS
from mfdgeo.engine import choices as enums
from mfdgeo.engine.option_checks import problems
from mfdgeo.engine.recipes import RECIPES, get_recipe

# Relative to the working directory, as ManyDepth runs from its clone (its
# `kitti_data/`; SPLITS_ROOT is its `splits/`). Never the installed package's folder.
DEFAULT_DATA_PATH = "kitti_data"
MODELS = ("encoder", "depth", "pose_encoder", "pose", "mono_encoder", "mono_depth")

MANYDEPTH_FREEZE_EPOCH = 15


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
    add(
        "--intrinsics_json_path",
        default=None,
        help="--dataset folder: normalised 3x3 intrinsics (JSON) for every sequence "
        "(default: each sequence's intrinsics.json, else <data_path>/intrinsics.json)",
    )
    add(
        "--frame_stride",
        type=int,
        default=1,
        help="--dataset folder: every n-th frame of each sequence (for high frame rates)",
    )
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
        choices=enums.WeightsInit.choices(),
        default=enums.WeightsInit.SCRATCH.value,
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
    add(
        "--teacher",
        choices=enums.Teacher.choices(),
        help="teacher backbone (default: the recipe's)",
    )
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
        choices=enums.Matching.choices(),
        default=None,
        help="cost-volume rules (default: the recipe's)",
    )
    add("--min_depth", type=float, default=0.1, help="the depth range of the disparity")
    add("--max_depth", type=float, default=100.0, help="the depth range of the disparity")
    add("--num_depth_bins", type=int, default=96, help="the cost volume's depth bins")
    add(
        "--depth_binning",
        default=enums.DepthBinning.LINEAR.value,
        choices=enums.DepthBinning.choices(),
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
        default=enums.MatchingPoses.POSE_NET.value,
        choices=enums.MatchingPoses.choices(),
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
        choices=enums.Stage2Augmented.choices(),
        default=enums.Stage2Augmented.PHOTOMETRIC.value,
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
        choices=enums.Precision.choices(),
        default=enums.Precision.FLOAT32.value,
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
        choices=enums.Adam.choices(),
        default=enums.Adam.FUSED.value,
        help="Adam's implementation: one fused kernel (default), foreach, or torch's per-tensor "
        "loop (ManyDepth's); the same update up to float rounding",
    )
    add(
        "--non_finite",
        choices=enums.NonFinite.choices(),
        default=enums.NonFinite.STOP.value,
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
            setattr(opt, name, enums.plain(preset.get(name)))
    opt.teacher = opt.teacher or enums.Teacher.HRNET18.value
    if opt.num_workers is None:
        opt.num_workers = default_num_workers()
    opt.no_fusion = bool(opt.no_fusion)
    opt.matching = opt.matching or enums.Matching.MFDGEO.value
    if opt.freeze_teacher_epoch is None:
        opt.freeze_teacher_epoch = MANYDEPTH_FREEZE_EPOCH
    opt.cost_volume_grad = True if opt.cost_volume_grad is None else opt.cost_volume_grad
    if opt.no_cuda and opt.device is None:
        opt.device = "cpu"  # ManyDepth's --no_cuda
    if opt.device is None:
        from mfdgeo.engine.device import resolve_device

        opt.device = resolve_device(None)
    return opt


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
