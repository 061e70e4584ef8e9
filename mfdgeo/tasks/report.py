"""The pipeline's report (:func:`write_report`): every stage's networks
evaluated on the test split (full image, static and dynamic regions from the
synthetic data's motion masks, with the image's median scale and each region
scaled on its own), M_i's ceiling on the training frames
(benchmarks/mask_oracle.py's ideal D_i), how much the multi-frame networks
use their cost volume (the change of their static depth when it is zeroed),
each multi-frame network against its own teacher, the Table-4 analogue of
the ablation and the learning curves, written as ``L/report.json`` and
``L/report.md`` (which embeds the figures of :mod:`mfdgeo.tasks.report_figures`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from mfdgeo.data import motion_truth
from mfdgeo.data.kitti import read_split
from mfdgeo.engine import checkpoint
from mfdgeo.io import write_text_atomic
from mfdgeo.metrics import METRIC_NAMES, evaluate_dataset
from mfdgeo.tasks import inconsistency
from mfdgeo.tasks.evaluation import depth_change, evaluate, load_test_set, predict
from mfdgeo.tasks.report_figures import (
    PANEL_FILE,
    learning_curves,
    plot_learning_curves,
    training_curves,
    write_figures,
)
from mfdgeo.tasks.stage_table import (
    BY_NAME,
    CONSTANT_DEPTH,
    SEED_SUFFIX,
    SPLIT,
    TABLE4_STAGES,
    TEACHER_SUFFIX,
    evaluated_networks,
    network_label,
    read_json,
    stage_row,
    weights_folder,
    write_json,
)

INITIALISATION = (
    "Every Table-4 row (final, baseline, mi and ManyDepth's recipe) starts from the stage-1 "
    "teacher (--mono_weights_folder teacher; ManyDepth's recipe with --teacher hrnet18 to take "
    "it), the stage-2 pose net (--load_weights_folder inconsistent --models_to_load "
    "pose_encoder pose) and a fresh multi-frame network, and trains for the same steps; stage 2 "
    "starts from the stage-1 teacher (frozen) and pose net. No stage uses ImageNet weights: "
    "every preset trains "
    "from scratch (--weights_init scratch), because the machines this project runs on cannot "
    "download them; ManyDepth's and the paper's KITTI numbers start from ImageNet."
)

DEMO_NOTE = (
    "The demo is a short run at a small size: its numbers show that the pipeline works, not the "
    "paper's results. `make reproduce` (python -m mfdgeo.cli.pipeline --preset full --data_path "
    "data/full --log_dir runs/full) trains longer and adds the ablation (the Table-4 analogue)."
)


def write_report(log_dir, data_path, preset: dict, markers: dict, data: dict, device) -> dict:
    log_dir = Path(log_dir)
    start = time.perf_counter()
    test_sets = {}
    report = {"preset": preset["name"]}
    for key, (stage, mode) in evaluated_networks(markers).items():
        print(f"-> evaluating {key} ({stage}, {mode}) on the test split")
        report[key] = evaluate_stage(log_dir, data_path, stage, mode, test_sets, device)
    report[CONSTANT_DEPTH] = constant_depth(next(iter(test_sets.values())))
    quality = read_json(log_dir / "masks" / inconsistency.QUALITY)
    if quality is None:
        raise FileNotFoundError(f"missing {log_dir / 'masks' / inconsistency.QUALITY}")
    keep = ("precision", "recall", "iou", "by_kind")
    report["mask_quality"] = {
        k: {m: quality[k][m] for m in keep if m in quality[k]} for k in ("mi", "manydepth")
    }
    alignment = preset.get("masks", {}).get("alignment", "mode")
    report["oracle"] = oracle_ceiling(data_path, alignment)
    report["cost_volume_use"] = {
        stage: cost_volume_use(log_dir, data_path, stage, test_sets, device)
        for stage in markers
        if stage_row(stage).multi_frame
    }
    report["stage_seconds"] = {"data": data["seconds"]}
    report["stage_seconds"].update({s: m["seconds"] for s, m in markers.items()})
    report["resumed"] = [s for s, m in markers.items() if m.get("resumed")]
    report["schedule"] = {s: m["schedule"] for s, m in markers.items()}
    report["preset_definition"] = preset
    report["initialisation"] = INITIALISATION
    report["weights"] = {s: m["output"] for s, m in markers.items()}
    report["data"] = data
    report["against_teacher"] = against_teacher(report)
    add_ablation(report)
    report["learning_curves"] = learning_curves(log_dir, markers)
    report["training_curves"] = training_curves(log_dir, markers)
    report["figures"] = write_figures(log_dir, data_path, device, preset.get("masks"))
    if report["learning_curves"] or report["training_curves"]:
        report["figures"].append(
            plot_learning_curves(
                report["learning_curves"], log_dir, training=report["training_curves"]
            )
        )
    report["report_seconds"] = time.perf_counter() - start
    write_json(log_dir / "report.json", report)
    write_text_atomic(log_dir / "report.md", report_markdown(report))
    return report


def evaluate_stage(log_dir, data_path, stage: str, mode: str, test_sets: dict, device) -> dict:
    """``mfdgeo.cli.evaluate.evaluate`` of a stage's last weights folder on the
    test split (``test_sets`` caches one per resolution)."""
    nets = checkpoint.load_networks(weights_folder(Path(log_dir) / stage), device)
    key = (nets.height, nets.width)
    if key not in test_sets:
        test_sets[key] = load_test_set(data_path, SPLIT, *key, frames=(0, -1))
    return evaluate(nets, test_sets[key], mode=mode, device=device)


def constant_depth(test_set) -> dict:
    """The metrics of a constant depth map (ones), median-scaled to each
    image's ground truth: the floor any depth network must beat."""
    gts = [test_set.gt_depths[i] for i in range(len(test_set.gt_depths))]
    return evaluate_dataset(
        gts, [np.ones_like(gt) for gt in gts], test_set.dynamic_masks, crop=test_set.crop
    )


