"""The paper's four stages in order, then the report (the library behind
``python -m mfdgeo.cli.pipeline --data_path D --log_dir L --preset {demo,full}``).

Stages, each the output folder under ``L`` it finishes::

    data          D (mfdgeo.cli.synthetic) unless D already holds the synthetic split
    teacher       L/teacher       stage 1: single-frame HRNet-18 teacher + pose net
    inconsistent  L/inconsistent  stage 2: multi-frame network beside the frozen stage-1 teacher
    masks         L/masks         stage 3: M_i of every training frame (mfdgeo.cli.make_masks)
    final         L/final         stage 4: Eq. 17 with the stage-3 masks
    (--preset full only, the ablation from the same stages 1-3)
    baseline      L/baseline      final without M_i and M_r
    mi            L/mi            final without M_r (+ M_i)
    manydepth     L/manydepth     ManyDepth's recipe (its loss, mask, matching, no fusion)

Initialisation of every Table-4 row (final, baseline, mi and manydepth): the
teacher from stage 1 (``--mono_weights_folder``; ManyDepth's row keeps that
HRNet-18 with ``--teacher hrnet18``), the pose net from stage 2
(``--load_weights_folder --models_to_load pose_encoder pose``), the
multi-frame network fresh, and the same number of steps, so that the rows
differ in their method only (no ImageNet weights here, as for every stage).

A stage is finished when ``L/<stage>/.complete`` exists and was written with
the same schedule and from the same inputs (the markers of the stages it
reads); a finished stage is skipped. A stage that was interrupted resumes
(``--resume`` for a training stage with a resume file short of its steps;
``mfdgeo.cli.make_masks`` skips the drives it finished); its time counts the
earlier attempt up to its last save. A stage made from an input stage that
was redone, or whose marker is gone although it had ended, starts again from
an empty folder: delete ``L/<stage>/.complete`` to redo a stage, and the
stages that read it follow. A stage folder made or started with another
schedule or other data is refused (use another ``--log_dir``), so that one
report never mixes schedules.

A finished training stage keeps its weights folder, metrics.jsonl, previews
and TensorBoard events; its resume files (~2/3 of its size, 0.5-1 GB) are
deleted. ``L/data.json`` records the data's generation (seconds, settings)
and the sha256 of its split files, which every stage's marker names.

Every run then evaluates each stage's networks on the test split (full image,
static and dynamic regions from the synthetic data's motion masks, with the
image's median scale and each region scaled on its own), measures M_i's
ceiling on the training frames (benchmarks/mask_oracle.py's ideal D_i), how
much the multi-frame networks use their cost volume (the change of their
static depth when it is zeroed), and writes ``L/report.json``,
``L/report.md`` (which embeds the figures), ``L/figures/test_frames.png`` (a
panel of four test frames) and ``L/figures/learning_curves.png``.

``--steps_scale`` / ``--max_steps_per_stage`` shorten the schedules (tests,
smoke runs); ``--threads`` defaults to all cores (see
:func:`default_threads`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mfdgeo.data import motion_truth, scene_writer
from mfdgeo.data.kitti import read_split
from mfdgeo.data.mask_store import SUMMARY as MASKS_SUMMARY
from mfdgeo.engine import checkpoint
from mfdgeo.engine.config import parse_config
from mfdgeo.engine.networks import batch_depth, iter_depth, resolve_device
from mfdgeo.engine.options import to_argv
from mfdgeo.engine.recipes import SCHEDULE, Recipe, get_recipe
from mfdgeo.engine.run_log import mask_stats, plot_frames, read_metrics
from mfdgeo.engine.trainer import run_training
from mfdgeo.io import write_atomic, write_text_atomic
from mfdgeo.masks import depth_inconsistency_mask, scale_align
from mfdgeo.metrics import METRIC_NAMES, evaluate_dataset
from mfdgeo.tasks import inconsistency
from mfdgeo.tasks.evaluation import depth_change, evaluate, load_test_set, predict

SPLIT = "synthetic"
# The ablation's rows: stage 4 without M_i and M_r, and without M_r.
ABLATION_OPTIONS = {
    "baseline": {"no_inconsistency_mask": True, "no_robust_mask": True},
    "mi": {"no_robust_mask": True},
    "manydepth": {"teacher": "hrnet18"},  # the stage-1 teacher it starts from
}
SPLIT_FILES = ("train_files.txt", "val_files.txt", "test_files.txt")
MARKER, STARTED = ".complete", ".started.json"
TRAINING_STAGES = ("teacher", "inconsistent", "final", "baseline", "mi", "manydepth")
# The stages each stage reads (besides the data).
INPUTS = {
    "teacher": (),
    "inconsistent": ("teacher",),
    "masks": ("teacher", "inconsistent"),
    "final": ("teacher", "inconsistent", "masks"),
    "baseline": ("teacher", "inconsistent"),
    "mi": ("teacher", "inconsistent", "masks"),
    "manydepth": ("teacher", "inconsistent"),
}
# The Table-4 rows: each starts from the stage-1 teacher and the stage-2 pose net.
TABLE4_STAGES = ("final", "baseline", "mi", "manydepth")
# A stage named "<stage>_seed<n>" is <stage> again with seed n (the spread
# of the ablation's rows); it reads what <stage> reads.
SEED_SUFFIX = "_seed"
# The networks of the report: (stage, evaluation mode).
EVALUATED = {
    "teacher": ("teacher", "teacher"),
    "inconsistent": ("inconsistent", "multi_frame"),
    "final": ("final", "multi_frame"),
    "final_teacher": ("final", "teacher"),
    "baseline": ("baseline", "multi_frame"),
    "baseline_teacher": ("baseline", "teacher"),
    "mi": ("mi", "multi_frame"),
    "mi_teacher": ("mi", "teacher"),
    "manydepth": ("manydepth", "multi_frame"),
    "manydepth_teacher": ("manydepth", "teacher"),
}
# A multi-frame row's own teacher: the single-frame network trained beside it.
TEACHER_SUFFIX = "_teacher"
LABELS = {
    "constant_depth": "constant depth (median-scaled)",
    "teacher": "teacher, stage 1 (single frame)",
    "inconsistent": "inconsistent, stage 2 (D_i)",
    "final": "final, stage 4 (M_i + M_r)",
    "final_teacher": "final's teacher, stage 4 (single frame)",
    "baseline": "baseline (no M_i, no M_r)",
    "baseline_teacher": "baseline's teacher (single frame)",
    "mi": "baseline + M_i",
    "mi_teacher": "baseline + M_i's teacher (single frame)",
    "manydepth": "ManyDepth's recipe",
    "manydepth_teacher": "ManyDepth's recipe's teacher (single frame)",
}
INITIALISATION = (
    "Every Table-4 row (final, baseline, mi and ManyDepth's recipe) starts from the stage-1 "
    "teacher (--mono_weights_folder teacher; ManyDepth's recipe with --teacher hrnet18 to take "
    "it), the stage-2 pose net (--load_weights_folder inconsistent --models_to_load "
    "pose_encoder pose) and a fresh multi-frame network, and trains for the same steps; stage 2 "
    "starts from the stage-1 teacher (frozen) and pose net. No stage uses ImageNet weights: "
    "every preset trains "
    "from scratch (--weights_init scratch), because the machines this project runs on cannot "
    "download them; ManyDepth's and the paper's KITTI numbers start from ImageNet."
)


def base_stage(stage: str) -> str:
    """``final_seed1`` -> ``final``."""
    return stage.split(SEED_SUFFIX)[0]


def stage_seed(stage: str, preset: dict) -> int:
    """The seed a stage trains with: its suffix's, else the preset's."""
    base, _, seed = stage.partition(SEED_SUFFIX)
    return int(seed) if seed else preset["seed"]


def evaluated_networks(stages) -> dict:
    """{report key: (stage, evaluation mode)} of the stages that ran, in
    EVALUATED's order, each repeat after its stage."""
    found = {}
    for key, (stage, mode) in EVALUATED.items():
        for name in stages:
            if base_stage(name) == stage:
                suffix = name[len(stage) :]
                found[key + suffix] = (name, mode)
    return found


