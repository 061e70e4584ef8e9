"""``python -m mfdgeo.cli.train`` (``mfdgeo-train``): trains one stage of the
paper's method (or ManyDepth's recipe); ``torchrun --nproc_per_node N -m
mfdgeo.cli.train ...`` for data parallelism. The options:
``mfdgeo/engine/options.py``; the training: ``mfdgeo/engine/trainer.py``."""

from __future__ import annotations

from mfdgeo.cli.openmp import passive_waiting_by_default
from mfdgeo.engine.config import parse_config


def main(argv=None) -> dict:
    passive_waiting_by_default()  # before torch starts its OpenMP runtime
    config = parse_config(argv)
    # Imported after parsing, so that --help and a bad option never import torch.
    from mfdgeo.engine.trainer import run_training

    return run_training(config)


if __name__ == "__main__":
    main()
