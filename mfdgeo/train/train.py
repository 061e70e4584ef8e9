"""``python -m mfdgeo.train.train`` (``mfdgeo-train``): trains one stage of the
paper's method (or ManyDepth's recipe); ``torchrun --nproc_per_node N -m
mfdgeo.train.train ...`` for data parallelism. The options:
``mfdgeo/train/options.py``; the training: ``mfdgeo/train/trainer.py``."""

from __future__ import annotations

from .config import parse_config
from .trainer import run_training


def main(argv=None) -> dict:
    return run_training(parse_config(argv))


if __name__ == "__main__":
    main()
