"""Ground truth of a test split: `python -m mfdgeo.cli.export_gt --data_path DIR --split NAME`
(``mfdgeo-export-gt``; the work: :func:`mfdgeo.data.loading.export_ground_truth`).

Writes `splits/NAME/gt_depths.npz` (key "data", one [H, W] map per test line)
computed from the velodyne points exactly as Monodepth2's export_gt_depth.py,
so that published numbers stay comparable. `--split_dir` points elsewhere
than DIR/splits; `--dense` takes the 16-bit PNG ground truth instead (the
improved ground truth of the paper's appendix, proj_depth/groundtruth).
"""

from __future__ import annotations

import argparse

from mfdgeo.cli.runner import run_command
from mfdgeo.data.loading import export_ground_truth


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data_path", required=True)
    parser.add_argument("--split", required=True)
    parser.add_argument("--split_dir", default=None)
    parser.add_argument("--dense", action="store_true")
    args = parser.parse_args(argv)
    path = run_command(
        parser.prog,
        lambda: export_ground_truth(args.data_path, args.split, args.split_dir, args.dense),
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