def network_label(key: str) -> str:
    base, _, seed = key.partition(SEED_SUFFIX)
    return LABELS[base] + (f", seed {seed}" if seed else "")


DEMO_NOTE = (
    "The demo is a short run at a small size: its numbers show that the pipeline works, not the "
    "paper's results. `make reproduce` (python -m mfdgeo.cli.pipeline --preset full --data_path "
    "data/full --log_dir runs/full) trains longer and adds the ablation (the Table-4 analogue)."
)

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
PRESETS = {
    "demo": {
        "name": "demo",
        "data": {"sequences": 6, "frames": 30, "width": 192, "height": 64,
                 "static": 6, "moving": 8, "seed": 0, "layout": "traffic"},
        "height": 64, "width": 192, "batch_size": 4, "num_depth_bins": 32,
        "learning_rate": 1e-4, "num_val_images": 8, "log_frequency": 10, "seed": 0,
        "stages": ["teacher", "inconsistent", "masks", "final"],
        "steps": {"teacher": 75, "inconsistent": 50, "final": 50},
        "lr_drop_fraction": 0.75, "freeze_fraction": 0.75,
        "stage2": STAGE2, "masks": MASKS,
    },
    "full": {
        "name": "full",
        "data": {"sequences": 12, "frames": 60, "width": 192, "height": 64,
                 "static": 6, "moving": 8, "seed": 0, "layout": "traffic"},
        "height": 64, "width": 192, "batch_size": 4, "num_depth_bins": 32,
        "learning_rate": 1e-4, "num_val_images": 28, "log_frequency": 25, "seed": 0,
        "val_steps": 50,
        # Seed 0 of every row first, then seeds 1 and 2 of each Table-4 row
        # (three seeds: a standard error for every row).
        "stages": ["teacher", "inconsistent", "masks", "final", "baseline", "mi", "manydepth",
                   "final_seed1", "baseline_seed1", "mi_seed1", "manydepth_seed1",
                   "final_seed2", "baseline_seed2", "mi_seed2", "manydepth_seed2"],
        # Every Table-4 row: the same steps from the same stage-1 and stage-2 networks.
        "steps": {"teacher": 400, "inconsistent": 260, "final": 200, "baseline": 200,
                  "mi": 200, "manydepth": 200},
        "lr_drop_fraction": 0.75, "freeze_fraction": 0.75,
        "stage2": STAGE2, "masks": MASKS,
    },
}  # fmt: skip


# --- schedules ------------------------------------------------------------------


