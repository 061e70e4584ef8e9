"""``python -m mfdgeo.cli.synthetic --out DIR`` (``mfdgeo-synthetic``):
synthetic dynamic driving sequences with exact ground truth, written in the
KITTI raw layout. The scenes, the layouts and the output:
:mod:`mfdgeo.data.scenes`."""

from __future__ import annotations

import os

from mfdgeo.cli.runner import run_command
from mfdgeo.engine.options import HelpFormatter, OneLineParser

PROG = "python -m mfdgeo.cli.synthetic"
DESCRIPTION = (
    "Writes synthetic dynamic driving sequences with exact ground truth (dense depth, "
    "dynamic-object masks, calibration) in the KITTI raw layout, with their split files: "
    "traffic or sparse scenes (mfdgeo.data.scenes)."
)
# mfdgeo.data.scenes's (which imports torch; --help does not): the tests compare them.
LAYOUTS = ("traffic", "sparse")
DEFAULT_MOVING = {"traffic": 8, "sparse": 3}


def problems(args) -> list[str]:
    """What is wrong with the flags, each a line naming one; nothing is
    written before they are checked."""
    from mfdgeo.data.scene_writer import argument_problems

    found = []
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        found.append(f"--out: '{args.out}' is a file, not a folder")
    values = {name: value for name, value in vars(args).items() if name != "out"}
    return found + argument_problems(**values, spell=lambda name: f"--{name}")


def main(argv=None) -> None:
    parser = OneLineParser(prog=PROG, description=DESCRIPTION, formatter_class=HelpFormatter)
    parser.add_argument("--out", required=True, help="dataset root (KITTI raw layout)")
    parser.add_argument("--sequences", type=int, default=3, help="drives to write")
    parser.add_argument(
        "--frames",
        type=int,
        default=40,
        help="frames per sequence (>= 3: a split line has a neighbour on either side)",
    )
    parser.add_argument("--width", type=int, default=416, help="image width")
    parser.add_argument("--height", type=int, default=128, help="image height")
    parser.add_argument("--static", type=int, default=6, help="parked cars per sequence")
    parser.add_argument(
        "--moving",
        type=int,
        default=None,
        help="moving cars per sequence (default: the layout's, "
        + ", ".join(f"{k} {v}" for k, v in DEFAULT_MOVING.items())
        + ")",
    )
    parser.add_argument(
        "--layout",
        choices=LAYOUTS,
        default="traffic",
        help="traffic (default) or sparse, the first generator's",
    )
    parser.add_argument("--seed", type=int, default=0, help="the scenes' random seed")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes")
    args = parser.parse_checked(argv, problems)
    from mfdgeo.data.scene_writer import generate

    result = run_command(
        PROG,
        lambda: generate(
            args.out,
            args.sequences,
            args.frames,
            args.width,
            args.height,
            args.static,
            args.moving,
            args.seed,
            workers=args.workers,
            layout=args.layout,
        ),
    )
    rate = result["frames"] / result["seconds"]
    print(f"wrote {result['frames']} frames in {result['seconds']:.1f} s ({rate:.1f} frames/s)")


if __name__ == "__main__":
    main()
