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

Every Table-4 row starts alike (:mod:`mfdgeo.tasks.stage_table`).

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

Every run then evaluates each stage's networks and writes ``L/report.json``,
``L/report.md`` and its figures (:mod:`mfdgeo.tasks.report`).

The stages are the rows of one table, :data:`mfdgeo.tasks.stage_table.STAGES`
(recipe, inputs, options, evaluated networks, Table-4 row).

``--steps_scale`` / ``--max_steps_per_stage`` shorten the schedules (tests,
smoke runs); ``--threads`` defaults to all cores (see
:func:`default_threads`).
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import shutil
import time
import uuid
from pathlib import Path

from mfdgeo.data import mask_store, scene_writer
from mfdgeo.data.mask_store import SUMMARY as MASKS_SUMMARY
from mfdgeo.engine import checkpoint
from mfdgeo.engine.config import TrainConfig
from mfdgeo.engine.device import resolve_device
from mfdgeo.engine.options import to_argv
from mfdgeo.engine.recipes import SCHEDULE, Recipe, get_recipe
from mfdgeo.engine.trainer import run_training
from mfdgeo.tasks import inconsistency
from mfdgeo.tasks.report import write_report
from mfdgeo.tasks.stage_table import (
    BY_NAME,
    PRESETS,
    SPLIT,
    base_stage,
    read_json,
    stage_row,
    stage_seed,
    weights_folder,
    write_json,
)

SPLIT_FILES = ("train_files.txt", "val_files.txt", "test_files.txt")
MARKER, STARTED = ".complete", ".started.json"
# The preset's settings every training stage's schedule takes as they are.
SCHEDULE_KEYS = (
    "height", "width", "batch_size", "num_depth_bins", "learning_rate", "num_val_images",
    "log_frequency",
)  # fmt: skip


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
    unknown = [s for s in preset["stages"] if base_stage(s) not in BY_NAME]
    if unknown or preset["stages"][:4] != ["teacher", "inconsistent", "masks", "final"]:
        raise ValueError(f"a preset's stages start with the paper's four, got {preset['stages']}")
    return preset


