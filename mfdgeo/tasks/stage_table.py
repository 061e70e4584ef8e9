"""The pipeline's stages as one table (:data:`STAGES`), and what the stages'
runner (:mod:`mfdgeo.tasks.stages`) and the report
(:mod:`mfdgeo.tasks.report`) share: the split, the names of the stages'
repeats, the run folders' weights and the JSON files they keep.

A row says what a stage trains (its recipe; none for stage 3, the masks),
which stages it reads, the trainer options it adds to its recipe, the
preset's settings it takes, the networks the report evaluates from it and
its row of the Table-4 analogue. A stage named ``<stage>_seed<n>`` is
``<stage>`` again with seed n (the spread of the ablation's rows): it reads
what ``<stage>`` reads and trains as it does. :data:`PRESETS` are the
schedules that run them (``--preset``).

Initialisation of every Table-4 row (final, baseline, mi and manydepth): the
teacher from stage 1 (``--mono_weights_folder``; ManyDepth's row keeps that
HRNet-18 with ``--teacher hrnet18``), the pose net from stage 2
(``--load_weights_folder --models_to_load pose_encoder pose``), the
multi-frame network fresh, and the same number of steps, so that the rows
differ in their method only (no ImageNet weights here, as for every stage).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from mfdgeo.engine import checkpoint
from mfdgeo.engine.recipes import get_recipe
from mfdgeo.io import write_text_atomic

SPLIT = "synthetic"
SEED_SUFFIX = "_seed"
# A multi-frame row's own teacher: the single-frame network trained beside it.
TEACHER_SUFFIX = "_teacher"


@dataclass(frozen=True)
class Network:
    """A network the report evaluates: its key in report.json, the
    evaluation mode (``teacher``: the single-frame network, ``multi_frame``)
    and its label in report.md."""

    key: str
    mode: str
    label: str


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline (a row of :data:`STAGES`).

    ``recipe``: the trainer's --recipe, None for stage 3 (``mfdgeo.cli.make_masks``).
    ``inputs``: the stages it reads (besides the data). ``options``: trainer
    options it adds to its recipe (the ablation's switches). ``preset_key``:
    the preset's entry of its own settings (stage 2's bins, stage 3's D_i).
    ``networks``: what the report evaluates from it. ``table4``: its row's
    label in the Table-4 analogue (None: not a row of it); every row starts
    from the stage-1 teacher and the stage-2 pose net."""

    name: str
    recipe: str | None
    inputs: tuple[str, ...] = ()
    options: Mapping[str, object] = field(default_factory=dict)
    preset_key: str | None = None
    networks: tuple[Network, ...] = ()
    table4: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))

    @property
    def trains(self) -> bool:
        """A training stage (``mfdgeo.cli.train``), not stage 3."""
        return self.recipe is not None

    @property
    def multi_frame(self) -> bool:
        """It trains a multi-frame network (with a cost volume)."""
        return self.trains and get_recipe(self.recipe).multi_frame


def _with_teacher(key: str, label: str, teacher: str) -> tuple[Network, ...]:
    """A multi-frame network and the single-frame teacher trained beside it."""
    return (Network(key, "multi_frame", label), Network(key + TEACHER_SUFFIX, "teacher", teacher))


STAGES = (
    Stage(
        "teacher",
        "teacher",
        networks=(Network("teacher", "teacher", "teacher, stage 1 (single frame)"),),
    ),
    Stage(
        "inconsistent",
        "inconsistent",
        ("teacher",),
        preset_key="stage2",
        networks=(Network("inconsistent", "multi_frame", "inconsistent, stage 2 (D_i)"),),
    ),
    Stage("masks", None, ("teacher", "inconsistent"), preset_key="masks"),
    Stage(
        "final",
        "final",
        ("teacher", "inconsistent", "masks"),
        networks=_with_teacher(
            "final", "final, stage 4 (M_i + M_r)", "final's teacher, stage 4 (single frame)"
        ),
        table4="Baseline + M_i + M_r",
    ),
    # The ablation's rows: stage 4 without M_i and M_r, and without M_r.
    Stage(
        "baseline",
        "final",
        ("teacher", "inconsistent"),
        options={"no_inconsistency_mask": True, "no_robust_mask": True},
        networks=_with_teacher(
            "baseline", "baseline (no M_i, no M_r)", "baseline's teacher (single frame)"
        ),
        table4="Baseline",
    ),
    Stage(
        "mi",
        "final",
        ("teacher", "inconsistent", "masks"),
        options={"no_robust_mask": True},
        networks=_with_teacher("mi", "baseline + M_i", "baseline + M_i's teacher (single frame)"),
        table4="Baseline + M_i",
    ),
    Stage(
        "manydepth",
        "manydepth",
        ("teacher", "inconsistent"),
        options={"teacher": "hrnet18"},  # the stage-1 teacher it starts from
        networks=_with_teacher(
            "manydepth", "ManyDepth's recipe", "ManyDepth's recipe's teacher (single frame)"
        ),
        table4="ManyDepth",
    ),
)
BY_NAME = {stage.name: stage for stage in STAGES}
TRAINING_STAGES = tuple(stage.name for stage in STAGES if stage.trains)
TABLE4_STAGES = tuple(stage.name for stage in STAGES if stage.table4)


