"""The pose net against the synthetic data's true poses (``poses.txt``).

For every line of the split file (frame k and its previous frame k - 1):
the rotation error (degrees, the angle of R_pred^T R_true), the translation
direction error (degrees), the pose net's scale (|t_pred| / |t_true|: the
networks' unit of length per metre, and how much it varies from pair to
pair), and the absolute trajectory error over snippets of 5 frames after
aligning the first position and the scale, as Monodepth2's and ManyDepth's
pose evaluation (metres). The cost volume matches with these poses: a
rotation error of a fraction of the camera's field of view per pixel moves
every match by pixels.

``python -m benchmarks.pose_accuracy --data_path data/demo --load_weights_folder
runs/demo/inconsistent/models/weights_49`` (``--json``: one object whose
``rotation_deg`` and ``translation_direction_deg`` are medians over frame
pairs). Needs synthetic data (``mfdgeo.cli.synthetic``) and any run's
weights with a pose net.
"""

from __future__ import annotations

from benchmarks._weights_report import report_main, weights_parser
from mfdgeo.tasks.diagnosis import SNIPPET, pose_accuracy


def table(report: dict) -> str:
    def row(name, stats, unit):
        cells = " | ".join(f"{stats[k]:.3f}" for k in ("median", "mean", "p90"))
        return f"| {name} | {cells} | {unit} |"

    return "\n".join(
        [
            f"Pose net of {report['weights']} against poses.txt, {report['pairs']} "
            f"{report['lines']} frame pairs (k -> k-1)",
            "",
            "| quantity | median | mean | 90th pct | unit |",
            "|---|---|---|---|---|",
            row("rotation error", report["rotation_error"], "deg"),
            row("translation direction error", report["translation_direction_error"], "deg"),
            row("true rotation per frame", report["true_rotation_deg"], "deg"),
            row("true translation per frame", report["true_translation_m"], "m"),
            "",
            f"Scale |t_pred| / |t_true|: median {report['scale_median']:.4g} per metre, "
            f"spread (std / median) {report['scale_spread']:.3f}",
            f"ATE over {report['snippets']} snippets of {report['snippet']} frames: "
            f"{report['ate_mean_m']:.4f} ± {report['ate_std_m']:.4f} m",
        ]
    )


def main(argv=None) -> dict:
    p = weights_parser(
        "python -m benchmarks.pose_accuracy",
        "the pose net against the synthetic data's true poses",
        "a run's weights folder (with a pose net)",
    )
    p.add_argument("--snippet", type=int, default=SNIPPET, help="frames per ATE snippet")
    args = p.parse_args(argv)
    if args.snippet < 2:
        p.error(f"--snippet must be >= 2, got {args.snippet}")

    def compute(nets, progress):
        return pose_accuracy(
            nets, args.data_path, args.lines, snippet=args.snippet, progress=progress
        )

    return report_main(p, args, compute, table)


if __name__ == "__main__":
    main()
