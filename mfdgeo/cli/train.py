"""``python -m mfdgeo.cli.train`` (``mfdgeo-train``): trains one stage of the
paper's method (or ManyDepth's recipe); ``torchrun --nproc_per_node N -m
mfdgeo.cli.train ...`` for data parallelism. The options:
``mfdgeo/engine/options.py``; the training: ``mfdgeo/engine/trainer.py``.

An error ends the run with one line, ``python -m mfdgeo.cli.train: error:
<file or option>: <what>``, and exit code 2 for a file or an option that does
not fit, 1 for a failed run (a non-finite model, a full disk, any other
error), 128 + the signal's number after SIGINT / SIGTERM; the traceback goes
to the run's ``error.log``, or to the terminal with --debug."""

from __future__ import annotations

from mfdgeo.cli.openmp import passive_waiting_by_default
from mfdgeo.cli.runner import run_command
from mfdgeo.engine.config import parse_config

PROGRAM = "python -m mfdgeo.cli.train"


def main(argv=None) -> dict:
    passive_waiting_by_default()  # before torch starts its OpenMP runtime
    config = parse_config(argv)
    # Imported after parsing, so that --help and a bad option never import torch.
    from mfdgeo.engine.trainer import run_training

    return run_command(
        PROGRAM,
        lambda: run_training(config),
        debug=config.debug,
        traceback_to=lambda error: getattr(error, "traceback_file", None),
    )


if __name__ == "__main__":
    main()