def resolve_preset(preset, steps_scale: float = 1.0, max_steps_per_stage: int | None = None):
    """A deep copy of ``preset`` (a name of PRESETS or a dict of its form)
    with every stage's steps scaled by ``steps_scale`` (at least 1) and
    capped at ``max_steps_per_stage``."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        preset = PRESETS[preset]
    preset = copy.deepcopy(preset)
    for stage, steps in preset["steps"].items():
        steps = max(1, int(round(steps * steps_scale)))
        if max_steps_per_stage is not None:
            steps = min(steps, max_steps_per_stage)
        preset["steps"][stage] = steps
    unknown = [s for s in preset["stages"] if base_stage(s) not in INPUTS]
    if unknown or preset["stages"][:4] != ["teacher", "inconsistent", "masks", "final"]:
        raise ValueError(f"a preset's stages start with the paper's four, got {preset['stages']}")
    return preset


def stage_schedule(preset: dict, stage: str, train_lines: int) -> dict:
    """What a stage is run with, besides paths: compared on a rerun."""
    if stage == "masks":
        return {"height": preset["height"], "width": preset["width"], **preset.get("masks", {})}
    base = base_stage(stage)
    steps = preset["steps"][base]
    per_epoch = max(1, train_lines // preset["batch_size"])
    epochs = max(1, math.ceil(steps / per_epoch))
    schedule = {
        "recipe": {"baseline": "final", "mi": "final"}.get(base, base),
        "steps": steps,
        "num_epochs": epochs,
        "scheduler_step_size": max(1, int(preset["lr_drop_fraction"] * epochs)),
        **{
            k: preset[k]
            for k in (
                "height",
                "width",
                "batch_size",
                "num_depth_bins",
                "learning_rate",
                "num_val_images",
                "log_frequency",
            )
        },
        "seed": stage_seed(stage, preset),
    }
    if preset.get("val_steps"):
        schedule["val_steps"] = preset["val_steps"]
    if freezes(get_recipe(schedule["recipe"])):
        schedule["freeze_teacher_step"] = max(1, int(preset["freeze_fraction"] * steps))
    # The ablation's switches, and stage 2's own options (its bins: D_i must
    # be able to say "much farther").
    schedule["options"] = {**ABLATION_OPTIONS.get(base, {})}
    if base == "inconsistent":
        schedule["options"].update(preset.get("stage2", {}))
    return schedule


def freezes(recipe: Recipe) -> bool:
    """The recipe freezes teacher or pose net by the schedule (its default
    --freeze_teacher_epoch is not -1): the pipeline freezes them at
    ``freeze_fraction`` of the steps instead, as ManyDepth at its epoch 15 of 20."""
    by_schedule = SCHEDULE in (recipe.teacher, recipe.pose)
    return by_schedule and recipe.defaults.get("freeze_teacher_epoch") != -1


def weights_folder(run_dir) -> Path:
    """The last ``models/weights_{epoch}`` of a run."""
    return checkpoint.last_weights_folder(run_dir)


def train_options(stage: str, schedule: dict, data_path, log_dir, system: dict) -> dict:
    """The options of a training stage (names of ``python -m
    mfdgeo.cli.train``), in the order its command line lists them."""
    log_dir, s = Path(log_dir), schedule
    recipe = get_recipe(s["recipe"])
    values = {
        "dataset": "synthetic",
        "split": SPLIT,
        "data_path": str(data_path),
        "log_dir": str(log_dir),
        "model_name": stage,
        "recipe": recipe.name,
        "height": s["height"],
        "width": s["width"],
        "batch_size": s["batch_size"],
        "num_depth_bins": s["num_depth_bins"],
        "learning_rate": s["learning_rate"],
        "num_epochs": s["num_epochs"],
        "scheduler_step_size": s["scheduler_step_size"],
        "max_steps": s["steps"],
        "save_frequency": s["num_epochs"],
        "log_frequency": s["log_frequency"],
        "num_val_images": s["num_val_images"],
        "pytorch_random_seed": s["seed"],
        "num_workers": system["num_workers"],
        "threads": system.get("threads") or None,
        "device": system.get("device"),
    }
    if system.get("precision", "float32") != "float32":
        values.update(precision=system["precision"], channels_last=True)
    values["val_steps"] = s.get("val_steps")
    if "freeze_teacher_step" in s:
        values.update(freeze_teacher_epoch=-1, freeze_teacher_step=s["freeze_teacher_step"])
    # Stage 2 starts from the stage-1 teacher (frozen) and pose net; every
    # Table-4 row from the stage-1 teacher, the stage-2 pose net and a fresh
    # multi-frame network.
    table4 = base_stage(stage) in TABLE4_STAGES
    if recipe.needs_teacher_weights or table4:
        values["mono_weights_folder"] = str(weights_folder(log_dir / "teacher"))
    if table4:
        values["load_weights_folder"] = str(weights_folder(log_dir / "inconsistent"))
        values["models_to_load"] = ["pose_encoder", "pose"]
        if recipe.reads_masks and not s["options"].get("no_inconsistency_mask"):
            values["inconsistency_masks"] = str(log_dir / "masks")
    return {**values, **s["options"]}


def train_argv(stage: str, schedule: dict, data_path, log_dir, system: dict) -> list[str]:
    """The ``python -m mfdgeo.cli.train`` command line of a training stage:
    :func:`train_options` through :func:`mfdgeo.engine.options.to_argv`."""
    return to_argv(train_options(stage, schedule, data_path, log_dir, system))


def train_main(argv) -> dict:
    """Trains a stage from its command line, in this process."""
    return run_training(parse_config(argv))


def masks_options(schedule: dict, data_path, log_dir, system: dict) -> dict:
    """The options of stage 3 (names of ``python -m mfdgeo.cli.make_masks``)."""
    log_dir = Path(log_dir)
    values = {
        "teacher_folder": str(weights_folder(log_dir / "teacher")),
        "inconsistent_folder": str(weights_folder(log_dir / "inconsistent")),
        "data_path": str(data_path),
        "split": SPLIT,
        "dataset": "synthetic",
        "out": str(log_dir / "masks"),
        "height": schedule["height"],
        "width": schedule["width"],
        "num_workers": system["num_workers"],
    }
    values.update({k: schedule[k] for k in ("alignment", "inconsistent_depth") if k in schedule})
    if system.get("device"):
        values["device"] = system["device"]
    return values


def masks_argv(schedule: dict, data_path, log_dir, system: dict) -> list[str]:
    """The ``python -m mfdgeo.cli.make_masks`` command line of stage 3 (every
    option of :func:`masks_options` takes one value)."""
    values = masks_options(schedule, data_path, log_dir, system)
    return [token for name, value in values.items() for token in (f"--{name}", str(value))]


def run_masks(values: dict) -> dict:
    """Stage 3 from :func:`masks_options`, in this process; returns its summary."""
    lines = Path(values["data_path"]) / "splits" / values["split"] / "train_files.txt"
    job = inconsistency.prepare(
        values["teacher_folder"],
        values["inconsistent_folder"],
        values["data_path"],
        lines,
        values["out"],
        kind=values["dataset"],
        height=values["height"],
        width=values["width"],
        device=resolve_device(values.get("device")),
        **{k: values[k] for k in ("alignment", "inconsistent_depth") if k in values},
    )
    summary = job.run(num_workers=values["num_workers"])
    print(inconsistency.storage_report(summary))
    return summary


# --- markers --------------------------------------------------------------------


def _read_json(path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _write_json(path, record: dict) -> None:
    write_text_atomic(path, json.dumps(record, indent=2, default=str) + "\n")


def split_digest(data_path) -> str:
    """sha256 of the split files: the identity of the data the stages read."""
    digest = hashlib.sha256()
    for name in SPLIT_FILES:
        digest.update((Path(data_path) / "splits" / SPLIT / name).read_bytes())
    return digest.hexdigest()


def stage_inputs(log_dir, stage: str, data_id: str) -> dict:
    """{"data": ..., input stage: its marker's id} of ``stage``."""
    inputs = {"data": data_id}
    for name in INPUTS[base_stage(stage)]:
        marker = _read_json(Path(log_dir) / name / MARKER)
        inputs[name] = None if marker is None else marker.get("id")
    return inputs


def stage_status(folder: Path, wanted: dict) -> str:
    """ "complete", "resume" (interrupted, same schedule and inputs), "fresh"
    (nothing, or made from other inputs, or its marker deleted) or
    "conflict" (made or started with another schedule or other data)."""
    marker = _read_json(folder / MARKER)
    started = _read_json(folder / STARTED)
    record = marker if marker is not None else started
    if record is None:
        return "fresh"
    same_data = record.get("inputs", {}).get("data") == wanted["inputs"]["data"]
    if record.get("schedule") != wanted["schedule"] or not same_data:
        return "conflict"
    if record.get("inputs") != wanted["inputs"]:
        return "fresh"
    return "complete" if marker is not None else "resume"


def _resume_step(run_dir: Path) -> int | None:
    """The step of a run's resume file, None without a readable one."""
    try:
        return int(checkpoint.load_resume(run_dir)["step"])
    except (FileNotFoundError, ValueError, KeyError):
        return None


# --- stages ---------------------------------------------------------------------


def ensure_data(data_path, log_dir, preset: dict) -> dict:
    """Generates the synthetic data unless ``data_path`` holds its split
    (mfdgeo.cli.synthetic resumes an interrupted generation); returns the data
    record ``L/data.json`` keeps (its seconds are those of the generation)."""
    data_path, log_dir = Path(data_path), Path(log_dir)
    record_path = log_dir / "data.json"
    present = all((data_path / "splits" / SPLIT / n).is_file() for n in SPLIT_FILES)
    seconds, generated = 0.0, False
    if not present:
        d = preset["data"]
        print(
            f"-> data: generating {d['sequences']} sequences of {d['frames']} frames at "
            f"{d['width']}x{d['height']} in {data_path}"
        )
        start = time.perf_counter()
        scene_writer.generate(
            str(data_path),
            d["sequences"],
            d["frames"],
            d["width"],
            d["height"],
            d["static"],
            d["moving"],
            d["seed"],
            workers=max(1, min(2, os.cpu_count() or 1)),
            layout=d.get("layout", "traffic"),
        )
        seconds, generated = time.perf_counter() - start, True
    data_id = split_digest(data_path)
    previous = _read_json(record_path)
    if not generated and previous is not None and previous.get("id") == data_id:
        return previous
    record = {
        "id": data_id,
        "seconds": seconds,
        "generated": generated,
        "data_path": str(data_path),
        "generator": preset["data"] if generated else None,
        # The generator's motion statistics (moving share per frame, speeds by kind).
        "motion": _read_json(data_path / "motion.json"),
    }
    if not generated:
        print(f"-> data: using {data_path / 'splits' / SPLIT}")
    log_dir.mkdir(parents=True, exist_ok=True)
    _write_json(record_path, record)
    return record


def run_stage(stage: str, preset: dict, data_path, log_dir, data_id: str, system: dict) -> dict:
    """Runs ``stage`` unless it is finished; returns its marker."""
    log_dir = Path(log_dir)
    folder = log_dir / stage
    lines = (Path(data_path) / "splits" / SPLIT / "train_files.txt").read_text().splitlines()
    schedule = stage_schedule(preset, stage, sum(1 for line in lines if line.strip()))
    wanted = {"schedule": schedule, "inputs": stage_inputs(log_dir, stage, data_id)}
    missing = [name for name, value in wanted["inputs"].items() if value is None]
    if missing:
        raise RuntimeError(f"stage {stage} needs the finished stages {missing}")
    status = stage_status(folder, wanted)
    if status == "conflict":
        raise RuntimeError(
            f"{folder} was made with another schedule or other data than this run's "
            f"({schedule}, data {data_path}): use another --log_dir, or delete {folder} to make "
            "it again"
        )
    if status == "complete":
        marker = _read_json(folder / MARKER)
        print(f"-> {stage}: finished before ({marker['seconds']:.0f} s), skipped")
        return marker
    resume, previous_seconds = False, 0.0
    if status == "resume" and base_stage(stage) in TRAINING_STAGES:
        step = _resume_step(folder)
        # At the last step but unmarked: its end (validation, weights) is redone.
        resume = step is not None and step <= schedule["steps"]
        status = "resume" if resume else "fresh"
    elif status == "resume":  # make_masks resumes, unless it had finished (marker deleted)
        summary = _read_json(folder / MASKS_SUMMARY) or {}
        status = "fresh" if summary.get("complete") else "resume"
    if status == "resume":
        started = _read_json(folder / STARTED)
        # An earlier attempt's work is counted up to its last save.
        saved = [p.stat().st_mtime for p in (folder / checkpoint.RESUME, folder) if p.exists()]
        previous_seconds = started.get("previous_seconds", 0.0) + max(
            0.0, max(saved) - started["attempt_started"]
        )
    elif folder.exists():
        print(f"-> {stage}: {folder} is not a finished stage of this schedule: starting it again")
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _write_json(
        folder / STARTED,
        {**wanted, "attempt_started": time.time(), "previous_seconds": previous_seconds},
    )
    if stage == "masks":
        argv = masks_argv(schedule, data_path, log_dir, system)
        print(f"-> {stage}: python -m mfdgeo.cli.make_masks {' '.join(argv)}")
        start = time.perf_counter()
        run_masks(masks_options(schedule, data_path, log_dir, system))
    else:
        argv = train_argv(stage, schedule, data_path, log_dir, system)
        if resume:
            argv.append("--resume")
        print(f"-> {stage}: python -m mfdgeo.cli.train {' '.join(argv)}")
        start = time.perf_counter()
        train_main(argv)
    seconds = previous_seconds + time.perf_counter() - start
    outputs = str(folder if stage == "masks" else weights_folder(folder))
    marker = {
        **wanted,
        "id": uuid.uuid4().hex,
        "seconds": seconds,
        "resumed": status == "resume",
        "finished": time.time(),
        "output": outputs,
        "argv": argv,
    }
    _write_json(folder / MARKER, marker)
    for name in (checkpoint.RESUME, checkpoint.PREVIOUS_RESUME):  # a finished run needs none
        (folder / name).unlink(missing_ok=True)
    print(f"-> {stage}: finished in {seconds:.0f} s")
    return marker


# --- the report -----------------------------------------------------------------


def evaluate_stage(log_dir, data_path, stage: str, mode: str, test_sets: dict, device) -> dict:
    """``mfdgeo.cli.evaluate.evaluate`` of a stage's last weights folder on the
    test split (``test_sets`` caches one per resolution)."""
    nets = checkpoint.load_networks(weights_folder(Path(log_dir) / stage), device)
    key = (nets.height, nets.width)
    if key not in test_sets:
        test_sets[key] = load_test_set(data_path, SPLIT, *key, frames=(0, -1))
    return evaluate(nets, test_sets[key], mode=mode, device=device)


def constant_depth(test_set) -> dict:
    """The metrics of a constant depth map (ones), median-scaled to each
    image's ground truth: the floor any depth network must beat."""
    gts = [test_set.gt_depths[i] for i in range(len(test_set.gt_depths))]
    return evaluate_dataset(
        gts, [np.ones_like(gt) for gt in gts], test_set.dynamic_masks, crop=test_set.crop
    )


PANEL_FRAMES = 4
PANEL_FILE = "test_frames.png"


def panel_indices(count: int, frames: int = PANEL_FRAMES) -> list[int]:
    """``frames`` test lines spread evenly over the split (its first and last
    included; all of them when it has fewer)."""
    if count <= 0:
        return []
    return sorted({int(round(i)) for i in np.linspace(0, count - 1, min(frames, count))})


def _to_size(x, size, dtype=torch.float64):
    x = torch.as_tensor(np.asarray(x), dtype=dtype)
    return F.interpolate(x[None, None], size=size, mode="nearest")[0, 0]


@torch.no_grad()
def panel_frames(
    log_dir, data_path, device, masks_settings: dict | None = None, frames: int = PANEL_FRAMES
) -> list[dict]:
    """The data of the report's per-frame panel (:func:`mfdgeo.engine.run_log.plot_frames`)
    for ``frames`` test frames (:func:`panel_indices`): the image; the ground
    truth, the teacher's depth D_c (stage 1), D_i* of stage 2 and the final
    network's depth (stage 4), each scaled onto D_c; the final depth's AbsRel
    error (median-scaled to the ground truth); M_i of stages 2 and 1 on this
    frame, ManyDepth's inconsistency mask of the stage-2 cost volume against
    D_c and the true motion mask, each with its coverage and IoU against the
    true motion. D_i and M_i are made as stage 3 makes them (``masks_settings``:
    the preset's ``alignment`` and ``inconsistent_depth``)."""
    settings = {"alignment": "mode", "inconsistent_depth": "network", **(masks_settings or {})}
    log_dir = Path(log_dir)
    nets = {
        s: checkpoint.load_networks(weights_folder(log_dir / s), device)
        for s in ("teacher", "inconsistent", "final")
    }
    h, w = nets["final"].height, nets["final"].width
    test_set = load_test_set(data_path, SPLIT, h, w, frames=(0, -1))
    entries = test_set.dataset.entries
    indices = panel_indices(len(entries), frames)
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(test_set.dataset, indices), batch_size=1
    )
    stage2 = iter_depth(nets["inconsistent"], loader, "multi_frame", device=device)
    result = []
    for index, (batch, multi) in zip(indices, stage2, strict=True):
        d_c, d_i, manydepth, K3 = inconsistency.mask_inputs(
            nets["teacher"],
            batch,
            multi,
            device=device,
            inconsistent_depth=settings["inconsistent_depth"],
        )
        masks = depth_inconsistency_mask(d_i, d_c, K3, alignment=settings["alignment"])
        d_f = batch_depth(nets["final"], batch, "multi_frame", device=device)["depth"].cpu()
        gt = _to_size(test_set.gt_depths[index], (h, w))
        valid = gt > 0
        final = d_f[0, 0].double()
        error = torch.full((h, w), float("nan"), dtype=torch.float64)
        if valid.any():
            ratio = torch.median(gt[valid]) / torch.median(final[valid])
            error[valid] = (final[valid] * ratio - gt[valid]).abs() / gt[valid]
        tiles = {
            "M_i (stages 2, 1)": masks.inconsistent[0, 0].bool(),
            "ManyDepth's mask": manydepth[0, 0].bool(),
        }
        motion = None
        if test_set.dynamic_masks is not None:
            motion = _to_size(test_set.dynamic_masks[index], (h, w), torch.float32) > 0.5
            tiles["true motion"] = motion
        folder, frame, _side = entries[index]
        result.append(
            {
                "name": f"{Path(folder).name} {frame}",
                "index": index,
                "image": batch[("color", 0, 0)][0].cpu(),
                "gt": scale_align(gt[None, None], d_c.double(), "median")[0, 0],
                "depths": {
                    "D_c (teacher, stage 1)": d_c[0, 0],
                    "D_i* (stage 2)": masks.aligned[0, 0],
                    "final (stage 4)": scale_align(d_f, d_c, settings["alignment"])[0, 0],
                },
                "error": error,
                "masks": tiles,
                "mask_stats": {k: mask_stats(m, motion) for k, m in tiles.items()},
            }
        )
    return result


