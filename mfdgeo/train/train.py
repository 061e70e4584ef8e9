"""``python -m mfdgeo.train.train``: trains one stage of the paper's method (or
ManyDepth's recipe); ``torchrun --nproc_per_node N -m mfdgeo.train.train ...`` for
data parallelism. See ``mfdgeo/train/options.py`` for the options."""

from __future__ import annotations

import sys

from .options import parse_options
from .trainer import Trainer


def main(argv=None) -> dict:
    opt = parse_options(argv)
    try:
        trainer = Trainer(opt)
    except (FileNotFoundError, ValueError) as error:
        # Data or weights that do not fit: one line, before any training.
        print(f"python -m mfdgeo.train.train: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    return trainer.train()


if __name__ == "__main__":
    main()