@torch.no_grad()
def cost_volume_use(log_dir, data_path, stage: str, test_sets: dict, device) -> dict:
    """How much a multi-frame network's depth rests on its cost volume on the
    test split: :func:`depth_change` when the volume is zeroed (ManyDepth's
    --zero_cost_volume). A network that ignores its cost volume changes by ~0."""
    nets = checkpoint.load_networks(weights_folder(Path(log_dir) / stage), device)
    key = (nets.height, nets.width)
    if key not in test_sets:
        test_sets[key] = load_test_set(data_path, SPLIT, *key, frames=(0, -1))
    test_set = test_sets[key]
    depth, _ = predict(nets, test_set.dataset, device=device, progress=False)
    zeroed, _ = predict(
        nets, test_set.dataset, mode="zero_cost_volume", device=device, progress=False
    )
    return depth_change(test_set, depth, zeroed)


def oracle_ceiling(data_path, alignment: str = "mode") -> dict | None:
    """M_i of ideal depths on the training frames (benchmarks/mask_oracle.py):
    {alignment: pooled quality, by kind, without M_g}, the chosen alignment
    first; None for data without instance masks."""
    entries = read_split(Path(data_path) / "splits" / SPLIT / "train_files.txt")
    if not entries or not all(motion_truth.has_instances(data_path, f) for f, _, _ in entries):
        return None
    print("-> the mask's ceiling: M_i of ideal depths on the training frames")
    order = (alignment, *(a for a in ("mode", "median") if a != alignment))
    result = motion_truth.oracle_quality(data_path, entries, order)
    keep = ("precision", "recall", "iou", "by_kind", "without_ground", "ground_recall_loss")
    return {"frames": result["frames"], **{a: {k: result[a][k] for k in keep} for a in order}}


