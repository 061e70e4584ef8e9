"""Stage 3 of the paper: the depth inconsistency masks M_i of every training
frame, stored at 1 bit per pixel:
`python -m mfdgeo.cli.make_masks --teacher_folder T --inconsistent_folder I --data_path D
--split S --out DIR`.

For each line of ``<split>/train_files.txt`` (``<data_path>/splits/<split>/``
first, else the repository's ``splits/<split>/``), un-augmented and
un-flipped, at the inconsistent network's training resolution (or
``--height`` / ``--width``): D_c from ``--teacher_folder``'s teacher, D_i
from ``--inconsistent_folder``'s multi-frame network, M_i, and ManyDepth's
mask for comparison. What is computed and the output folder's layout:
:mod:`mfdgeo.tasks.inconsistency` (the library behind this command; the
stored format: :mod:`mfdgeo.data.mask_store`).

Resumable: a rerun skips finished drives and redoes the others. A folder
made with other settings (size, alpha, beta, networks) is refused.

Errors are one line: bad flags and missing inputs exit with code 2, a file
that cannot be read while the masks are made with code 1.
"""

from __future__ import annotations

from pathlib import Path

from mfdgeo.cli.openmp import passive_waiting_by_default
from mfdgeo.cli.runner import run_command

if __name__ == "__main__":  # before the imports below bring torch, which starts OpenMP
    passive_waiting_by_default()

from mfdgeo.data import mask_store
from mfdgeo.data.loading import find_split_folder, split_candidates
from mfdgeo.data.mask_store import SUMMARY
from mfdgeo.engine.device import resolve_device
from mfdgeo.engine.options import DEFAULT_DATA_PATH, OneLineParser
from mfdgeo.masks import ALIGNMENTS  # noqa: E402
from mfdgeo.tasks import inconsistency

PROG = "python -m mfdgeo.cli.make_masks"


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description="Stage 3: depth inconsistency masks M_i.")
    add = p.add_argument
    add("--teacher_folder", required=True, help="weights of the stage-1 teacher run (D_c)")
    add(
        "--inconsistent_folder",
        required=True,
        help="weights of the stage-2 inconsistent run (D_i, with its pose net)",
    )
    add("--data_path", default=DEFAULT_DATA_PATH, help="the training data")
    add(
        "--split",
        default="eigen_zhou",
        help="<data_path>/splits/<split>/train_files.txt, else the repository's splits/<split>/",
    )
    add(
        "--dataset",
        default="kitti",
        choices=["kitti", "synthetic"],
        help="kitti: ManyDepth's fixed intrinsics, as the trainer; synthetic: its calibration",
    )
    add("--png", action="store_true", help="the KITTI images are .png (else .jpg)")
    add("--out", required=True, help="output folder (resumable)")
    add("--height", type=int, default=None, help="default: the inconsistent run's")
    add("--width", type=int, default=None, help="default: the inconsistent run's")
    add("--alpha", type=float, default=2.0, help="M_o: D_i* > alpha D_c")
    add("--beta", type=float, default=0.85, help="M_u: D_i* < beta D_c")
    add(
        "--alignment",
        choices=ALIGNMENTS,
        default="mode",
        help="D_i scaled onto D_c by the mode of their log ratio (robust to many moving "
        "pixels; default) or by the medians (the paper's)",
    )
    add(
        "--inconsistent_depth",
        choices=inconsistency.INCONSISTENT_DEPTHS,
        default="network",
        help="D_i: the stage-2 network's depth, or its cost volume's lowest-cost depth on "
        "confident pixels (D_c elsewhere)",
    )
    add("--batch_size", type=int, default=4)
    add("--num_workers", type=int, default=2)
    add("--device", choices=["cpu", "cuda"], default=None, help="default: cuda when available")
    add("--no_progress", action="store_true", help="no progress bar")
    return p


def problems(args) -> list[str]:
    """What is wrong with the flags, each a line naming the flag or file."""
    found = []
    for name in ("teacher_folder", "inconsistent_folder", "data_path"):
        if not Path(getattr(args, name)).is_dir():
            found.append(f"--{name}: no such folder {getattr(args, name)}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        found.append(f"--out: {args.out} exists and is not a folder")
    for name in ("height", "width"):
        value = getattr(args, name)
        if value is not None and (value <= 0 or value % 32):
            found.append(f"--{name} must be a positive multiple of 32, got {value}")
    if args.batch_size < 1 or args.num_workers < 0:
        found.append(
            f"--batch_size must be >= 1 and --num_workers >= 0, got {args.batch_size} "
            f"and {args.num_workers}"
        )
    if not (args.alpha > 0 and args.beta > 0):
        found.append(f"--alpha and --beta must be positive, got {args.alpha} and {args.beta}")
    try:
        resolve_device(args.device)
    except ValueError as error:
        found.append(str(error))
    if Path(args.data_path).is_dir() and find_split_folder(args.data_path, args.split) is None:
        first, second = split_candidates(args.data_path, args.split)
        found.append(f"--split {args.split}: no train_files.txt in {first} or {second}")
    return found


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_checked(argv, problems)
    lines = find_split_folder(args.data_path, args.split) / "train_files.txt"
    # Everything checkable before predicting: exit 2 (any file that cannot be
    # read among it); any error while the masks are made: exit 1.
    job = run_command(
        PROG,
        lambda: inconsistency.prepare(
            args.teacher_folder,
            args.inconsistent_folder,
            args.data_path,
            lines,
            args.out,
            kind=args.dataset,
            png=args.png,
            height=args.height,
            width=args.width,
            alpha=args.alpha,
            beta=args.beta,
            alignment=args.alignment,
            inconsistent_depth=args.inconsistent_depth,
            device=resolve_device(args.device),
        ),
        bad_input=(OSError, ValueError),
    )
    print(
        f"-> {len(job.entries)} frames of {lines} at {job.height} x {job.width}: D_c from "
        f"{args.teacher_folder}, D_i from {args.inconsistent_folder}"
    )
    summary = run_command(
        PROG,
        lambda: job.run(
            batch_size=args.batch_size, num_workers=args.num_workers, progress=not args.no_progress
        ),
        bad_input=(),
    )
    print(
        f"-> {summary['computed']} drives made, {summary['skipped']} already done; "
        f"planes: {summary['planes']}; frame -1 missing: {summary['previous_missing']}"
    )
    print(mask_store.storage_report(summary))
    if "quality" in summary:
        for name, label in (("mi", "M_i"), ("manydepth", "ManyDepth")):
            q = summary["quality"][name]
            print(
                f"   {label:>9} vs motion masks (pooled): precision {q['precision']:.3f} "
                f"recall {q['recall']:.3f} IoU {q['iou']:.3f}"
            )
    print(f"-> Wrote {Path(args.out) / SUMMARY}")
    return summary


if __name__ == "__main__":
    main()
