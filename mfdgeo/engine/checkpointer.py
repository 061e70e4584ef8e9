"""A run's files: its folder claimed (an earlier run is refused unless
--resume or --overwrite), its weights folders (ManyDepth's layout, through
:mod:`mfdgeo.engine.checkpoint`), and the resume file with everything a
resumed run needs to go on bitwise: networks, Adam, the LR schedule, the
position in the data, the bins' range, every random state, the options and
the train split's digest."""

from __future__ import annotations

import hashlib
import json
import shutil
import sys

from mfdgeo.engine import checkpoint
from mfdgeo.engine.config import describe_changes, resume_changes
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.io import write_text_atomic

# What a run folder's earlier run leaves that a new run would overwrite
# (--overwrite removes them; without it or --resume the folder is refused).
FINISHED_WORK = ("models", checkpoint.RESUME, checkpoint.PREVIOUS_RESUME)
EARLIER_RUN = (
    *FINISHED_WORK, checkpoint.RESUME_CHECKSUMS, checkpoint.RESUME + ".damaged", "metrics.jsonl",
    "error.log", "tensorboard",
)  # fmt: skip
# The trainer's position in the run, as the resume file keeps it.
POSITION = ("epoch", "step", "batch_in_epoch", "epoch_trained", "step_hooks_pending")