# The Table-4 analogue's metrics (dynamic regions).
TABLE4 = ("abs_rel", "rmse", "rmse_log", "a1", "a2")
# The Table-4 analogue's rows in the paper's order (its labels: the stages' rows).
ABLATION_ORDER = ("manydepth", "baseline", "mi", "final")
TABLE4_ROWS = {name: BY_NAME[name].table4 for name in ABLATION_ORDER}


def standard_error(values) -> float | None:
    """The standard error of the mean of ``values``: their standard deviation
    (n - 1) over sqrt(n); None for a single value."""
    if len(values) < 2:
        return None
    return float(np.std(values, ddof=1) / math.sqrt(len(values)))


def ablation(report: dict) -> dict:
    """The Table-4 rows in dynamic regions, over the seeds each ran with:
    {row: {"seeds": [report keys], "mean": {metric: v}, "standard_error":
    {metric: :func:`standard_error` or None}}}; empty unless all four rows ran."""
    if not all(key in report for key in TABLE4_ROWS):
        return {}
    rows = {}
    for key in TABLE4_ROWS:
        runs = [k for k in report if k == key or k.startswith(key + SEED_SUFFIX)]
        values = {n: [report[k]["dynamic_" + n] for k in runs] for n in TABLE4}
        rows[key] = {
            "seeds": runs,
            "mean": {n: float(np.mean(v)) for n, v in values.items()},
            "standard_error": {n: standard_error(v) for n, v in values.items()},
        }
    return rows


def add_ablation(report: dict) -> None:
    """Adds ``ablation`` (:func:`ablation`) and, when it ran, its order by
    mean dynamic AbsRel, whether that is the paper's, and whether each step
    of it is real (:func:`ablation_effects`)."""
    report["ablation"] = ablation(report)
    if report["ablation"]:
        means = {k: row["mean"]["abs_rel"] for k, row in report["ablation"].items()}
        report["ablation_order"] = " < ".join(
            f"{TABLE4_ROWS[k]} ({v:.3f})" for k, v in sorted(means.items(), key=lambda kv: kv[1])
        )
        # The paper: ManyDepth >= baseline > +M_i > +M_i+M_r (dynamic AbsRel, means here).
        report["paper_order_holds"] = bool(
            means["manydepth"] >= means["baseline"] > means["mi"] > means["final"]
        )
        report["ablation_effects"] = ablation_effects(report["ablation"])
        report["paper_order_real"] = bool(
            report["paper_order_holds"] and all(e["real"] for e in report["ablation_effects"])
        )


def ablation_effects(rows: dict) -> list[dict]:
    """Each step of the paper's order (ManyDepth -> baseline -> + M_i ->
    + M_i + M_r) in dynamic AbsRel: the improvement (the earlier row's mean
    less the later's), the combined standard error of the two means
    (sqrt(se_a^2 + se_b^2); None where a row has one seed) and whether the
    effect is real: an improvement or a loss beyond twice that error (never
    without one)."""
    effects = []
    for before, after in zip(ABLATION_ORDER, ABLATION_ORDER[1:], strict=False):
        gain = rows[before]["mean"]["abs_rel"] - rows[after]["mean"]["abs_rel"]
        errors = [rows[k]["standard_error"]["abs_rel"] for k in (before, after)]
        combined = None if None in errors else math.hypot(*errors)
        effects.append(
            {
                "from": before,
                "to": after,
                "improvement": gain,
                "combined_standard_error": combined,
                "real": combined is not None and abs(gain) > 2 * combined,
            }
        )
    return effects


