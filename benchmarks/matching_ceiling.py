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

``python -m benchmarks.matching_ceiling --data_path data/demo --load_weights_folder
runs/demo/final/models/weights_49`` (``--json``: one object with
``features_static_abs_rel``, ``image_static_abs_rel``,
``teacher_static_abs_rel`` and the other rows'). Needs synthetic data
(``mfdgeo.cli.synthetic``) and a multi-frame run's weights.
"""

from __future__ import annotations

from benchmarks._weights_report import report_main, weights_parser
from mfdgeo.tasks.diagnosis import (
    CEILING_ROWS,
    IMAGE_ROWS,
    image_ceiling,
    matching_ceiling,
)


def _cell(value, form="{:.3f}") -> str:
    return "—" if value is None else form.format(value)


def table(report: dict) -> str:
    s = report["settings"]
    names = CEILING_ROWS if "teacher_static_abs_rel" in report else IMAGE_ROWS
    of = report["weights"] or "the image alone"
    rows = [
        f"Matching ceiling of {of}, {report['images']} {report['lines']} frames "
        f"at {s['width']}x{s['height']} (cost volume {s['width'] // 4}x{s['height'] // 4}), "
        f"{s['num_depth_bins']} {s['binning']} bins "
        f"{s['min_depth_bin']:.3g}..{s['max_depth_bin']:.3g}",
        "",
        "| depth | static AbsRel | dynamic AbsRel | AbsRel |",
        "|---|---|---|---|",
    ]
    for row, what in names.items():
        rows.append(
            f"| {what} | {_cell(report[f'{row}_static_abs_rel'])} | "
            f"{_cell(report[f'{row}_dynamic_abs_rel'])} | {_cell(report[f'{row}_abs_rel'])} |"
        )
    ranges = next(iter(report["by_depth"].values()))
    header = " | ".join(f"{r['from']:g}-{r['to']:g} m ({r['share']:.0%})" for r in ranges)
    rows += ["", "Static AbsRel by true depth (share of the static pixels)", ""]
    rows += [f"| depth | {header} |", "|---|" + "---|" * len(ranges)]
    for row, parts in report["by_depth"].items():
        cells = " | ".join(_cell(r["abs_rel"]) for r in parts)
        rows.append(f"| {names[row]} | {cells} |")
    if "cost_volume_use" in report:
        use, moved = report["cost_volume_use"], report["true_poses_change"]
        rows += [
            "",
            "Zeroing the cost volume changes the network's depth by "
            f"{_cell(use['static_median'], '{:.2%}')} (median over static pixels; dynamic: "
            f"{_cell(use['dynamic_median'], '{:.2%}')}); the true poses change it by "
            f"{_cell(moved['static_median'], '{:.2%}')} "
            f"({_cell(moved['dynamic_median'], '{:.2%}')}).",
        ]
    return "\n".join(rows)


def main(argv=None) -> dict:
    p = weights_parser(
        "python -m benchmarks.matching_ceiling",
        "the plane sweep's lowest-cost depth with the true poses",
        "a multi-frame run's weights folder; without it, the image alone at --height x "
        "--width over --depth_range",
        weights_required=False,
    )
    p.add_argument("--height", type=int, help="without weights: the images' height")
    p.add_argument("--width", type=int, help="without weights: the images' width")
    p.add_argument(
        "--depth_range",
        default="7.8,33",
        help="without weights: the bins' nearest and farthest depth in metres (default: "
        "7.8,33, the demo's stage-4 bins)",
    )
    p.add_argument("--num_depth_bins", type=int, default=32, help="without weights")
    args = p.parse_args(argv)
    if args.load_weights_folder is None:
        if not args.height or not args.width or args.height % 32 or args.width % 32:
            p.error(
                "without --load_weights_folder, --height and --width (multiples of 32) are "
                f"needed, got {args.height} and {args.width}"
            )
        try:
            near, far = (float(x) for x in args.depth_range.split(","))
        except ValueError:
            p.error(f"--depth_range must be NEAR,FAR in metres, got {args.depth_range!r}")
        if not 0 < near < far:
            p.error(f"--depth_range must have 0 < NEAR < FAR, got {args.depth_range!r}")

    def compute(nets, progress):
        if nets is None:
            return image_ceiling(
                args.data_path,
                args.lines,
                height=args.height,
                width=args.width,
                min_depth=near,
                max_depth=far,
                num_bins=args.num_depth_bins,
                progress=progress,
            )
        return matching_ceiling(nets, args.data_path, args.lines, progress=progress)

    return report_main(p, args, compute, table)


if __name__ == "__main__":
    main()