class Checkpointer:
    """Saves and restores ``trainer``'s run: its networks, optimiser and
    schedule, its position (:data:`POSITION`), generator and guard."""

    def __init__(self, trainer):
        self.trainer = trainer
        self.saved_at = None  # the position of the last resume file written or loaded
        self.saved_file = checkpoint.RESUME  # the resume file of the last good position

    @property
    def run_dir(self):
        return self.trainer.run_dir

    def _position(self) -> tuple:
        t = self.trainer
        return (t.epoch, t.step, t.epoch_trained, t.step_hooks_pending)

    def last_good(self) -> str:
        if self.saved_at is None:
            return "none yet"
        return f"{self.run_dir / self.saved_file}, step {self.saved_at[1]}"

    # --- the run folder -----------------------------------------------------------

    def claim_run_folder(self) -> None:
        """Refuses a folder that holds an earlier run's weights or resume file,
        unless --resume continues it or --overwrite removes it (said aloud)."""
        opt = self.trainer.config
        if opt.resume or self.trainer.rank:
            return
        found = [name for name in FINISHED_WORK if (self.run_dir / name).exists()]
        if not found:
            return
        if not opt.overwrite:
            raise ValueError(
                f"--model_name {opt.model_name}: {self.run_dir} already holds a run "
                f"({', '.join(found)}); --resume continues it, --overwrite replaces it, or give "
                "another --model_name"
            )
        for name in EARLIER_RUN:
            path = self.run_dir / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
        print(
            f"overwrite: removed the earlier run's {', '.join(found)} from {self.run_dir}",
            file=sys.stderr,
        )

    # --- weights folders ----------------------------------------------------------

    def save_weights(self, name: str) -> None:
        """ManyDepth's layout under models/: ``weights_{epoch}`` at the end of
        an epoch (or at --max_steps), ``weights_step_{step}`` every
        --checkpoint_steps."""
        t = self.trainer
        t.guard.require_finite(t.step)
        if t.rank:
            return
        models = self.run_dir / "models"
        optimizer = t.optimizer if t.config.save_optimizer else None
        checkpoint.save_weights(models / name, t.nets, t.options, optimizer)
        keep = t.config.keep_step_checkpoints
        if keep is not None and name.startswith(checkpoint.STEP_PREFIX):
            folders = checkpoint.numbered_folders(models, checkpoint.STEP_PREFIX)
            for step in sorted(folders)[:-keep]:
                shutil.rmtree(folders[step], ignore_errors=True)

    # --- the resume file ----------------------------------------------------------

    def resume_state(self) -> dict:
        t = self.trainer
        return {
            "models": {name: net.state_dict() for name, net in t.nets.modules().items()},
            "optimizer": t.optimizer.state_dict(),
            "scheduler": t.scheduler.state_dict(),
            **{name: getattr(t, name) for name in POSITION},
            "depth_range": t.nets.bins.state_dict(),
            "rng": checkpoint.capture_rng(t.generator, t.seed),
            "skipped_steps": t.guard.skipped_steps,
            "split_sha256": t.data.split_sha256 if t.data else None,
            "options": {k: v for k, v in t.options.items() if _plain(v)},
        }

    def save_resume(self) -> None:
        # Once per position: a second save would make resume.prev.pt a copy of resume.pt.
        t = self.trainer
        position = self._position()
        t.guard.require_finite(t.step)
        if t.rank == 0 and position != self.saved_at:
            checkpoint.save_resume(self.run_dir, self.resume_state())
            self.saved_file = checkpoint.RESUME
        self.saved_at = position

    def load_resume(self) -> None:
        t = self.trainer
        state = checkpoint.load_resume(self.run_dir)
        self._compare_split(state.get("split_sha256"))
        self._compare_options(state.get("options", {}))
        if state["loaded_from"] != checkpoint.RESUME and t.rank == 0:
            damaged = checkpoint.set_aside_damaged(self.run_dir)
            note = f"; the damaged file is now {damaged}" if damaged else ""
            print(
                f"resume: from {self.run_dir / state['loaded_from']} (step {state['step']}), the "
                f"previous resume file{note}",
                file=sys.stderr,
            )
        self.saved_file = state["loaded_from"]
        for name, net in t.nets.modules().items():
            net.load_state_dict(state["models"][name])
        t.optimizer.load_state_dict(state["optimizer"])
        t.scheduler.load_state_dict(state["scheduler"])
        set_learning_rate(t.scheduler, t.config.learning_rate, t.config.scheduler_step_size)
        for name in POSITION:  # the flags are False in files of before them
            setattr(t, name, state.get(name, False))
        self.saved_at = self._position()
        t.guard.skipped_steps = state.get("skipped_steps", 0)
        t.nets.bins.load_state_dict(state["depth_range"])
        # Lines a killed run logged after its resume file are logged again now,
        # and so is the validation of an epoch that resumes at its end.
        metrics = self.run_dir / "metrics.jsonl"
        if t.rank == 0 and metrics.is_file():
            kept = [line for line in read_metrics(metrics) if self._logged_before(line)]
            write_text_atomic(metrics, "".join(json.dumps(line) + "\n" for line in kept))
        checkpoint.restore_rng(state["rng"], t.generator)

    def _compare_split(self, saved: str | None) -> None:
        """A resumed run trains on the split it began with: the order of the
        samples, and which were trained on, are functions of its lines."""
        data = self.trainer.data
        current = data.split_sha256 if data else None
        if saved is None or current is None or saved == current:
            return  # a resume file of before the digest, or no data
        raise ValueError(
            f"--resume: {data.split_file} changed since the run began (SHA-256 {saved[:12]}... "
            f"then, {current[:12]}... now): restore it, or train on it as a new run (a new "
            "--model_name)"
        )

    def _logged_before(self, line: dict) -> bool:
        t = self.trainer
        step = line.get("step", 0)
        if t.epoch_trained and step == t.step:
            return not any(key.startswith("val/") for key in line)
        return step <= t.step

    def _compare_options(self, saved: dict) -> None:
        """A resume file continues the run it was written by: options that
        cannot change raise one ValueError naming them all; those that may
        (config.RESUMABLE) are applied, and said so."""
        fixed, applied = resume_changes(saved, self.trainer.config)
        if fixed:
            raise ValueError(
                f"--resume: {self.run_dir / checkpoint.RESUME} continues a run with other "
                f"options, which cannot change: {describe_changes(fixed)} (give the run's "
                "values, or a new --model_name for a new run)"
            )
        applied.pop("resume", None)
        if applied and self.trainer.rank == 0:
            print(f"resume: applying {describe_changes(applied)}", file=sys.stderr)

    def write_rank_digest(self) -> None:
        """Each rank writes a digest of its weights and its depth range, so that
        anyone can check that the ranks agree (they must, bitwise)."""
        t = self.trainer
        digest = hashlib.sha256()
        for _, net in sorted(t.nets.modules().items()):
            for key, value in sorted(net.state_dict().items()):
                digest.update(key.encode())
                digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        folder = self.run_dir / "ranks"
        folder.mkdir(parents=True, exist_ok=True)
        record = {
            "rank": t.rank,
            "step": t.step,
            "weights_sha256": digest.hexdigest(),
            "min_depth_bin": t.nets.bins.min_depth_bin,
            "max_depth_bin": t.nets.bins.max_depth_bin,
        }
        write_text_atomic(folder / f"rank{t.rank}.json", json.dumps(record))


def set_learning_rate(scheduler, learning_rate: float, step_size: int) -> None:
    """A changed --learning_rate or --scheduler_step_size on resume (the loaded
    schedule holds the run's own): the rate StepLR would have reached by the
    epoch it resumes at, multiplied as StepLR multiplies, set in the optimiser
    and, through the scheduler's public state-dict interface, in the schedule.
    Unchanged options leave the loaded rate alone, to the last bit."""
    if (scheduler.base_lrs[0], scheduler.step_size) == (learning_rate, step_size):
        return
    groups = scheduler.optimizer.param_groups
    rate = learning_rate
    for _ in range(scheduler.last_epoch // step_size):
        rate *= scheduler.gamma
    for group in groups:
        group["initial_lr"], group["lr"] = learning_rate, rate
    state = scheduler.state_dict()
    state.update(step_size=step_size, base_lrs=[learning_rate] * len(groups))
    state["_last_lr"] = [rate] * len(groups)
    scheduler.load_state_dict(state)


def _plain(value) -> bool:
    return value is None or isinstance(value, (bool, int, float, str, list, tuple))
