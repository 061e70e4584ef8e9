"""The recipes (``--recipe``): the paper's four stages and ManyDepth's own
training, each one row of :data:`RECIPES`. Everything that differs between
recipes is a field here; the trainer, the options, the networks and the
checkpoints ask the recipe instead of comparing its name.

Light on purpose (no torch import): the options and ``--help`` read it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from mfdgeo.engine.choices import Matching, Teacher, TrainingPolicy

# How a network trains over a run (TrainingPolicy's members, by their old names).
ALWAYS = TrainingPolicy.ALWAYS  # every step, whatever the freeze options say
SCHEDULE = TrainingPolicy.SCHEDULE  # until the freeze options, again from the unfreeze one
FROZEN = TrainingPolicy.FROZEN  # never: a pre-trained network that only gives targets
TRAINING_POLICIES = TrainingPolicy.choices()


@dataclass(frozen=True)
class Recipe:
    """One recipe.

    ``multi_frame``: the run has the multi-frame network and a cost volume
    (else only the single-frame teacher and the pose net). ``objective``:
    the name of its loss in :mod:`mfdgeo.engine.objectives`. ``teacher`` /
    ``pose``: their training policy. ``needs_teacher_weights``: the frozen
    teacher must come from ``--mono_weights_folder``. ``reads_masks``: the
    loader reads stage 3's M_i (``--inconsistency_masks``) unless
    ``--no_inconsistency_mask``. ``defaults``: option defaults of the
    recipe (an option given on the command line wins)."""

    name: str
    help: str
    multi_frame: bool
    objective: str
    teacher: TrainingPolicy = SCHEDULE
    pose: TrainingPolicy = SCHEDULE
    needs_teacher_weights: bool = False
    reads_masks: bool = False
    defaults: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("teacher", "pose"):
            policy = getattr(self, name)
            if policy not in TRAINING_POLICIES:
                raise ValueError(f"recipe {self.name}: unknown training policy {policy!r}")
            object.__setattr__(self, name, TrainingPolicy(policy))

    def objective_fn(self):
        """The loss function: StepOutputs -> (loss, terms, masks)."""
        return getattr(importlib.import_module("mfdgeo.engine.objectives"), self.objective)


RECIPES = {
    recipe.name: recipe
    for recipe in (
        Recipe(
            "teacher",
            "stage 1: the single-frame HRNet-18 teacher and the pose net, Monodepth2's loss",
            multi_frame=False,
            objective="teacher_objective",
            teacher=ALWAYS,
            pose=ALWAYS,
            defaults={"teacher": Teacher.HRNET18},
        ),
        Recipe(
            "manydepth",
            "ManyDepth's own training: no fusion, a ResNet-18 teacher, its consistency mask, a "
            "cost volume without gradients",
            multi_frame=True,
            objective="manydepth_objective",
            defaults={
                "teacher": Teacher.RESNET18,
                "no_fusion": True,
                "cost_volume_grad": False,
                "matching": Matching.MANYDEPTH,
            },
        ),
        Recipe(
            # Both matching augmentations, no regularisation of dynamic regions:
            # every sample gets the plain photometric loss (--stage2_augmented).
            "inconsistent",
            "stage 2: the multi-frame network with fusion, distilled from a frozen stage-1 "
            "teacher (--mono_weights_folder)",
            multi_frame=True,
            objective="inconsistent_objective",
            teacher=FROZEN,
            needs_teacher_weights=True,
            defaults={"teacher": Teacher.HRNET18},
        ),
        Recipe(
            # As on KITTI in the paper, the teacher trains jointly and is never frozen.
            "final",
            "stage 4: the paper's Eq. 17 with stage 3's masks M_i (--inconsistency_masks)",
            multi_frame=True,
            objective="final_objective",
            reads_masks=True,
            defaults={"teacher": Teacher.HRNET18, "freeze_teacher_epoch": -1},
        ),
    )
}


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name``; ValueError naming the known ones."""
    try:
        return RECIPES[name]
    except KeyError:
        raise ValueError(
            f"--recipe must be one of {', '.join(sorted(RECIPES))}, got {name!r}"
        ) from None


def is_multi_frame(name: str | None) -> bool:
    """Whether the recipe ``name`` (None: an unknown run) has a multi-frame network."""
    return name in RECIPES and RECIPES[name].multi_frame


def matching_offsets(earlier, use_future_frame: bool) -> list[int]:
    """The frames a cost volume matches, in ManyDepth's order: with
    --use_future_frame the next frame (+1) first, then ``earlier``
    (-1, -2, ...)."""
    return ([1] if use_future_frame else []) + list(earlier)
