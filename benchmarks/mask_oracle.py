"""The ceiling of the depth inconsistency mask on synthetic data: M_i of
ideal depths, from ground truth alone.

D_c is the true depth. D_i is what a perfect two-frame matcher would say
(the paper's Fig. 4): along each target ray, the depth whose projection into
frame -1 lands where the point really was then (static pixels: their true
depth; a moving car's: a wrong depth that explains its motion). The
project's own M_i (alpha 2, beta 0.85, the road plane fitted to D_c) is
applied to that pair and scored against the true motion, pooled over every
pixel of every frame, by kind of motion (same-direction, oncoming,
crossing), without M_g (what the ground band costs in recall), and for both
alignments of D_i to D_c (``mode``, the project's default, and the paper's
``median``).

``python -m benchmarks.mask_oracle --data_path data/full`` (``--json``: one
object whose top-level ``precision``, ``recall`` and ``iou`` are those of
``--alignment``, with ``by_kind`` beside them and every alignment under
``alignments``). Needs data from ``mfdgeo.cli.synthetic`` (instance masks and
objects.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mfdgeo.data.kitti import read_split
from mfdgeo.data.motion_truth import MOVING_KINDS, has_instances, oracle_quality
from mfdgeo.masks import ALIGNMENTS


def run(
    data_path, split="synthetic", lines="train", every=1, alignment="mode", progress=True
) -> dict:
    path = Path(data_path) / "splits" / split / f"{lines}_files.txt"
    if not path.is_file():
        raise FileNotFoundError(f"--data_path: no split file {path}")
    entries = read_split(path)[::every]
    missing = sorted({f for f, _, _ in entries if not has_instances(data_path, f)})
    if missing:
        raise FileNotFoundError(
            f"--data_path: {Path(data_path) / missing[0]} has no objects.json (data written "
            "before the generator wrote instance masks: generate it again)"
        )
    others = [a for a in ALIGNMENTS if a != alignment]
    result = oracle_quality(data_path, entries, (alignment, *others), progress=progress)
    chosen = result[alignment]
    return {
        "data_path": str(data_path),
        "lines": lines,
        "frames": result["frames"],
        "alignment": alignment,
        **{
            k: chosen[k]
            for k in (
                "precision",
                "recall",
                "iou",
                "by_kind",
                "without_ground",
                "ground_recall_loss",
            )
        },
        "alignments": {a: result[a] for a in (alignment, *others)},
    }


def table(report: dict) -> str:
    rows = [
        f"M_i of ideal D_i against the true depth, {report['frames']} {report['lines']} "
        "frames, pooled over pixels",
        "",
        "| alignment | part | precision | recall | IoU |",
        "|---|---|---|---|---|",
    ]
    for alignment, r in report["alignments"].items():
        rows.append(
            f"| {alignment} | all moving | {r['precision']:.3f} | {r['recall']:.3f} | "
            f"{r['iou']:.3f} |"
        )
        for kind in MOVING_KINDS:
            k = r["by_kind"][kind]
            rows.append(
                f"| {alignment} | {kind} ({k['pixels']} px) | {k['precision']:.3f} | "
                f"{k['recall']:.3f} | {k['iou']:.3f} |"
            )
        w = r["without_ground"]
        rows.append(
            f"| {alignment} | without M_g | {w['precision']:.3f} | {w['recall']:.3f} | "
            f"{w['iou']:.3f} |"
        )
    return "\n".join(rows)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.mask_oracle",
        description="M_i of ideal depths: the mask's ceiling",
    )
    p.add_argument("--data_path", required=True, help="synthetic data (mfdgeo.cli.synthetic)")
    p.add_argument("--split", default="synthetic")
    p.add_argument(
        "--lines",
        choices=["train", "val", "test"],
        default="train",
        help="which split file's frames (default: train, those M_i is made for)",
    )
    p.add_argument("--every", type=int, default=1, help="every N-th line")
    p.add_argument("--alignment", choices=ALIGNMENTS, default="mode")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error(f"--every must be >= 1, got {args.every}")
    try:
        report = run(
            args.data_path,
            args.split,
            args.lines,
            args.every,
            args.alignment,
            progress=not args.json,
        )
    except (FileNotFoundError, ValueError) as error:
        p.exit(2, f"{p.prog}: error: {error}\n")
    print(json.dumps(report, indent=1) if args.json else table(report))
    return report


if __name__ == "__main__":
    main()