def write_figures(log_dir, data_path, device, masks_settings: dict | None = None) -> list[str]:
    """``figures/test_frames.png``: :func:`panel_frames` drawn by
    :func:`mfdgeo.engine.run_log.plot_frames`."""
    frames = panel_frames(log_dir, data_path, device, masks_settings)
    path = plot_frames(frames, Path(log_dir) / "figures" / PANEL_FILE)
    return [str(path)]


@torch.no_grad()
def cost_volume_use(log_dir, data_path, stage: str, test_sets: dict, device) -> dict:
    """How much a multi-frame network's depth rests on its cost volume on the
    test split: :func:`depth_change` when the volume is zeroed (ManyDepth's
    --zero_cost_volume). A network that ignores its cost volume changes by ~0."""
    nets = checkpoint.load_networks(weights_folder(Path(log_dir) / stage), device)
    key = (nets.height, nets.width)
    if key not in test_sets:
        test_sets[key] = load_test_set(data_path, SPLIT, *key, frames=(0, -1))
    test_set = test_sets[key]
    depth, _ = predict(nets, test_set.dataset, device=device, progress=False)
    zeroed, _ = predict(
        nets, test_set.dataset, mode="zero_cost_volume", device=device, progress=False
    )
    return depth_change(test_set, depth, zeroed)