def stage_schedule(preset: dict, stage: str, train_lines: int) -> dict:
    """What a stage is run with, besides paths: compared on a rerun."""
    row = stage_row(stage)
    own = preset.get(row.preset_key, {}) if row.preset_key else {}
    if not row.trains:  # stage 3
        return {"height": preset["height"], "width": preset["width"], **own}
    steps = preset["steps"][row.name]
    per_epoch = max(1, train_lines // preset["batch_size"])
    epochs = max(1, math.ceil(steps / per_epoch))
    schedule = {
        "recipe": row.recipe,
        "steps": steps,
        "num_epochs": epochs,
        "scheduler_step_size": max(1, int(preset["lr_drop_fraction"] * epochs)),
        **{k: preset[k] for k in SCHEDULE_KEYS},
        "seed": stage_seed(stage, preset),
    }
    if preset.get("val_steps"):
        schedule["val_steps"] = preset["val_steps"]
    if freezes(get_recipe(schedule["recipe"])):
        schedule["freeze_teacher_step"] = max(1, int(preset["freeze_fraction"] * steps))
    # The ablation's switches, and stage 2's own options (its bins: D_i must
    # be able to say "much farther").
    schedule["options"] = {**row.options, **own}
    return schedule


def freezes(recipe: Recipe) -> bool:
    """The recipe freezes teacher or pose net by the schedule (its default
    --freeze_teacher_epoch is not -1): the pipeline freezes them at
    ``freeze_fraction`` of the steps instead, as ManyDepth at its epoch 15 of 20."""
    by_schedule = SCHEDULE in (recipe.teacher, recipe.pose)
    return by_schedule and recipe.defaults.get("freeze_teacher_epoch") != -1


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
    table4 = stage_row(stage).table4 is not None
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


def train_config(
    stage: str, schedule: dict, data_path, log_dir, system: dict, *, resume: bool = False
) -> TrainConfig:
    """The config of a training stage: :func:`train_options` through
    :meth:`TrainConfig.for_recipe`, the config its :func:`train_argv` (with
    ``--resume`` when ``resume``) parses to; ValueError naming the option
    for a problem."""
    options = train_options(stage, schedule, data_path, log_dir, system)
    return TrainConfig.for_recipe(options.pop("recipe"), **options, resume=resume)


def train_main(config: TrainConfig) -> dict:
    """Trains a stage from its config, in this process."""
    return run_training(config)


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
    print(mask_store.storage_report(summary))
    return summary


# --- markers --------------------------------------------------------------------


def split_digest(data_path) -> str:
    """sha256 of the split files: the identity of the data the stages read."""
    digest = hashlib.sha256()
    for name in SPLIT_FILES:
        digest.update((Path(data_path) / "splits" / SPLIT / name).read_bytes())
    return digest.hexdigest()


def stage_inputs(log_dir, stage: str, data_id: str) -> dict:
    """{"data": ..., input stage: its marker's id} of ``stage``."""
    inputs = {"data": data_id}
    for name in stage_row(stage).inputs:
        marker = read_json(Path(log_dir) / name / MARKER)
        inputs[name] = None if marker is None else marker.get("id")
    return inputs


def stage_status(folder: Path, wanted: dict) -> str:
    """ "complete", "resume" (interrupted, same schedule and inputs), "fresh"
    (nothing, or made from other inputs, or its marker deleted) or
    "conflict" (made or started with another schedule or other data)."""
    marker = read_json(folder / MARKER)
    started = read_json(folder / STARTED)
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
    previous = read_json(record_path)
    if not generated and previous is not None and previous.get("id") == data_id:
        return previous
    record = {
        "id": data_id,
        "seconds": seconds,
        "generated": generated,
        "data_path": str(data_path),
        "generator": preset["data"] if generated else None,
        # The generator's motion statistics (moving share per frame, speeds by kind).
        "motion": read_json(data_path / "motion.json"),
    }
    if not generated:
        print(f"-> data: using {data_path / 'splits' / SPLIT}")
    log_dir.mkdir(parents=True, exist_ok=True)
    write_json(record_path, record)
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
        marker = read_json(folder / MARKER)
        print(f"-> {stage}: finished before ({marker['seconds']:.0f} s), skipped")
        return marker
    status, resume, previous_seconds = _attempt(stage, folder, schedule.get("steps"), status)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(
        folder / STARTED,
        {**wanted, "attempt_started": time.time(), "previous_seconds": previous_seconds},
    )
    argv, seconds = run_work(stage, schedule, data_path, log_dir, system, resume=resume)
    seconds += previous_seconds
    outputs = str(weights_folder(folder) if stage_row(stage).trains else folder)
    marker = {
        **wanted,
        "id": uuid.uuid4().hex,
        "seconds": seconds,
        "resumed": status == "resume",
        "finished": time.time(),
        "output": outputs,
        "argv": argv,
    }
    write_json(folder / MARKER, marker)
    for name in (checkpoint.RESUME, checkpoint.PREVIOUS_RESUME):  # a finished run needs none
        (folder / name).unlink(missing_ok=True)
    print(f"-> {stage}: finished in {seconds:.0f} s")
    return marker


def _attempt(stage: str, folder: Path, steps: int | None, status: str) -> tuple[str, bool, float]:
    """(status, resume, previous seconds) of an unfinished stage's attempt:
    an interrupted one ("resume") continues, a training stage with
    ``--resume`` (``steps``: the schedule's), and counts the earlier
    attempt's work up to its last save; any other folder ("fresh") is
    emptied."""
    resume, previous_seconds = False, 0.0
    if status == "resume" and stage_row(stage).trains:
        step = _resume_step(folder)
        # At the last step but unmarked: its end (validation, weights) is redone.
        resume = step is not None and step <= steps
        status = "resume" if resume else "fresh"
    elif status == "resume":  # make_masks resumes, unless it had finished (marker deleted)
        summary = read_json(folder / MASKS_SUMMARY) or {}
        status = "fresh" if summary.get("complete") else "resume"
    if status == "resume":
        started = read_json(folder / STARTED)
        # An earlier attempt's work is counted up to its last save.
        saved = [p.stat().st_mtime for p in (folder / checkpoint.RESUME, folder) if p.exists()]
        previous_seconds = started.get("previous_seconds", 0.0) + max(
            0.0, max(saved) - started["attempt_started"]
        )
    elif folder.exists():
        print(f"-> {stage}: {folder} is not a finished stage of this schedule: starting it again")
        shutil.rmtree(folder)
    return status, resume, previous_seconds


def run_work(
    stage: str, schedule: dict, data_path, log_dir, system: dict, *, resume: bool = False
) -> tuple[list[str], float]:
    """Stage 3 or a training stage in this process: (the command line it
    records, its seconds)."""
    if not stage_row(stage).trains:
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
        train_main(train_config(stage, schedule, data_path, log_dir, system, resume=resume))
    return argv, time.perf_counter() - start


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
            s: (int(preset["steps"][base_stage(s)]) if stage_row(s).trains else 0)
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
