"""``python -m mfdgeo.cli.demo``: the geometry ops on a built-in scene.

Renders two frames of a procedural driving-like scene (a textured road, a
facade on each side and a wall ahead) by analytic ray casting, with exact
depth; the camera moves 1 m forward between them. The cost volume of the
target against the previous frame over 96 depth bins gives a lowest-cost
depth per pixel, which is compared with the true depth, and both backends
are timed on the same call. Then the previous frame is warped into the
target with the true depth (backproject_warp) and scored with the
photometric error, against a warp with a depth twice too far. It needs no
data and no downloads (:func:`mfdgeo.data.ops_demo.ops_demo`).
"""

from __future__ import annotations

import argparse

from mfdgeo.cli.runner import run_command
from mfdgeo.tasks.ops_demo import ops_demo


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--bins", type=int, default=96)
    args = parser.parse_args(argv)
    return run_command(parser.prog, lambda: ops_demo(args.height, args.width, args.bins))


if __name__ == "__main__":
    main()
