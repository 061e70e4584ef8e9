"""The matching ceiling: how good the plane sweep's depth can be with the
true poses, at a run's resolution and depth bins.

On each line of the split file, frame 0 matched against frame -1: the
lowest-cost depth of the cost volume built with the true poses (in the
networks' unit of length) on the trained network's own matching features
(F_ms), on the image pooled to the cost volume's 1/4 resolution and on the
full-resolution image; beside them the teacher's depth, the multi-frame
network's (with the pose net's poses and with the true ones) and the lowest
cost with the pose net's poses. Each is median-scaled per image and scored
against the dense ground truth; the static-region AbsRel is where matching
can help. If matching with the true poses is not better than the teacher
there, no training can make the multi-frame network better.

``python benchmarks/matching_ceiling.py --data_path data/demo --load_weights_folder
runs/demo/final/models/weights_49`` (``--json``: one object with
``features_static_abs_rel``, ``image_static_abs_rel``,
``teacher_static_abs_rel`` and the other rows'). Needs synthetic data
(``mfdgeo.train.synthetic``) and a multi-frame run's weights.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _weights_report import report_main, weights_parser  # noqa: E402

from mfdgeo.train.diagnosis import CEILING_ROWS, matching_ceiling  # noqa: E402


def _cell(value, form="{:.3f}") -> str:
    return "—" if value is None else form.format(value)


def table(report: dict) -> str:
    s = report["settings"]
    rows = [
        f"Matching ceiling of {report['weights']}, {report['images']} {report['lines']} frames "
        f"at {s['width']}x{s['height']} (cost volume {s['width'] // 4}x{s['height'] // 4}), "
        f"{s['num_depth_bins']} {s['binning']} bins "
        f"{s['min_depth_bin']:.3g}..{s['max_depth_bin']:.3g}",
        "",
        "| depth | static AbsRel | dynamic AbsRel | AbsRel |",
        "|---|---|---|---|",
    ]
    for row, what in CEILING_ROWS.items():
        rows.append(
            f"| {what} | {_cell(report[f'{row}_static_abs_rel'])} | "
            f"{_cell(report[f'{row}_dynamic_abs_rel'])} | {_cell(report[f'{row}_abs_rel'])} |"
        )
    use, moved = report["cost_volume_use"], report["true_poses_change"]
    rows += [
        "",
        "Zeroing the cost volume changes the network's depth by "
        f"{_cell(use['static_median'], '{:.2%}')} (median over static pixels; dynamic: "
        f"{_cell(use['dynamic_median'], '{:.2%}')}); the true poses change it by "
        f"{_cell(moved['static_median'], '{:.2%}')} ({_cell(moved['dynamic_median'], '{:.2%}')}).",
    ]
    return "\n".join(rows)


def main(argv=None) -> dict:
    p = weights_parser(
        "python benchmarks/matching_ceiling.py",
        "the plane sweep's lowest-cost depth with the true poses",
        "a multi-frame run's weights folder",
    )
    args = p.parse_args(argv)

    def compute(nets, progress):
        return matching_ceiling(nets, args.data_path, args.lines, progress=progress)

    return report_main(p, args, compute, table)


if __name__ == "__main__":
    main()