def _row(label: str, results: dict, prefix: str, names=METRIC_NAMES) -> str:
    values = [results.get(prefix + n) for n in names]
    cells = " | ".join("-" if v is None else f"{v:.3f}" for v in values)
    return f"| {label} | {cells} |"


HEADERS = {
    "abs_rel": "AbsRel",
    "sq_rel": "SqRel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "δ<1.25",
    "a2": "δ<1.25²",
    "a3": "δ<1.25³",
}


def _table(rows: list[str], names=METRIC_NAMES, first: str = "network") -> list[str]:
    header = f"| {first} | " + " | ".join(HEADERS[n] for n in names) + " |"
    return [header, "|" + "---|" * (len(names) + 1), *rows]


def report_markdown(report: dict) -> str:
    """The paper-style tables of ``report`` (report.json's content)."""
    networks = ["constant_depth"] + list(evaluated_networks(report["schedule"]))
    lines = [f"# mfdgeo pipeline report: preset {report['preset']}", ""]
    if report["preset"] == "demo":
        lines += [DEMO_NOTE, ""]
    p = report["preset_definition"]
    steps = ", ".join(f"{k} {v}" for k, v in p["steps"].items() if k in p["stages"])
    lines += [
        f"Schedule: {p['width']}x{p['height']}, batch {p['batch_size']}, "
        f"{p['num_depth_bins']} depth bins, steps: {steps}.",
        "",
        f"Initialisation: {report['initialisation']}",
        "",
        "Constant depth: a map of ones, median-scaled like every network: what a network "
        "must beat. Every network is median-scaled over the whole image (the Eigen protocol); "
        "static and dynamic regions are then scored with that scale, so a moving car put at "
        "the wrong depth relative to its surroundings counts (Table 4's metric). The last table "
        "scales each dynamic region on its own, which cancels exactly that error.",
        "",
    ]
    for prefix, title in REPORT_REGIONS:
        test = report["final"].get(prefix + "images")
        if test is None:
            continue
        lines += [f"## Test split, {title} ({test} images)", ""]
        rows = [_row(network_label(k), report[k], prefix) for k in networks]
        lines += [*_table(rows), ""]
    lines += mask_quality_lines(report)
    use = report.get("cost_volume_use") or {}
    if use:
        lines += [
            "## Use of the cost volume (test split)",
            "",
            "Relative change of a multi-frame network's depth when its cost volume is "
            "zeroed, |D_zeroed / D - 1| over pixels: ~0 means the network ignores it.",
            "",
            "| stage | static, median | static, mean | dynamic, median | dynamic, mean |",
            "|---|---|---|---|---|",
        ]
        for stage, u in use.items():
            cells = [
                u[k] for k in ("static_median", "static_mean", "dynamic_median", "dynamic_mean")
            ]
            lines.append(f"| {stage} | " + " | ".join(_percent(v) for v in cells) + " |")
        lines.append("")
    lines += against_teacher_lines(report)
    if report.get("ablation"):
        rows = []
        for key, row in report["ablation"].items():
            cells = [_mean_error(row["mean"][n], row["standard_error"][n]) for n in TABLE4]
            rows.append(f"| {TABLE4_ROWS[key]} | {len(row['seeds'])} | " + " | ".join(cells) + " |")
        lines += [
            "## Table 4 analogue: dynamic regions of the test split",
            "",
            "Mean over seeds ± its standard error (standard deviation over seeds / √n; one "
            "seed: none). Every row starts from the stage-1 teacher and the stage-2 pose net "
            "and trains for the same steps.",
            "",
            "| method | seeds | " + " | ".join(HEADERS[n] for n in TABLE4) + " |",
            "|" + "---|" * (len(TABLE4) + 2),
            *rows,
            "",
        ]
        holds = "holds" if report["paper_order_holds"] else "does not hold"
        lines += [
            f"Order of dynamic AbsRel (lower first): {report['ablation_order']}. The "
            f"paper's order (ManyDepth ≥ baseline > + M_i > + M_i + M_r) {holds} for the "
            "means.",
            "",
        ]
        lines += [
            "| step | AbsRel gained | combined standard error | real (beyond 2×) |",
            "|---|---|---|---|",
        ]
        for e in report.get("ablation_effects", []):
            lines.append(
                f"| {TABLE4_ROWS[e['from']]} → {TABLE4_ROWS[e['to']]} | "
                f"{e['improvement']:+.3f} | {_cell(e['combined_standard_error'])} | "
                f"{'yes' if e['real'] else 'no'} |"
            )
        lines.append("")
    lines += figure_lines(report)
    lines += ["## Stage times", "", "| stage | seconds |", "|---|---|"]
    for stage, seconds in report["stage_seconds"].items():
        resumed = " (resumed)" if stage in report["resumed"] else ""
        lines.append(f"| {stage}{resumed} | {seconds:.0f} |")
    total = sum(report["stage_seconds"].values())
    lines += [
        f"| total | {total:.0f} |",
        "",
        f"Report and figures: {report['report_seconds']:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def against_teacher_lines(report: dict) -> list[str]:
    """Markdown of :func:`against_teacher`: does each multi-frame run beat
    the single-frame teacher it trained beside, and does it use its cost
    volume?"""
    rows = report.get("against_teacher") or {}
    if not rows:
        return []
    lines = [
        "## Each multi-frame network against its own teacher (test split)",
        "",
        "AbsRel of the multi-frame network and of the single-frame teacher trained beside it; "
        "static ratio: the multi-frame network's static AbsRel over its teacher's (below 1: "
        "the frames help); cost volume: its static depth's median change when the cost "
        "volume is zeroed.",
        "",
        "| run | full | teacher, full | static | teacher, static | static ratio | cost volume |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in rows.items():
        cells = [r[k] for k in ("abs_rel", "teacher_abs_rel", "static_abs_rel")]
        cells += [r["teacher_static_abs_rel"], r["static_ratio"]]
        lines.append(
            f"| {network_label(key)} | "
            + " | ".join(f"{v:.3f}" for v in cells)
            + f" | {_percent(r['cost_volume_static_median'])} |"
        )
    return [*lines, ""]


FIGURE_CAPTIONS = {
    PANEL_FILE: (
        "Test frames",
        "Each row a test frame: the image; the ground truth, the teacher's D_c, the "
        "inconsistent network's D_i* and the final network's depth on D_c's colour scale "
        "(one colour bar, 1 / depth); the final depth's AbsRel error (median-scaled to the "
        "ground truth); M_i, ManyDepth's mask and the true motion, each with its coverage and "
        "its IoU against the true motion.",
    ),
    "learning_curves.png": (
        "Learning curves",
        "The training loss and its terms (metrics.jsonl's training lines, log scale) of each "
        "training stage, beside the validation AbsRel on the val split (full image, dynamic "
        "regions).",
    ),
}


def figure_lines(report: dict) -> list[str]:
    """Markdown that embeds each of ``report["figures"]`` (links relative to
    report.md, which lies beside figures/) and says where its file is."""
    lines = ["## Figures", ""] if report.get("figures") else []
    for figure in report.get("figures", []):
        name = Path(figure).name
        title, caption = FIGURE_CAPTIONS.get(name, (Path(name).stem, ""))
        lines += [
            f"### {title}",
            "",
            f"![{title}](figures/{name})",
            "",
            f"{caption} File: `{figure}`.".strip(),
            "",
        ]
    return lines


REPORT_REGIONS = (
    ("", "full image"),
    ("static_", "static regions (image-scaled)"),
    ("dynamic_", "dynamic regions (image-scaled, Table 4's metric)"),
    ("dynamic_region_scaled_", "dynamic regions, each scaled on its own"),
)


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def mask_quality_lines(report: dict) -> list[str]:
    """Markdown of M_i's and ManyDepth's mask quality on the training frames,
    by kind of motion, beside the oracle ceiling."""
    quality, oracle = report["mask_quality"], report.get("oracle")
    lines = [
        "## Mask quality on the training frames (pooled over pixels, against the true motion)",
        "",
    ]
    rows = [
        ("M_i (stage 3)", quality["mi"]),
        ("ManyDepth's inconsistency mask", quality["manydepth"]),
    ]
    if oracle:
        alignment = next(k for k in oracle if k != "frames")
        rows.append((f"ceiling: M_i of ideal depths ({alignment} alignment)", oracle[alignment]))
        for other in (k for k in oracle if k not in ("frames", alignment)):
            rows.append((f"ceiling with the {other} alignment", oracle[other]))
    kinds = motion_truth.MOVING_KINDS
    by_kind = all("by_kind" in q for _, q in rows)
    header = "| mask | precision | recall | IoU |"
    if by_kind:
        header += "".join(f" {k} recall | {k} IoU |" for k in kinds)
    lines += [header, "|" + "---|" * (header.count("|") - 1)]
    for label, q in rows:
        cells = [q["precision"], q["recall"], q["iou"]]
        if by_kind:
            cells += [q["by_kind"][k][m] for k in kinds for m in ("recall", "iou")]
        lines.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in cells) + " |")
    lines.append("")
    if by_kind:
        pixels = ", ".join(f"{k} {quality['mi']['by_kind'][k]['pixels']}" for k in kinds)
        lines += [
            f"Moving pixels by kind: {pixels}. A kind's precision and IoU count the "
            "false positives of all static pixels.",
            "",
        ]
    if oracle:
        a = next(k for k in oracle if k != "frames")
        lines += [
            f"The ceiling applies this project's M_i to the ideal matcher's D_i against "
            f"the true depth on {oracle['frames']} frames; M_g costs it "
            f"{oracle[a]['ground_recall_loss']:.3f} of recall.",
            "",
        ]
    return lines


