"""What happens around the training step, one concern per hook: the log,
validation, previews, checkpoints and signals. :meth:`Trainer.train
<mfdgeo.engine.trainer.Trainer.train>` runs the step and calls, in the
order of :func:`default_hooks`:

- ``after_step(trainer)`` after every step (``trainer.last`` holds its
  terms, ``trainer.step`` counts it);
- ``end_epoch(trainer)`` when an epoch's batches are done, before the epoch
  counter moves (the LR schedule has stepped and the resume file is written:
  a run resumed from it runs the ``end_epoch`` hooks again);
- ``new_epoch(trainer)`` once the counter has moved;
- ``end_train(trainer)`` when the run stops at --max_steps or --num_epochs;
- ``resume_step(trainer)`` once, when a run resumes from the resume file that
  a failing validation wrote: what ``after_step`` did not finish for that step.

Each cadence (every --log_frequency, --val_steps, --checkpoint_steps steps,
every --save_frequency epochs) lives in its hook.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys

import numpy as np
import torch

from mfdgeo.engine import checkpoint
from mfdgeo.engine.drawing import colorize_depth, colorize_mask
from mfdgeo.engine.networks import Networks, batch_depth


class Hook:
    def after_step(self, trainer) -> None:
        pass

    def end_epoch(self, trainer) -> None:
        pass

    def new_epoch(self, trainer) -> None:
        pass

    def end_train(self, trainer) -> None:
        pass

    def resume_step(self, trainer) -> None:
        pass


# Terms of the multi-frame network that a single-frame recipe's objective
# returns as 0: metrics.jsonl keeps them (its columns stay those of every
# recipe), TensorBoard leaves them out.
MULTI_FRAME_TERMS = ("photometric", "distillation", "smoothness")


class LogHook(Hook):
    """The step's terms every --log_frequency steps, and the first step's
    (TensorBoard without the multi-frame terms in a single-frame run)."""

    def after_step(self, trainer) -> None:
        if trainer.step % trainer.config.log_frequency == 0 or trainer.step == 1:
            skip = () if trainer.multi_frame else MULTI_FRAME_TERMS
            trainer.logger.log_scalars(
                trainer.step, trainer.last, epoch=trainer.epoch, tensorboard_skip=skip
            )


def validation_line(epoch: int, step: int, metrics: dict) -> str:
    """The epoch's one line on stderr: AbsRel of the full image, the static
    and the dynamic regions (those the validation measured)."""
    parts = [
        f"{label} {metrics[key]:.4f}"
        for key, label in (
            ("val/abs_rel", "AbsRel"),
            ("val/static_abs_rel", "static"),
            ("val/dynamic_abs_rel", "dynamic"),
        )
        if key in metrics
    ]
    return f"epoch {epoch} (step {step}) val: " + ", ".join(parts)


class ValidationHook(Hook):
    """Validation at every epoch's end, and every --val_steps steps and at the
    last step (but not at an epoch's last batch, which has its own)."""

    def _validate(self, trainer) -> dict:
        try:
            metrics = trainer.validate()
        except Exception as error:
            # The steps since the last checkpoint are kept (the model is checked
            # first); a resumed run validates and checkpoints this step again.
            trainer.step_hooks_pending = not trainer.epoch_trained
            try:
                trainer.checkpointer.save_resume()
            except checkpoint.NonFiniteError as broken:  # a broken model, not bad data
                raise broken from error
            raise
        broken = {k: v for k, v in metrics.items() if not math.isfinite(v)}
        if broken:
            name, value = next(iter(broken.items()))
            raise checkpoint.NonFiniteError(f"step {trainer.step}: validation's {name} is {value}")
        if metrics:
            trainer.logger.log_scalars(trainer.step, metrics, epoch=trainer.epoch)
        return metrics

    def after_step(self, trainer) -> None:
        every = trainer.config.val_steps
        stops = trainer.reached_max_steps()
        due = every and (trainer.step % every == 0 or stops)
        if due and (stops or trainer.batch_in_epoch < trainer.batches_per_epoch):
            self._validate(trainer)

    def end_epoch(self, trainer) -> None:
        metrics = self._validate(trainer)
        if metrics:  # tqdm.write: safe beside a progress bar
            trainer.logger.write_line(validation_line(trainer.epoch, trainer.step, metrics))

    def resume_step(self, trainer) -> None:
        self._validate(trainer)


class PreviewHook(Hook):
    """The epoch's panel: a fixed, un-augmented val frame (val frame
    :data:`PREVIEW_INDEX`, the same every epoch, read without any random
    draw, so the data order and every generator stay as they were: bitwise
    resume), or the last training sample for a run without a val split."""

    PREVIEW_INDEX = 0

    def end_epoch(self, trainer) -> None:
        if trainer.rank:
            return
        val = trainer.data.val if trainer.data else None
        if val is not None and len(val):
            batch = torch.utils.data.default_collate([val[self.PREVIEW_INDEX]])
            image = batch[("color", 0, 0)][0]
            depths, shown = self._val_frame(trainer, batch)
        elif trainer.preview is not None:
            image, depths, shown = self._last_sample(*trainer.preview)
        else:
            return
        trainer.logger.write_preview(trainer.epoch, image, depths, shown)
        images = {"preview/input": image}
        images.update({f"preview/depth/{k}": colorize_depth(v.cpu()) for k, v in depths.items()})
        images.update({f"preview/mask/{k}": colorize_mask(v.cpu()) for k, v in shown.items()})
        trainer.logger.log_images(trainer.step, images)

    @torch.no_grad()
    def _val_frame(self, trainer, batch: dict) -> tuple[dict, dict]:
        """(depths, masks) of the preview's val frame, the networks in eval
        mode as in validation (their modes are restored)."""
        nets, device = trainer.nets, trainer.device
        with evaluating(nets):
            teacher = batch_depth(nets, batch, "teacher", device=device)
            depths = {"teacher": teacher["depth"][0, 0].cpu()}
            masks = {}
            if trainer.multi_frame:
                offsets = trainer.val_offsets
                multi = batch_depth(nets, batch, "multi_frame", device=device, offsets=offsets)
                depths = {
                    "depth": multi["depth"][0, 0].cpu(),
                    **depths,
                    "lowest cost": multi["lowest_cost"][0, 0].cpu(),
                }
                masks["confident"] = multi["confidence"][0, 0].cpu().float() > 0.5
        motion = trainer.data.val_motion_masks
        if motion is not None:
            masks["motion (truth)"] = torch.as_tensor(np.asarray(motion[self.PREVIEW_INDEX]))
        return depths, masks

    @staticmethod
    def _last_sample(out, masks: dict) -> tuple:
        image = out.target[0].cpu()
        depths = {"teacher": out.teacher_depths[0][0, 0].detach()}
        if out.depths:
            depths = {
                "depth": out.depths[0][0, 0].detach(),
                **depths,
                "lowest cost": out.lowest_cost[0, 0],
            }
        return image, depths, {name: m[0, 0] for name, m in masks.items()}


class CheckpointHook(Hook):
    """Weights and the resume file: ``weights_step_{N}`` and the resume file
    every --checkpoint_steps steps; ``weights_{epoch}`` every --save_frequency
    epochs and at the last one; at --max_steps, ``weights_{epoch}`` and the
    resume file. (The trainer writes the resume file at every epoch's end,
    before validation.)"""

    def after_step(self, trainer) -> None:
        every = trainer.config.checkpoint_steps
        if every and trainer.step % every == 0:
            trainer.checkpointer.save_weights(checkpoint.step_weights_name(trainer.step))
            # An epoch's last batch: the trainer's own resume file follows.
            if trainer.batch_in_epoch < trainer.batches_per_epoch or trainer.reached_max_steps():
                trainer.checkpointer.save_resume()

    def resume_step(self, trainer) -> None:
        self.after_step(trainer)

    def end_epoch(self, trainer) -> None:
        config, done = trainer.config, trainer.epoch + 1
        if done % config.save_frequency == 0 or done == config.num_epochs:
            trainer.checkpointer.save_weights(checkpoint.epoch_weights_name(trainer.epoch))

    def end_train(self, trainer) -> None:
        if trainer.reached_max_steps():
            trainer.checkpointer.save_weights(checkpoint.epoch_weights_name(trainer.epoch))
            trainer.checkpointer.save_resume()


class Interrupted(Exception):
    """A run stopped by a signal after saving its resume file; a command line
    exits with 128 + ``signal_number``."""

    def __init__(self, signal_number: int):
        super().__init__(f"{signal.Signals(signal_number).name}: interrupted")
        self.signal_number = signal_number


class SignalHook(Hook):
    """SIGINT / SIGTERM: the step in progress finishes, the resume file is
    written, and the run stops with :class:`Interrupted` (a command line
    exits with 128 + the signal's number)."""

    def __init__(self):
        self.received = None
        self._previous = {}

    def _handle(self, signum, frame) -> None:
        self.received = signum

    def install(self) -> None:
        self._previous = {
            s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)
        }

    def uninstall(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def after_step(self, trainer) -> None:
        if self.received is None:
            return
        trainer.close_progress()
        trainer.checkpointer.save_resume()
        name = signal.Signals(self.received).name
        print(
            f"{name}: saved {trainer.run_dir / checkpoint.RESUME} at step {trainer.step}; "
            "continue with --resume",
            file=sys.stderr,
        )
        raise Interrupted(self.received)


@contextlib.contextmanager
def evaluating(nets: Networks):
    """``nets`` in eval mode, as in validation and the previews; their modes
    restored afterwards."""
    modes = {name: net.training for name, net in nets.modules().items()}
    nets.eval()
    try:
        yield
    finally:
        for name, net in nets.modules().items():
            net.train(modes[name])


def default_hooks() -> list[Hook]:
    """The hooks of every run, in the order they run."""
    return [LogHook(), ValidationHook(), PreviewHook(), CheckpointHook(), SignalHook()]
