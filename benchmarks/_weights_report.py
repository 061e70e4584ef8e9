"""The command line shared by the diagnosis scripts (pose_accuracy.py,
matching_ceiling.py): synthetic data, a run's weights folder, a split's
lines, and a table or one JSON object; an error is one line, exit 2."""

from __future__ import annotations

import argparse
import json

from mfdgeo.engine.checkpoint import load_networks


def weights_parser(
    prog: str, description: str, weights_help: str, weights_required: bool = True
) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--data_path", required=True, help="synthetic data (mfdgeo.cli.synthetic)")
    p.add_argument("--load_weights_folder", required=weights_required, help=weights_help)
    p.add_argument(
        "--lines",
        choices=["train", "val", "test"],
        default="val",
        help="which split file's frames (default: val)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def report_main(p: argparse.ArgumentParser, args, compute, table) -> dict:
    """Loads ``args.load_weights_folder`` (None where it is not given),
    prints ``compute(nets, progress)`` (with the folder's name) as JSON or
    ``table`` and returns it."""
    try:
        nets = args.load_weights_folder and load_networks(args.load_weights_folder)
        report = compute(nets, not args.json)
    except (FileNotFoundError, ValueError) as error:
        p.exit(2, f"{p.prog}: error: {error}\n")
    report = {"weights": args.load_weights_folder and str(args.load_weights_folder), **report}
    print(json.dumps(report, indent=1) if args.json else table(report))
    return report