TABLE4 = ("abs_rel", "rmse", "rmse_log", "a1", "a2")
TABLE4_ROWS = {
    "manydepth": "ManyDepth",
    "baseline": "Baseline",
    "mi": "Baseline + M_i",
    "final": "Baseline + M_i + M_r",
}


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _mean_error(mean: float, error: float | None) -> str:
    return f"{mean:.3f}" if error is None else f"{mean:.3f} ± {error:.3f}"


def standard_error(values) -> float | None:
    """The standard error of the mean of ``values``: their standard deviation
    (n - 1) over sqrt(n); None for a single value."""
    if len(values) < 2:
        return None
    return float(np.std(values, ddof=1) / math.sqrt(len(values)))


def ablation(report: dict) -> dict:
    """The Table-4 rows in dynamic regions, over the seeds each ran with:
    {row: {"seeds": [report keys], "mean": {metric: v}, "standard_error":
    {metric: :func:`standard_error` or None}}}; empty unless all four rows ran."""
    if not all(key in report for key in TABLE4_ROWS):
        return {}
    rows = {}
    for key in TABLE4_ROWS:
        runs = [k for k in report if k == key or k.startswith(key + SEED_SUFFIX)]
        values = {n: [report[k]["dynamic_" + n] for k in runs] for n in TABLE4}
        rows[key] = {
            "seeds": runs,
            "mean": {n: float(np.mean(v)) for n, v in values.items()},
            "standard_error": {n: standard_error(v) for n, v in values.items()},
        }
    return rows


