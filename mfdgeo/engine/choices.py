"""The enumerations of the training options and of the depth modes: each
option that takes one of a few names has a :class:`~mfdgeo.data.choices.Choice`
here (``TrainConfig`` holds its members; the command line, ``opt.json`` and
the resume file hold their plain values), and :class:`Mode` is the parsed
form of a depth mode (``"multi_frame"``, ``"zero_cost_volume+static_camera"``,
...) of :func:`mfdgeo.engine.networks.predict_depth` and its callers.

Light on purpose (the standard library only): the options and ``--help``
read it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mfdgeo.data.choices import Choice, plain
from mfdgeo.data.kinds import DatasetKind, EvalSplit

__all__ = [
    "Adam",
    "Choice",
    "DatasetKind",
    "DepthBinning",
    "DepthMode",
    "EvalSplit",
    "Matching",
    "MatchingPoses",
    "Mode",
    "NonFinite",
    "Precision",
    "Stage2Augmented",
    "Teacher",
    "TrainingPolicy",
    "WeightsInit",
    "plain",
]


class Teacher(Choice):
    """``--teacher``: the single-frame teacher's backbone."""

    HRNET18 = "hrnet18"
    RESNET18 = "resnet18"


class WeightsInit(Choice):
    """``--weights_init``: the encoders from ImageNet weights or from scratch."""

    PRETRAINED = "pretrained"
    SCRATCH = "scratch"


class Matching(Choice):
    """``--matching``: the cost volume's rules, this project's or ManyDepth's."""

    MFDGEO = "mfdgeo"
    MANYDEPTH = "manydepth"


class DepthBinning(Choice):
    """``--depth_binning``: bins uniform in depth or in inverse depth."""

    LINEAR = "linear"
    INVERSE = "inverse"


class MatchingPoses(Choice):
    """``--matching_poses``: the cost volume's poses, the pose net's or the
    synthetic data's truth (an oracle)."""

    POSE_NET = "pose_net"
    TRUTH = "truth"


class Stage2Augmented(Choice):
    """``--stage2_augmented``: stage 2's augmented samples get the plain
    photometric loss or are distilled from the teacher."""

    PHOTOMETRIC = "photometric"
    DISTILL = "distill"


class Precision(Choice):
    """``--precision``: the networks' convolutions in float32 or under
    bfloat16 autocast."""

    FLOAT32 = "float32"
    BFLOAT16 = "bfloat16"


class Adam(Choice):
    """``--adam``: Adam's implementation."""

    FUSED = "fused"
    FOREACH = "foreach"
    LOOP = "loop"


class NonFinite(Choice):
    """``--non_finite``: a non-finite loss or update stops the run or skips the step."""

    STOP = "stop"
    SKIP = "skip"


class TrainingPolicy(Choice):
    """How a network trains over a run (a recipe's ``teacher`` and ``pose``)."""

    ALWAYS = "always"  # every step, whatever the freeze options say
    SCHEDULE = (
        "schedule"  # until --freeze_teacher_epoch / _step, again from --unfreeze_teacher_epoch
    )
    FROZEN = "frozen"  # never: a pre-trained network that only gives targets


# --- depth modes -----------------------------------------------------------------


class DepthMode(Choice):
    """The names a depth mode is made of: a network (the teacher or the
    multi-frame network) or one of the multi-frame network's variants."""

    TEACHER = "teacher"
    MULTI_FRAME = "multi_frame"
    ZERO_COST_VOLUME = "zero_cost_volume"
    STATIC_CAMERA = "static_camera"
    LOWEST_COST = "lowest_cost"


# The multi-frame variants, which combine: "zero_cost_volume+static_camera" is
# ManyDepth's evaluation with both of its flags.
VARIANTS = (DepthMode.ZERO_COST_VOLUME, DepthMode.STATIC_CAMERA, DepthMode.LOWEST_COST)


@dataclass(frozen=True)
class Mode:
    """A depth mode, parsed: the teacher, or the multi-frame network with
    none or some of its :data:`VARIANTS`. :meth:`parse` reads every spelling
    (``"teacher"``, ``"multi_frame"``, variants joined by ``"+"`` in any
    order); ``str()`` gives the spelling it was parsed from (or, for one
    built here, the variants in :data:`VARIANTS`' order)."""

    teacher: bool = False
    variants: frozenset[DepthMode] = frozenset()
    spelling: str = field(default="", compare=False, repr=False)

    def __post_init__(self):
        variants = frozenset(DepthMode.parse(v) for v in self.variants)
        if not variants <= set(VARIANTS) or (self.teacher and variants):
            raise ValueError(f"Mode: the teacher has no variants, got {sorted(variants)}")
        object.__setattr__(self, "variants", variants)

    @classmethod
    def parse(cls, mode, caller: str = "predict_depth") -> Mode:
        """The mode of ``mode`` (a Mode or its spelling); ValueError naming
        ``caller``."""
        if isinstance(mode, Mode):
            return mode
        names = mode.split("+") if isinstance(mode, str) else []
        valid = names == ["teacher"] or names == ["multi_frame"]
        valid = valid or (
            bool(names) and len(set(names)) == len(names) and set(names) <= set(VARIANTS)
        )
        if not valid:
            raise ValueError(
                f"{caller}: argument 'mode' must be one of {DepthMode.choices()} or variants of "
                f"{plain(VARIANTS)} joined by '+', got {mode!r}"
            )
        if names == ["teacher"]:
            return cls(teacher=True, spelling=str(mode))
        variants = frozenset(DepthMode(name) for name in names) - {DepthMode.MULTI_FRAME}
        return cls(variants=variants, spelling=str(mode))

    @property
    def flags(self) -> frozenset[DepthMode]:
        """What the mode asks for: {TEACHER}, the empty set (the multi-frame
        network as it is) or its variants."""
        return frozenset({DepthMode.TEACHER}) if self.teacher else self.variants

    @property
    def multi_frame(self) -> bool:
        return not self.teacher

    def __contains__(self, name) -> bool:
        return name in self.flags

    def __str__(self) -> str:
        if self.spelling:
            return self.spelling
        if self.teacher:
            return DepthMode.TEACHER.value
        names = [v.value for v in VARIANTS if v in self.variants]
        return "+".join(names) or DepthMode.MULTI_FRAME.value
