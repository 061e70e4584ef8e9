"""A training run's configuration as one typed, frozen value.

:class:`TrainConfig` has one field per option of ``python -m
mfdgeo.cli.train`` (ManyDepth's names), with the recipe's defaults applied
(:func:`mfdgeo.engine.options.parse_options` from a command line,
:meth:`TrainConfig.for_recipe` from keyword options, with the same defaults
and checks). The trainer reads it instead of an argparse Namespace, the
pipeline builds it with ``for_recipe`` instead of an argv list, and
:meth:`TrainConfig.to_argv` turns it back into the command line that parses
to the same value (checked for every field by the tests), which the pipeline
records.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import typing
from dataclasses import dataclass
from functools import cached_property

from mfdgeo.engine.choices import (
    Adam,
    Choice,
    DatasetKind,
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
from mfdgeo.engine.options import parse_options, to_argv
from mfdgeo.engine.recipes import Recipe, get_recipe, matching_offsets


@dataclass(frozen=True)
class LossConfig:
    """The options the objectives read (``mfdgeo.engine.objectives``)."""

    smoothness_weight: float  # --disparity_smoothness
    robust_mask: bool  # the final recipe's M_r (False: --no_robust_mask)
    multi_frame_automask: bool
    stage2_augmented: Stage2Augmented
    no_ssim: bool = False  # --no_ssim: the photometric error is the L1 alone (ManyDepth's)


@dataclass(frozen=True)
class TrainConfig:
    """One field per option; an option that takes one of a few names holds
    its enumeration's member (a ``str``: it compares, hashes and formats as
    its value), which :meth:`as_dict` writes as the plain value."""

    # Data.
    data_path: str
    split: str
    dataset: DatasetKind
    png: bool
    intrinsics_json_path: str | None  # --dataset folder
    frame_stride: int
    height: int
    width: int
    frame_ids: tuple[int, ...]
    # Networks and the cost volume.
    recipe: str
    teacher: Teacher
    no_fusion: bool
    cost_volume_grad: bool
    matching: Matching
    min_depth: float  # the depth range of the networks' sigmoid disparity
    max_depth: float
    num_depth_bins: int
    depth_binning: DepthBinning
    max_depth_bin_scale: float
    num_matching_frames: int
    use_future_frame: bool  # ManyDepth's: the cost volume matches frame +1 too
    matching_poses: MatchingPoses  # truth: the synthetic data's poses.txt (an oracle)
    num_layers: int  # the encoders' ResNet depth (18)
    weights_init: WeightsInit
    encoder_weights: tuple[str, ...] | None  # ImageNet files for --weights_init pretrained
    # The loss.
    scales: tuple[int, ...]
    disparity_smoothness: float
    no_matching_augmentation: bool
    disable_automasking: bool
    no_inconsistency_mask: bool
    no_robust_mask: bool
    multi_frame_automask: bool
    stage2_augmented: Stage2Augmented
    inconsistency_masks: str | None
    no_ssim: bool
    # Schedule.
    batch_size: int
    learning_rate: float
    num_epochs: int
    scheduler_step_size: int
    freeze_teacher_epoch: int
    freeze_teacher_step: int
    unfreeze_teacher_epoch: int | None
    max_steps: int | None
    pytorch_random_seed: int | None
    # Initial weights.
    load_weights_folder: str | None
    models_to_load: tuple[str, ...] | None  # None: all the folder holds that the recipe trains
    mono_weights_folder: str | None
    # Checkpoints, validation and logs.
    log_dir: str
    model_name: str
    log_frequency: int
    save_frequency: int
    checkpoint_steps: int | None
    keep_step_checkpoints: int | None
    save_optimizer: bool
    num_val_images: int
    val_steps: int | None
    resume: bool
    overwrite: bool
    # System and speed.
    num_workers: int
    device: str
    no_cuda: bool  # ManyDepth's: --device cpu
    threads: int | None
    sync_bn: bool
    precision: Precision
    channels_last: bool
    adam: Adam
    non_finite: NonFinite
    no_image_check: bool
    debug: bool

    @classmethod
    def from_options(cls, opt) -> TrainConfig:
        """From parsed options (a Namespace, a dict or a TrainConfig) with
        the recipe applied; lists become tuples, the values of an enumerated
        option its member (ValueError naming the option and its values)."""
        if isinstance(opt, TrainConfig):
            return opt
        values = dict(opt if isinstance(opt, dict) else vars(opt))
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        missing = sorted(names - set(values))
        if unknown or missing:
            raise ValueError(f"TrainConfig: unknown options {unknown}, missing options {missing}")
        choices = _choice_fields()
        for name, value in values.items():
            if isinstance(value, list):
                values[name] = tuple(value)
            if name in choices:
                values[name] = choices[name].parse(value, f"TrainConfig: --{name}")
        return cls(**values)

    @classmethod
    def for_recipe(cls, recipe: str, *, check: bool = True, **overrides) -> TrainConfig:
        """The config that ``parse_config(["--recipe", recipe,
        *to_argv(overrides)])`` gives, parsed from that command line: the
        parser's defaults, then ``overrides`` (option names; None leaves an
        option at its default, as :func:`mfdgeo.engine.options.to_argv` does),
        then the recipe's defaults (:func:`mfdgeo.engine.options.apply_recipe`) and the
        same checks (:func:`mfdgeo.engine.option_checks.problems`). A value the
        parser would refuse or the first problem raises ValueError naming the
        option, instead of ending the program. ``check=False`` skips those
        checks (not the parser's): a config without data or run folders, for
        a Trainer that loads no data (benchmarks.step_inputs)."""
        from mfdgeo.engine.option_checks import problems
        from mfdgeo.engine.options import apply_recipe, build_parser

        parser = build_parser()
        parser.error = _refuse  # what the parser refuses raises instead of ending the program
        opt = apply_recipe(parser.parse_args(["--recipe", recipe, *to_argv(overrides)]))
        found = problems(opt) if check else []
        if found:
            raise ValueError(found[0])
        return cls.from_options(opt)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """Plain values (tuples as lists, enumerations' members as their
        ``str`` values), as opt.json and the resume file keep them
        (``torch.load(weights_only=True)`` reads no enum)."""
        return {
            f.name: list(v) if isinstance(v := plain(getattr(self, f.name)), tuple) else v
            for f in dataclasses.fields(self)
        }

    def as_namespace(self) -> argparse.Namespace:
        return argparse.Namespace(**self.as_dict())

    def to_argv(self) -> list[str]:
        """The command line that parses to this config."""
        return to_argv(self.as_dict())

    @cached_property
    def spec(self) -> Recipe:
        """The recipe's row of :data:`mfdgeo.engine.recipes.RECIPES`."""
        return get_recipe(self.recipe)

    @property
    def matching_ids(self) -> list[int]:
        """The cost volume's frames in ManyDepth's order: +1 with
        --use_future_frame, then -1 .. -num_matching_frames (none without a
        cost volume)."""
        if not self.spec.multi_frame:
            return []
        earlier = [-i for i in range(1, self.num_matching_frames + 1)]
        return matching_offsets(earlier, self.use_future_frame)

    @property
    def loss_ids(self) -> list[int]:
        """The photometric loss's neighbours."""
        return [f for f in self.frame_ids if f != 0]

    @property
    def size(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def uses_masks(self) -> bool:
        """The loader reads stage 3's M_i."""
        return self.spec.reads_masks and not self.no_inconsistency_mask

    @property
    def loss(self) -> LossConfig:
        return LossConfig(
            smoothness_weight=self.disparity_smoothness,
            robust_mask=not self.no_robust_mask,
            multi_frame_automask=self.multi_frame_automask,
            stage2_augmented=self.stage2_augmented,
            no_ssim=self.no_ssim,
        )


# Options a resumed run may change: they are applied from the step it resumes
# at. Every other option (the recipe, the networks, the image size, the bins,
# the batch, the data, the seed, the loss, the initial weights) must be what
# the run began with, or the resumed run would not be the run it continues.
# (--log_dir and --model_name may change: a run folder copied elsewhere.
# --device and --adam may not: the generator's state and Adam's kind of
# update are those of the run, in the resume file; --no_cuda may, as it acts
# through --device.) Paths compare resolved.
RESUMABLE = frozenset(
    {
        "resume", "overwrite", "log_dir", "model_name", "num_epochs", "max_steps", "learning_rate",
        "scheduler_step_size", "log_frequency", "save_frequency", "checkpoint_steps",
        "keep_step_checkpoints", "save_optimizer", "num_val_images", "val_steps",
        "num_workers", "threads", "precision", "channels_last", "non_finite",
        "no_image_check", "debug", "no_cuda",
    }
)  # fmt: skip


PATHS = (
    "data_path", "load_weights_folder", "mono_weights_folder", "inconsistency_masks",
    "encoder_weights", "intrinsics_json_path",
)  # fmt: skip


def resume_changes(saved: dict, config: TrainConfig) -> tuple[dict, dict]:
    """The options that differ between a resume file's (``saved``) and
    ``config``, as {name: (saved, given)}: (those that cannot change,
    those :data:`RESUMABLE` applies). Options the file does not record (a
    file of an older version) are not compared."""
    given = config.as_dict()
    fixed, applied = {}, {}
    for name in sorted(set(saved) & set(given)):
        before, now = saved[name], given[name]
        if isinstance(before, tuple):
            before = list(before)
        if name in PATHS and before is not None and now is not None:
            if isinstance(before, str) != isinstance(now, str):
                same = False
            elif isinstance(before, str):
                same = os.path.realpath(before) == os.path.realpath(now)
            else:  # --encoder_weights: several files
                same = [os.path.realpath(p) for p in before] == [os.path.realpath(p) for p in now]
        else:
            same = before == now
        if not same:
            (applied if name in RESUMABLE else fixed)[name] = (before, now)
    return fixed, applied


@functools.cache
def _choice_fields() -> dict[str, type[Choice]]:
    """{field: its enumeration} of the TrainConfig fields typed with one."""
    hints = typing.get_type_hints(TrainConfig)
    return {
        name: hint
        for name, hint in hints.items()
        if isinstance(hint, type) and issubclass(hint, Choice)
    }


def describe_changes(changes: dict) -> str:
    """``--batch_size 4 -> 2, --recipe teacher -> final``."""
    return ", ".join(f"--{name} {before} -> {now}" for name, (before, now) in changes.items())


def parse_config(argv=None) -> TrainConfig:
    """:func:`mfdgeo.engine.options.parse_options` as a TrainConfig: a bad
    option ends the program with one line and exit code 2."""
    return TrainConfig.from_options(parse_options(argv))


def _refuse(message: str):
    """A parser's error as a ValueError (its message names the option)."""
    raise ValueError(message)