def add_ablation(report: dict) -> None:
    """Adds ``ablation`` (:func:`ablation`) and, when it ran, its order by
    mean dynamic AbsRel, whether that is the paper's, and whether each step
    of it is real (:func:`ablation_effects`)."""
    report["ablation"] = ablation(report)
    if report["ablation"]:
        means = {k: row["mean"]["abs_rel"] for k, row in report["ablation"].items()}
        report["ablation_order"] = " < ".join(
            f"{TABLE4_ROWS[k]} ({v:.3f})" for k, v in sorted(means.items(), key=lambda kv: kv[1])
        )
        # The paper: ManyDepth >= baseline > +M_i > +M_i+M_r (dynamic AbsRel, means here).
        report["paper_order_holds"] = bool(
            means["manydepth"] >= means["baseline"] > means["mi"] > means["final"]
        )
        report["ablation_effects"] = ablation_effects(report["ablation"])
        report["paper_order_real"] = bool(
            report["paper_order_holds"] and all(e["real"] for e in report["ablation_effects"])
        )


def ablation_effects(rows: dict) -> list[dict]:
    """Each step of the paper's order (ManyDepth -> baseline -> + M_i ->
    + M_i + M_r) in dynamic AbsRel: the improvement (the earlier row's mean
    less the later's), the combined standard error of the two means
    (sqrt(se_a^2 + se_b^2); None where a row has one seed) and whether the
    effect is real: an improvement or a loss beyond twice that error (never
    without one)."""
    order = ("manydepth", "baseline", "mi", "final")
    effects = []
    for before, after in zip(order, order[1:], strict=False):
        gain = rows[before]["mean"]["abs_rel"] - rows[after]["mean"]["abs_rel"]
        errors = [rows[k]["standard_error"]["abs_rel"] for k in (before, after)]
        combined = None if None in errors else math.hypot(*errors)
        effects.append(
            {
                "from": before,
                "to": after,
                "improvement": gain,
                "combined_standard_error": combined,
                "real": combined is not None and abs(gain) > 2 * combined,
            }
        )
    return effects


def against_teacher(report: dict) -> dict:
    """Each Table-4 run's multi-frame network beside its own teacher on the
    test split: {run: {abs_rel, teacher_abs_rel, static_abs_rel,
    teacher_static_abs_rel, static_ratio (multi-frame / teacher; the
    multi-frame method earns its frames below 1), cost_volume_static_median}}."""
    rows = {}
    for key in report:
        base, suffix, seed = key.partition(SEED_SUFFIX)
        teacher = base + TEACHER_SUFFIX + suffix + seed
        if base not in TABLE4_STAGES or teacher not in report:
            continue
        mine, theirs = report[key], report[teacher]
        use = (report.get("cost_volume_use") or {}).get(key, {})
        rows[key] = {
            "abs_rel": mine["abs_rel"],
            "teacher_abs_rel": theirs["abs_rel"],
            "static_abs_rel": mine["static_abs_rel"],
            "teacher_static_abs_rel": theirs["static_abs_rel"],
            "static_ratio": mine["static_abs_rel"] / theirs["static_abs_rel"],
            "cost_volume_static_median": use.get("static_median"),
        }
    return rows


def _stage_metrics(log_dir, markers: dict, key: str):
    """(training stage, the lines of its metrics.jsonl that hold ``key``) for
    each training stage of ``markers`` that has a log."""
    for stage in markers:
        path = Path(log_dir) / stage / "metrics.jsonl"
        if base_stage(stage) in TRAINING_STAGES and path.is_file():
            yield stage, [line for line in read_metrics(path) if key in line]


def learning_curves(log_dir, markers: dict) -> dict:
    """{training stage: [{"step", "val/abs_rel", "val/dynamic_abs_rel", ...}]}
    from each run's metrics.jsonl (its validation lines)."""
    curves = {}
    keep = ("val/abs_rel", "val/static_abs_rel", "val/dynamic_abs_rel", "val/a1")
    for stage, lines in _stage_metrics(log_dir, markers, "val/abs_rel"):
        points = [
            {"step": line["step"], **{k: line[k] for k in keep if k in line}} for line in lines
        ]
        if points:
            curves[stage] = points
    return curves


# The step's terms that are not loss terms (metrics.jsonl's training lines).
NOT_LOSS_TERMS = ("lr", "min_depth_bin", "max_depth_bin", "samples_per_s", "skipped_steps")


def training_curves(log_dir, markers: dict) -> dict:
    """{training stage: [{"step", "loss", <term>: v, ...}]} from each run's
    metrics.jsonl (its training lines: those with "loss"), without the
    terms that are not loss terms and those that are 0 on every line (the
    teacher recipe's multi-frame terms)."""
    curves = {}
    for stage, lines in _stage_metrics(log_dir, markers, "loss"):
        terms = [
            k
            for k in dict.fromkeys(k for line in lines for k in line)
            if k not in ("step", "epoch", "time", *NOT_LOSS_TERMS)
            and "/" not in k
            and any(line.get(k) for line in lines)
        ]
        points = [
            {"step": line["step"], **{k: line[k] for k in terms if k in line}} for line in lines
        ]
        if points:
            curves[stage] = points
    return curves


