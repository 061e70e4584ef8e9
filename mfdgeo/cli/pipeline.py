"""``python -m mfdgeo.cli.pipeline --data_path D --log_dir L --preset {demo,full}``
(``mfdgeo-pipeline``; ``make demo``, ``make reproduce``): the paper's four
stages in order, then the report. What each stage does, when a stage is
skipped or resumed: :mod:`mfdgeo.tasks.stages`; the stages' table:
:mod:`mfdgeo.tasks.stage_table`; what the report holds: :mod:`mfdgeo.tasks.report`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mfdgeo.cli.openmp import passive_waiting_by_default
from mfdgeo.cli.runner import is_bad_input, run_command

if __name__ == "__main__":  # before stages imports torch, which starts OpenMP
    passive_waiting_by_default()

from mfdgeo.tasks.report import DEMO_NOTE  # noqa: E402
from mfdgeo.tasks.stages import PRESETS, default_threads, run_pipeline  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mfdgeo.cli.pipeline",
        description="The paper's four stages (and, with --preset full, the ablation), then "
        "the report.",
    )
    p.add_argument("--data_path", required=True, help="synthetic data (generated if missing)")
    p.add_argument("--log_dir", required=True, help="stage folders, report and figures")
    p.add_argument("--preset", choices=sorted(PRESETS), default="demo")
    p.add_argument("--steps_scale", type=float, default=1.0, help="scales every stage's steps")
    p.add_argument("--max_steps_per_stage", type=int, default=None, help="caps them")
    p.add_argument(
        "--threads",
        type=int,
        default=default_threads(),
        help="torch threads (default: all cores, as OpenMP's idle threads sleep here; cores - 1 "
        "under another OMP_WAIT_POLICY)",
    )
    p.add_argument("--num_workers", type=int, default=0, help="data loader processes")
    p.add_argument("--device", choices=["cpu", "cuda"], default=None)
    p.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="the trainer's --precision (bfloat16 adds --channels_last)",
    )
    return p


def stage_bad_input(error: BaseException) -> bool:
    """Exit 2 for a file or an option of a training stage that does not fit,
    as that stage's own command line exits; any other error of a stage is a
    failed run (exit 1)."""
    return hasattr(error, "traceback_file") and is_bad_input(error)


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.steps_scale <= 0 or (
        args.max_steps_per_stage is not None and args.max_steps_per_stage < 1
    ):
        parser.error("--steps_scale must be > 0 and --max_steps_per_stage >= 1")
    start = time.perf_counter()
    report = run_command(
        parser.prog,
        lambda: run_pipeline(
            args.data_path,
            args.log_dir,
            args.preset,
            steps_scale=args.steps_scale,
            max_steps_per_stage=args.max_steps_per_stage,
            threads=args.threads,
            num_workers=args.num_workers,
            device=args.device,
            precision=args.precision,
        ),
        bad_input=stage_bad_input,
        # A training stage's error names its traceback (the stage's error.log).
        traceback_to=lambda error: getattr(error, "traceback_file", None),
    )
    log_dir = Path(args.log_dir)
    print()
    print((log_dir / "report.md").read_text())
    print(f"-> report: {log_dir / 'report.json'}, {log_dir / 'report.md'}")
    print("-> figures: " + ", ".join(report["figures"]))
    print(f"-> this run took {time.perf_counter() - start:.0f} s")
    if args.preset == "demo":
        print(DEMO_NOTE)
    sys.stdout.flush()
    return report


if __name__ == "__main__":
    main()