def against_teacher(report: dict) -> dict:
    """Each Table-4 run's multi-frame network beside its own teacher on the
    test split: {run: {abs_rel, teacher_abs_rel, static_abs_rel,
    teacher_static_abs_rel, static_ratio (multi-frame / teacher; the
    multi-frame method earns its frames below 1), cost_volume_static_median}}."""
    rows = {}
    for key in report:
        base, suffix, seed = key.partition(SEED_SUFFIX)
        teacher = base + TEACHER_SUFFIX + suffix + seed
        if base not in TABLE4_STAGES or teacher not in report:
            continue
        mine, theirs = report[key], report[teacher]
        use = (report.get("cost_volume_use") or {}).get(key, {})
        rows[key] = {
            "abs_rel": mine["abs_rel"],
            "teacher_abs_rel": theirs["abs_rel"],
            "static_abs_rel": mine["static_abs_rel"],
            "teacher_static_abs_rel": theirs["static_abs_rel"],
            "static_ratio": mine["static_abs_rel"] / theirs["static_abs_rel"],
            "cost_volume_static_median": use.get("static_median"),
        }
    return rows


HEADERS = {
    "abs_rel": "AbsRel",
    "sq_rel": "SqRel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "δ<1.25",
    "a2": "δ<1.25²",
    "a3": "δ<1.25³",
}

REPORT_REGIONS = (
    ("", "full image"),
    ("static_", "static regions (image-scaled)"),
    ("dynamic_", "dynamic regions (image-scaled, Table 4's metric)"),
    ("dynamic_region_scaled_", "dynamic regions, each scaled on its own"),
)


def _row(label: str, results: dict, prefix: str, names=METRIC_NAMES) -> str:
    values = [results.get(prefix + n) for n in names]
    cells = " | ".join("-" if v is None else f"{v:.3f}" for v in values)
    return f"| {label} | {cells} |"


def _table(rows: list[str], names=METRIC_NAMES, first: str = "network") -> list[str]:
    header = f"| {first} | " + " | ".join(HEADERS[n] for n in names) + " |"
    return [header, "|" + "---|" * (len(names) + 1), *rows]


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _mean_error(mean: float, error: float | None) -> str:
    return f"{mean:.3f}" if error is None else f"{mean:.3f} ± {error:.3f}"


def report_markdown(report: dict) -> str:
    """The paper-style tables of ``report`` (report.json's content)."""
    lines = [
        *preamble_lines(report),
        *metric_lines(report),
        *mask_quality_lines(report),
        *cost_volume_lines(report),
        *against_teacher_lines(report),
        *ablation_lines(report),
        *figure_lines(report),
        *stage_time_lines(report),
    ]
    return "\n".join(lines)


def preamble_lines(report: dict) -> list[str]:
    """The title, the demo's note, the schedule, the initialisation and how
    the networks are scored."""
    lines = [f"# mfdgeo pipeline report: preset {report['preset']}", ""]
    if report["preset"] == "demo":
        lines += [DEMO_NOTE, ""]
    p = report["preset_definition"]
    steps = ", ".join(f"{k} {v}" for k, v in p["steps"].items() if k in p["stages"])
    return [
        *lines,
        f"Schedule: {p['width']}x{p['height']}, batch {p['batch_size']}, "
        f"{p['num_depth_bins']} depth bins, steps: {steps}.",
        "",
        f"Initialisation: {report['initialisation']}",
        "",
        "Constant depth: a map of ones, median-scaled like every network: what a network "
        "must beat. Every network is median-scaled over the whole image (the Eigen protocol); "
        "static and dynamic regions are then scored with that scale, so a moving car put at "
        "the wrong depth relative to its surroundings counts (Table 4's metric). The last table "
        "scales each dynamic region on its own, which cancels exactly that error.",
        "",
    ]


def metric_lines(report: dict) -> list[str]:
    """Every network's metrics on the test split, one table per region."""
    networks = [CONSTANT_DEPTH] + list(evaluated_networks(report["schedule"]))
    lines = []
    for prefix, title in REPORT_REGIONS:
        test = report["final"].get(prefix + "images")
        if test is None:
            continue
        lines += [f"## Test split, {title} ({test} images)", ""]
        rows = [_row(network_label(k), report[k], prefix) for k in networks]
        lines += [*_table(rows), ""]
    return lines


