"""A training step's inputs without a dataset: the trainer's options for a
recipe at a size, and a batch with the loader's keys on random tensors.
For a ``Trainer(opt, load_data=False)``: benchmarks/train_step.py and the
tests of the step."""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F

from mfdgeo.engine.config import TrainConfig

# ManyDepth's formulation has none of the speed options: torch's per-tensor
# Adam, float32 (with use_backend("reference"): every op in torch).
MANYDEPTH_STYLE = ("--adam", "loop", "--precision", "float32")


def trainer_options(
    recipe: str, width: int, height: int, batch: int, bins: int, extra=()
) -> argparse.Namespace:
    """The trainer's options of ``recipe`` at ``width`` x ``height``, batch
    ``batch`` and ``bins`` depth bins on the CPU, as the command line parses
    them (``extra``: more arguments, a command line's, which win).
    ``final`` runs without its M_i loader (``--no_inconsistency_mask``):
    :func:`synthetic_batch` brings M_i. Unchecked
    (:meth:`TrainConfig.for_recipe` with ``check=False``): there is no data."""
    from mfdgeo.engine.recipes import get_recipe

    options = {
        "width": width,
        "height": height,
        "batch_size": batch,
        "num_depth_bins": bins,
        "device": "cpu",
        "data_path": ".",
        **given_options(extra),
    }
    recipe_name = options.pop("recipe", recipe)
    if get_recipe(recipe).reads_masks:  # random M_i in the batch instead of stage 3's
        options["no_inconsistency_mask"] = True
    config = TrainConfig.for_recipe(recipe_name, check=False, **options)
    return config.as_namespace()


def step_trainer(
    recipe: str,
    width: int,
    height: int,
    batch: int,
    bins: int,
    extra=(),
    *,
    manydepth_style: bool = False,
    threads: int | None = None,
):
    """A ``Trainer(load_data=False)`` of :func:`trainer_options`, seeded.
    ``manydepth_style``: the options of MANYDEPTH_STYLE, and the pose net run
    a second time for the cost volume's poses, as ManyDepth does."""
    from mfdgeo.engine.trainer import Trainer

    torch.manual_seed(0)
    style = MANYDEPTH_STYLE if manydepth_style else ()
    opt = trainer_options(recipe, width, height, batch, bins, [*style, *extra])
    if threads is not None:
        opt.threads = threads
    trainer = Trainer(opt, load_data=False)
    trainer.training_step.reuse_loss_poses = not manydepth_style
    return trainer


def given_options(argv) -> dict:
    """{option: value} of the options the command line ``argv`` names
    (those it leaves out are absent, not at their defaults)."""
    from mfdgeo.engine.options import build_parser

    parser = build_parser()
    for action in parser._actions:
        action.default = argparse.SUPPRESS
    return vars(parser.parse_args(list(argv)))


def synthetic_batch(opt, seed: int = 0) -> dict:
    """The loader's keys with random images, KITTI-like intrinsics, no
    missing neighbour and an M_i covering about a tenth of the pixels."""
    g = torch.Generator().manual_seed(seed)
    B, H, W = opt.batch_size, opt.height, opt.width
    # The frames the trainer's loader reads (Trainer._dataset).
    frames = sorted(set(opt.frame_ids) | set(TrainConfig.from_options(opt).matching_ids))
    K = torch.eye(4).repeat(B, 1, 1)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2] = 0.58 * W, 1.92 * H, 0.5 * W, 0.5 * H
    batch = {("K", 0): K}
    for f in frames:
        image = torch.rand(B, 3, H, W, generator=g)
        batch[("color_aug", f, 0)] = image
        for s in opt.scales:
            batch[("color", f, s)] = (
                F.interpolate(image, scale_factor=0.5**s, mode="area") if s else image
            )
        if f != 0:
            batch[("missing", f)] = torch.zeros(B, dtype=torch.bool)
    batch["inconsistency_mask"] = torch.rand(B, 1, H, W, generator=g) < 0.1
    return batch
