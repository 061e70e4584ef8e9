"""``python -m mfdgeo.cli.pipeline --data_path D --log_dir L --preset {demo,full}``
(``mfdgeo-pipeline``; ``make demo``, ``make reproduce``): the paper's four
stages in order, then the report. What each stage does, when a stage is
skipped or resumed, and what the report holds: :mod:`mfdgeo.tasks.stages`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mfdgeo.cli.openmp import passive_waiting_by_default

if __name__ == "__main__":  # before stages imports torch, which starts OpenMP
    passive_waiting_by_default()

from mfdgeo.tasks.stages import DEMO_NOTE, PRESETS, default_threads, run_pipeline  # noqa: E402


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


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.steps_scale <= 0 or (
        args.max_steps_per_stage is not None and args.max_steps_per_stage < 1
    ):
        parser.error("--steps_scale must be > 0 and --max_steps_per_stage >= 1")
    start = time.perf_counter()
    try:
        report = run_pipeline(
            args.data_path,
            args.log_dir,
            args.preset,
            steps_scale=args.steps_scale,
            max_steps_per_stage=args.max_steps_per_stage,
            threads=args.threads,
            num_workers=args.num_workers,
            device=args.device,
            precision=args.precision,
        )
    except (RuntimeError, FileNotFoundError, ValueError) as error:
        parser.exit(1, f"{parser.prog}: error: {error}\n")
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