def cost_volume_lines(report: dict) -> list[str]:
    """Markdown of :func:`cost_volume_use` for each multi-frame stage."""
    use = report.get("cost_volume_use") or {}
    if not use:
        return []
    lines = [
        "## Use of the cost volume (test split)",
        "",
        "Relative change of a multi-frame network's depth when its cost volume is "
        "zeroed, |D_zeroed / D - 1| over pixels: ~0 means the network ignores it.",
        "",
        "| stage | static, median | static, mean | dynamic, median | dynamic, mean |",
        "|---|---|---|---|---|",
    ]
    for stage, u in use.items():
        cells = [u[k] for k in ("static_median", "static_mean", "dynamic_median", "dynamic_mean")]
        lines.append(f"| {stage} | " + " | ".join(_percent(v) for v in cells) + " |")
    return [*lines, ""]


def ablation_lines(report: dict) -> list[str]:
    """The Table-4 analogue (:func:`add_ablation`): each row's mean over
    seeds ± its standard error, the rows' order and each step's effect."""
    if not report.get("ablation"):
        return []
    rows = []
    for key, row in report["ablation"].items():
        cells = [_mean_error(row["mean"][n], row["standard_error"][n]) for n in TABLE4]
        rows.append(f"| {TABLE4_ROWS[key]} | {len(row['seeds'])} | " + " | ".join(cells) + " |")
    holds = "holds" if report["paper_order_holds"] else "does not hold"
    lines = [
        "## Table 4 analogue: dynamic regions of the test split",
        "",
        "Mean over seeds ± its standard error (standard deviation over seeds / √n; one "
        "seed: none). Every row starts from the stage-1 teacher and the stage-2 pose net "
        "and trains for the same steps.",
        "",
        "| method | seeds | " + " | ".join(HEADERS[n] for n in TABLE4) + " |",
        "|" + "---|" * (len(TABLE4) + 2),
        *rows,
        "",
        f"Order of dynamic AbsRel (lower first): {report['ablation_order']}. The "
        f"paper's order (ManyDepth ≥ baseline > + M_i > + M_i + M_r) {holds} for the "
        "means.",
        "",
        "| step | AbsRel gained | combined standard error | real (beyond 2×) |",
        "|---|---|---|---|",
    ]
    for e in report.get("ablation_effects", []):
        lines.append(
            f"| {TABLE4_ROWS[e['from']]} → {TABLE4_ROWS[e['to']]} | "
            f"{e['improvement']:+.3f} | {_cell(e['combined_standard_error'])} | "
            f"{'yes' if e['real'] else 'no'} |"
        )
    return [*lines, ""]


def stage_time_lines(report: dict) -> list[str]:
    lines = ["## Stage times", "", "| stage | seconds |", "|---|---|"]
    for stage, seconds in report["stage_seconds"].items():
        resumed = " (resumed)" if stage in report["resumed"] else ""
        lines.append(f"| {stage}{resumed} | {seconds:.0f} |")
    total = sum(report["stage_seconds"].values())
    return [
        *lines,
        f"| total | {total:.0f} |",
        "",
        f"Report and figures: {report['report_seconds']:.0f} s.",
        "",
    ]


