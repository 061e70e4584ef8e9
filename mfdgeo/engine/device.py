"""The device a run or a command runs on (``--device``), resolved once: the
options' checks, the trainer, the evaluation, prediction and stage 3 ask
here, without loading the networks."""

from __future__ import annotations

import torch


def resolve_device(name: str | None) -> str:
    """The device of a ``--device`` value: None -> "cuda" when torch sees a
    CUDA device, else "cpu"; ValueError for "cuda" without one."""
    if name is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda was requested but torch sees no CUDA device")
    return name