def plot_learning_curves(curves: dict, log_dir, training: dict | None = None) -> str:
    """figures/learning_curves.png: the training loss and its terms, one
    panel per training stage (``training``: :func:`training_curves`; a
    stage's seeds dashed in its panel), beside val AbsRel (full image,
    dynamic regions) against the step, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    training = training or {}
    train_bases = list(dict.fromkeys(base_stage(stage) for stage in training))
    panels = (("val/abs_rel", "full image"), ("val/dynamic_abs_rel", "dynamic regions"))
    count = len(train_bases) + len(panels)
    figure, axes = plt.subplots(1, count, figsize=(3.6 * count, 3.4), squeeze=False)
    axes = list(axes[0])
    for axis, base in zip(axes, train_bases, strict=False):
        for stage, points in training.items():
            if base_stage(stage) != base:
                continue
            style = "--" if SEED_SUFFIX in stage else "-"
            terms = [k for k in dict.fromkeys(k for p in points for k in p) if k != "step"]
            for i, term in enumerate(terms):
                xs = [p["step"] for p in points if p.get(term, 0) > 0]
                ys = [p[term] for p in points if p.get(term, 0) > 0]
                if xs:
                    label = term if style == "-" else None
                    axis.plot(xs, ys, style, color=f"C{i % 10}", lw=1, label=label)
        axis.set_yscale("log")
        axis.set_title(f"train loss terms, {base}", fontsize=9)
        axis.set_xlabel("step")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=6)
    bases = list(dict.fromkeys(base_stage(stage) for stage in curves))
    for axis, (key, title) in zip(axes[len(train_bases) :], panels, strict=True):
        for stage, points in curves.items():
            xs = [p["step"] for p in points if key in p]
            if xs:  # a stage's seeds share its colour, dashed
                style = "--" if SEED_SUFFIX in stage else "-"
                colour = f"C{bases.index(base_stage(stage)) % 10}"
                axis.plot(
                    xs,
                    [p[key] for p in points if key in p],
                    style,
                    marker=".",
                    color=colour,
                    label=stage,
                )
        axis.set_title(f"val AbsRel, {title}", fontsize=9)
        axis.set_xlabel("step")
        axis.grid(alpha=0.3)
    if axes[-1].get_legend_handles_labels()[0]:
        axes[-1].legend(fontsize=7)
    figure.tight_layout()
    path = Path(log_dir) / "figures" / "learning_curves.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda handle: figure.savefig(handle, format="png", dpi=100))
    plt.close(figure)
    return str(path)


def oracle_ceiling(data_path, alignment: str = "mode") -> dict | None:
    """M_i of ideal depths on the training frames (benchmarks/mask_oracle.py):
    {alignment: pooled quality, by kind, without M_g}, the chosen alignment
    first; None for data without instance masks."""
    entries = read_split(Path(data_path) / "splits" / SPLIT / "train_files.txt")
    if not entries or not all(motion_truth.has_instances(data_path, f) for f, _, _ in entries):
        return None
    print("-> the mask's ceiling: M_i of ideal depths on the training frames")
    order = (alignment, *(a for a in ("mode", "median") if a != alignment))
    result = motion_truth.oracle_quality(data_path, entries, order)
    keep = ("precision", "recall", "iou", "by_kind", "without_ground", "ground_recall_loss")
    return {"frames": result["frames"], **{a: {k: result[a][k] for k in keep} for a in order}}


def write_report(log_dir, data_path, preset: dict, markers: dict, data: dict, device) -> dict:
    log_dir = Path(log_dir)
    start = time.perf_counter()
    test_sets = {}
    report = {"preset": preset["name"]}
    for key, (stage, mode) in evaluated_networks(markers).items():
        print(f"-> evaluating {key} ({stage}, {mode}) on the test split")
        report[key] = evaluate_stage(log_dir, data_path, stage, mode, test_sets, device)
    report["constant_depth"] = constant_depth(next(iter(test_sets.values())))
    quality = _read_json(log_dir / "masks" / inconsistency.QUALITY)
    if quality is None:
        raise FileNotFoundError(f"missing {log_dir / 'masks' / inconsistency.QUALITY}")
    keep = ("precision", "recall", "iou", "by_kind")
    report["mask_quality"] = {
        k: {m: quality[k][m] for m in keep if m in quality[k]} for k in ("mi", "manydepth")
    }
    alignment = preset.get("masks", {}).get("alignment", "mode")
    report["oracle"] = oracle_ceiling(data_path, alignment)
    report["cost_volume_use"] = {
        stage: cost_volume_use(log_dir, data_path, stage, test_sets, device)
        for stage in markers
        if base_stage(stage) in TRAINING_STAGES and base_stage(stage) != "teacher"
    }
    report["stage_seconds"] = {"data": data["seconds"]}
    report["stage_seconds"].update({s: m["seconds"] for s, m in markers.items()})
    report["resumed"] = [s for s, m in markers.items() if m.get("resumed")]
    report["schedule"] = {s: m["schedule"] for s, m in markers.items()}
    report["preset_definition"] = preset
    report["initialisation"] = INITIALISATION
    report["weights"] = {s: m["output"] for s, m in markers.items()}
    report["data"] = data
    report["against_teacher"] = against_teacher(report)
    add_ablation(report)
    report["learning_curves"] = learning_curves(log_dir, markers)
    report["training_curves"] = training_curves(log_dir, markers)
    report["figures"] = write_figures(log_dir, data_path, device, preset.get("masks"))
    if report["learning_curves"] or report["training_curves"]:
        report["figures"].append(
            plot_learning_curves(
                report["learning_curves"], log_dir, training=report["training_curves"]
            )
        )
    report["report_seconds"] = time.perf_counter() - start
    _write_json(log_dir / "report.json", report)
    write_text_atomic(log_dir / "report.md", report_markdown(report))
    return report


# --- the pipeline ---------------------------------------------------------------


def run_pipeline(
    data_path,
    log_dir,
    preset="demo",
    *,
    steps_scale: float = 1.0,
    max_steps_per_stage: int | None = None,
    threads: int | None = None,
    num_workers: int = 0,
    device: str | None = None,
    precision: str = "float32",
) -> dict:
    """Runs the preset's stages (skipping finished ones), evaluates and
    writes the report; returns report.json's content. ``preset`` is a name
    of PRESETS or a dict of the same form."""
    preset = resolve_preset(preset, steps_scale, max_steps_per_stage)
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    threads = default_threads() if threads is None else threads
    system = {
        "threads": threads,
        "num_workers": num_workers,
        "device": device,
        "precision": precision,
    }
    data = ensure_data(data_path, log_dir, preset)
    markers = {}
    progress = StageProgress(preset)
    for k, stage in enumerate(preset["stages"], start=1):
        print(progress.line(k, stage), flush=True)
        started = time.time()
        markers[stage] = run_stage(stage, preset, data_path, log_dir, data["id"], system)
        progress.done(stage, markers[stage], started)
    device = resolve_device(device)
    return write_report(log_dir, data_path, preset, markers, data, device)


class StageProgress:
    """The pipeline's "stage k/N" lines with an overall ETA.

    The ETA is the elapsed time per training step so far (of the stages that
    this invocation ran, not those it skipped) times the training steps
    left. Steps are what a stage's time grows with, and stages of one preset
    share the resolution and batch, so one rate fits them to within ~30 %
    (demo, 2 cores: teacher 1.6 s, stage 2 1.5 s, stage 4 2.1 s a step).
    Stage 3 (masks) counts as no step: it is ~5 % of the demo's time. Before
    a step was timed there is no ETA."""

    def __init__(self, preset: dict):
        self.steps = {
            s: (0 if s == "masks" else int(preset["steps"][base_stage(s)]))
            for s in preset["stages"]
        }
        self.count = len(self.steps)
        self.left = dict(self.steps)
        self.seconds, self.timed_steps = 0.0, 0

    def eta(self) -> float | None:
        """Seconds left, or None before a training stage was timed."""
        if not self.timed_steps:
            return None
        return self.seconds / self.timed_steps * sum(self.left.values())

    def line(self, k: int, stage: str) -> str:
        steps = f" ({self.steps[stage]} steps)" if self.steps[stage] else ""
        eta = self.eta()
        if eta is None:
            when = "ETA after the first timed training stage"
        else:
            rate = self.seconds / self.timed_steps
            when = (
                f"ETA {_duration(eta)} for the {sum(self.left.values())} steps left "
                f"({rate:.2f} s a step so far)"
            )
        return f"== stage {k}/{self.count}: {stage}{steps}; {when}"

    def done(self, stage: str, marker: dict, started: float) -> None:
        """Counts a stage's time and steps unless it was finished before."""
        steps = self.left.pop(stage, 0)
        if marker.get("finished", 0) >= started and steps and not marker.get("resumed"):
            self.seconds += marker["seconds"]
            self.timed_steps += steps


def _duration(seconds: float) -> str:
    if seconds < 600:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def default_threads() -> int:
    """All cores when OpenMP's idle threads sleep (``OMP_WAIT_POLICY=PASSIVE``,
    which the command lines set unless the user chose a policy:
    :mod:`mfdgeo.cli.openmp`), else all cores but one. Measured on a
    2-core machine (ManyDepth's step at 192 x 64, B = 4,
    ``benchmarks/busy_machine.py``): with the passive policy 2 threads took
    0.80x the time of 1 on an idle machine and 1.34x with one competing
    process; with libgomp's default spinning, 2 threads took 3.4x their idle
    time there."""
    cores = os.cpu_count() or 1
    if os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE":
        return cores
    return max(1, cores - 1)