def mask_quality_lines(report: dict) -> list[str]:
    """Markdown of M_i's and ManyDepth's mask quality on the training frames,
    by kind of motion, beside the oracle ceiling."""
    quality, oracle = report["mask_quality"], report.get("oracle")
    lines = [
        "## Mask quality on the training frames (pooled over pixels, against the true motion)",
        "",
    ]
    rows = [
        ("M_i (stage 3)", quality["mi"]),
        ("ManyDepth's inconsistency mask", quality["manydepth"]),
    ]
    if oracle:
        alignment = next(k for k in oracle if k != "frames")
        rows.append((f"ceiling: M_i of ideal depths ({alignment} alignment)", oracle[alignment]))
        for other in (k for k in oracle if k not in ("frames", alignment)):
            rows.append((f"ceiling with the {other} alignment", oracle[other]))
    kinds = motion_truth.MOVING_KINDS
    by_kind = all("by_kind" in q for _, q in rows)
    header = "| mask | precision | recall | IoU |"
    if by_kind:
        header += "".join(f" {k} recall | {k} IoU |" for k in kinds)
    lines += [header, "|" + "---|" * (header.count("|") - 1)]
    for label, q in rows:
        cells = [q["precision"], q["recall"], q["iou"]]
        if by_kind:
            cells += [q["by_kind"][k][m] for k in kinds for m in ("recall", "iou")]
        lines.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in cells) + " |")
    lines.append("")
    if by_kind:
        pixels = ", ".join(f"{k} {quality['mi']['by_kind'][k]['pixels']}" for k in kinds)
        lines += [
            f"Moving pixels by kind: {pixels}. A kind's precision and IoU count the "
            "false positives of all static pixels.",
            "",
        ]
    if oracle:
        a = next(k for k in oracle if k != "frames")
        lines += [
            f"The ceiling applies this project's M_i to the ideal matcher's D_i against "
            f"the true depth on {oracle['frames']} frames; M_g costs it "
            f"{oracle[a]['ground_recall_loss']:.3f} of recall.",
            "",
        ]
    return lines


def against_teacher_lines(report: dict) -> list[str]:
    """Markdown of :func:`against_teacher`: does each multi-frame run beat
    the single-frame teacher it trained beside, and does it use its cost
    volume?"""
    rows = report.get("against_teacher") or {}
    if not rows:
        return []
    lines = [
        "## Each multi-frame network against its own teacher (test split)",
        "",
        "AbsRel of the multi-frame network and of the single-frame teacher trained beside it; "
        "static ratio: the multi-frame network's static AbsRel over its teacher's (below 1: "
        "the frames help); cost volume: its static depth's median change when the cost "
        "volume is zeroed.",
        "",
        "| run | full | teacher, full | static | teacher, static | static ratio | cost volume |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in rows.items():
        cells = [r[k] for k in ("abs_rel", "teacher_abs_rel", "static_abs_rel")]
        cells += [r["teacher_static_abs_rel"], r["static_ratio"]]
        lines.append(
            f"| {network_label(key)} | "
            + " | ".join(f"{v:.3f}" for v in cells)
            + f" | {_percent(r['cost_volume_static_median'])} |"
        )
    return [*lines, ""]


FIGURE_CAPTIONS = {
    PANEL_FILE: (
        "Test frames",
        "Each row a test frame: the image; the ground truth, the teacher's D_c, the "
        "inconsistent network's D_i* and the final network's depth on D_c's colour scale "
        "(one colour bar, 1 / depth); the final depth's AbsRel error (median-scaled to the "
        "ground truth); M_i, ManyDepth's mask and the true motion, each with its coverage and "
        "its IoU against the true motion.",
    ),
    "learning_curves.png": (
        "Learning curves",
        "The training loss and its terms (metrics.jsonl's training lines, log scale) of each "
        "training stage, beside the validation AbsRel on the val split (full image, dynamic "
        "regions).",
    ),
}


def figure_lines(report: dict) -> list[str]:
    """Markdown that embeds each of ``report["figures"]`` (links relative to
    report.md, which lies beside figures/) and says where its file is."""
    lines = ["## Figures", ""] if report.get("figures") else []
    for figure in report.get("figures", []):
        name = Path(figure).name
        title, caption = FIGURE_CAPTIONS.get(name, (Path(name).stem, ""))
        lines += [
            f"### {title}",
            "",
            f"![{title}](figures/{name})",
            "",
            f"{caption} File: `{figure}`.".strip(),
            "",
        ]
    return lines