# Schedules. Steps are per stage; epochs follow from the train split's size
# (--num_epochs = steps / steps per epoch, rounded up). The LR drops x0.1
# after 3/4 of the epochs (the paper: 15 of 20) and ManyDepth's freeze of
# teacher and pose net (its epoch 15 of 20) is at 3/4 of the steps, for the
# recipes that freeze (inconsistent, manydepth); the final recipe never
# freezes (the paper on KITTI).
#
# demo, measured with 1 torch thread in a fresh clone on an idle machine (an
# AMD EPYC, 2 cores, traffic layout): 5 min 26 s (data 12 s, teacher 103 s,
# inconsistent 65 s, masks 15 s, final 98 s, report 28 s). Another machine
# sold under the same name took 1.5x its step times, which twice these
# steps pushed to 16 min 25 s; halved, they should take about 9 minutes
# there (estimated from its step times, not measured).
# full, three seeds of four rows at 200 steps each, measured once with 2
# threads on an idle AMD EPYC with 2 cores (AVX-512, avx512_bf16): 1 h 23 min
# 33 s (data 32 s, teacher 470 s, inconsistent 238 s, masks 58 s, the twelve
# stage-4 runs 288-397 s each with their evaluation, report 186 s).
#
# Stage 2's bins reach 4x the frozen teacher's largest depth (linear, Eq. 6's
# spacing), so that the cost volume can say "much farther" for a car keeping
# pace with the camera; stage 3 takes D_i from the cost volume's lowest-cost
# depth where it is confident. Chosen on the demo's data and networks (M_i
# IoU on the training frames against the true motion, 100 stage-2 steps):
# bins to 1x / 4x / 8x the range (linear) and 4x (inverse), D_i from the
# network or the lowest cost; docs/results.md, "How stage 2's bins and
# stage 3's D_i were chosen".
STAGE2 = {"max_depth_bin_scale": 4}
MASKS = {"alignment": "mode", "inconsistent_depth": "lowest_cost"}
DEMO = {
    "name": "demo",
    "data": {"sequences": 6, "frames": 30, "width": 192, "height": 64,
             "static": 6, "moving": 8, "seed": 0, "layout": "traffic"},
    "height": 64, "width": 192, "batch_size": 4, "num_depth_bins": 32,
    "learning_rate": 1e-4, "num_val_images": 8, "log_frequency": 10, "seed": 0,
    "stages": ["teacher", "inconsistent", "masks", "final"],
    "steps": {"teacher": 75, "inconsistent": 50, "final": 50},
    "lr_drop_fraction": 0.75, "freeze_fraction": 0.75,
    "stage2": STAGE2, "masks": MASKS,
}  # fmt: skip
# The demo's settings but for these: twice the drives of twice the frames,
# longer schedules, validation every 50 steps and the ablation.
FULL = {
    **DEMO,
    "name": "full",
    "data": {**DEMO["data"], "sequences": 12, "frames": 60},
    "num_val_images": 28, "log_frequency": 25, "val_steps": 50,
    # Seed 0 of every row first, then seeds 1 and 2 of each Table-4 row
    # (three seeds: a standard error for every row).
    "stages": ["teacher", "inconsistent", "masks", "final", "baseline", "mi", "manydepth",
               "final_seed1", "baseline_seed1", "mi_seed1", "manydepth_seed1",
               "final_seed2", "baseline_seed2", "mi_seed2", "manydepth_seed2"],
    # Every Table-4 row: the same steps from the same stage-1 and stage-2 networks.
    "steps": {"teacher": 400, "inconsistent": 260, "final": 200, "baseline": 200,
              "mi": 200, "manydepth": 200},
}  # fmt: skip
PRESETS = {"demo": DEMO, "full": FULL}


def base_stage(stage: str) -> str:
    """``final_seed1`` -> ``final``."""
    return stage.split(SEED_SUFFIX)[0]


def stage_row(stage: str) -> Stage:
    """The row of a stage or of a repeat of it (``final_seed1``)."""
    return BY_NAME[base_stage(stage)]


def is_training(stage: str) -> bool:
    """``stage`` (or the stage it repeats) is a training stage of :data:`STAGES`."""
    return base_stage(stage) in TRAINING_STAGES


def stage_seed(stage: str, preset: dict) -> int:
    """The seed a stage trains with: its suffix's, else the preset's."""
    base, _, seed = stage.partition(SEED_SUFFIX)
    return int(seed) if seed else preset["seed"]


def evaluated_networks(stages) -> dict:
    """{report key: (stage, evaluation mode)} of the stages that ran, in
    :data:`STAGES`' order, each repeat after its stage."""
    found = {}
    for row in STAGES:
        for network in row.networks:
            for name in stages:
                if base_stage(name) == row.name:
                    found[network.key + name[len(row.name) :]] = (name, network.mode)
    return found


CONSTANT_DEPTH = "constant_depth"
LABELS = {
    CONSTANT_DEPTH: "constant depth (median-scaled)",
    **{network.key: network.label for row in STAGES for network in row.networks},
}


def network_label(key: str) -> str:
    base, _, seed = key.partition(SEED_SUFFIX)
    return LABELS[base] + (f", seed {seed}" if seed else "")


def weights_folder(run_dir) -> Path:
    """The last ``models/weights_{epoch}`` of a run."""
    return checkpoint.last_weights_folder(run_dir)


def read_json(path) -> dict | None:
    """A JSON file's content, None when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def write_json(path, record: dict) -> None:
    write_text_atomic(path, json.dumps(record, indent=2, default=str) + "\n")
