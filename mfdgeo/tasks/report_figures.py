"""The report's figures (:func:`mfdgeo.tasks.report.write_report`):
``figures/test_frames.png``, a panel of test frames with the stages' depths
and masks (:func:`panel_frames`), and ``figures/learning_curves.png``, the
training loss and the validation AbsRel of every training stage
(:func:`plot_learning_curves`) from their metrics.jsonl
(:func:`learning_curves`, :func:`training_curves`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mfdgeo.engine import checkpoint
from mfdgeo.engine.drawing import mask_stats, plot_frames
from mfdgeo.engine.networks import batch_depth, iter_depth
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.io import write_atomic
from mfdgeo.masks import depth_inconsistency_mask, scale_align
from mfdgeo.tasks import inconsistency
from mfdgeo.tasks.evaluation import load_test_set
from mfdgeo.tasks.stage_table import SEED_SUFFIX, SPLIT, base_stage, is_training, weights_folder

PANEL_FRAMES = 4
PANEL_FILE = "test_frames.png"


def panel_indices(count: int, frames: int = PANEL_FRAMES) -> list[int]:
    """``frames`` test lines spread evenly over the split (its first and last
    included; all of them when it has fewer)."""
    if count <= 0:
        return []
    return sorted({int(round(i)) for i in np.linspace(0, count - 1, min(frames, count))})


def _to_size(x, size, dtype=torch.float64):
    x = torch.as_tensor(np.asarray(x), dtype=dtype)
    return F.interpolate(x[None, None], size=size, mode="nearest")[0, 0]


@torch.no_grad()
def panel_frames(
    log_dir, data_path, device, masks_settings: dict | None = None, frames: int = PANEL_FRAMES
) -> list[dict]:
    """The data of the report's per-frame panel (:func:`mfdgeo.engine.drawing.plot_frames`)
    for ``frames`` test frames (:func:`panel_indices`): the image; the ground
    truth, the teacher's depth D_c (stage 1), D_i* of stage 2 and the final
    network's depth (stage 4), each scaled onto D_c; the final depth's AbsRel
    error (median-scaled to the ground truth); M_i of stages 2 and 1 on this
    frame, ManyDepth's inconsistency mask of the stage-2 cost volume against
    D_c and the true motion mask, each with its coverage and IoU against the
    true motion. D_i and M_i are made as stage 3 makes them (``masks_settings``:
    the preset's ``alignment`` and ``inconsistent_depth``)."""
    settings = {"alignment": "mode", "inconsistent_depth": "network", **(masks_settings or {})}
    log_dir = Path(log_dir)
    nets = {
        s: checkpoint.load_networks(weights_folder(log_dir / s), device)
        for s in ("teacher", "inconsistent", "final")
    }
    h, w = nets["final"].height, nets["final"].width
    test_set = load_test_set(data_path, SPLIT, h, w, frames=(0, -1))
    entries = test_set.dataset.entries
    indices = panel_indices(len(entries), frames)
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(test_set.dataset, indices), batch_size=1
    )
    stage2 = iter_depth(nets["inconsistent"], loader, "multi_frame", device=device)
    result = []
    for index, (batch, multi) in zip(indices, stage2, strict=True):
        d_c, d_i, manydepth, K3 = inconsistency.mask_inputs(
            nets["teacher"],
            batch,
            multi,
            device=device,
            inconsistent_depth=settings["inconsistent_depth"],
        )
        masks = depth_inconsistency_mask(d_i, d_c, K3, alignment=settings["alignment"])
        d_f = batch_depth(nets["final"], batch, "multi_frame", device=device)["depth"].cpu()
        gt = _to_size(test_set.gt_depths[index], (h, w))
        valid = gt > 0
        final = d_f[0, 0].double()
        error = torch.full((h, w), float("nan"), dtype=torch.float64)
        if valid.any():
            ratio = torch.median(gt[valid]) / torch.median(final[valid])
            error[valid] = (final[valid] * ratio - gt[valid]).abs() / gt[valid]
        tiles = {
            "M_i (stages 2, 1)": masks.inconsistent[0, 0].bool(),
            "ManyDepth's mask": manydepth[0, 0].bool(),
        }
        motion = None
        if test_set.dynamic_masks is not None:
            motion = _to_size(test_set.dynamic_masks[index], (h, w), torch.float32) > 0.5
            tiles["true motion"] = motion
        folder, frame, _side = entries[index]
        result.append(
            {
                "name": f"{Path(folder).name} {frame}",
                "index": index,
                "image": batch[("color", 0, 0)][0].cpu(),
                "gt": scale_align(gt[None, None], d_c.double(), "median")[0, 0],
                "depths": {
                    "D_c (teacher, stage 1)": d_c[0, 0],
                    "D_i* (stage 2)": masks.aligned[0, 0],
                    "final (stage 4)": scale_align(d_f, d_c, settings["alignment"])[0, 0],
                },
                "error": error,
                "masks": tiles,
                "mask_stats": {k: mask_stats(m, motion) for k, m in tiles.items()},
            }
        )
    return result


def write_figures(log_dir, data_path, device, masks_settings: dict | None = None) -> list[str]:
    """``figures/test_frames.png``: :func:`panel_frames` drawn by
    :func:`mfdgeo.engine.drawing.plot_frames`."""
    frames = panel_frames(log_dir, data_path, device, masks_settings)
    path = plot_frames(frames, Path(log_dir) / "figures" / PANEL_FILE)
    return [str(path)]


def _stage_metrics(log_dir, markers: dict, key: str):
    """(training stage, the lines of its metrics.jsonl that hold ``key``) for
    each training stage of ``markers`` that has a log."""
    for stage in markers:
        path = Path(log_dir) / stage / "metrics.jsonl"
        if is_training(stage) and path.is_file():
            yield stage, [line for line in read_metrics(path) if key in line]


def learning_curves(log_dir, markers: dict) -> dict:
    """{training stage: [{"step", "val/abs_rel", "val/dynamic_abs_rel", ...}]}
    from each run's metrics.jsonl (its validation lines)."""
    curves = {}
    keep = ("val/abs_rel", "val/static_abs_rel", "val/dynamic_abs_rel", "val/a1")
    for stage, lines in _stage_metrics(log_dir, markers, "val/abs_rel"):
        points = [
            {"step": line["step"], **{k: line[k] for k in keep if k in line}} for line in lines
        ]
        if points:
            curves[stage] = points
    return curves


# The step's terms that are not loss terms (metrics.jsonl's training lines).
NOT_LOSS_TERMS = ("lr", "min_depth_bin", "max_depth_bin", "samples_per_s", "skipped_steps")


def training_curves(log_dir, markers: dict) -> dict:
    """{training stage: [{"step", "loss", <term>: v, ...}]} from each run's
    metrics.jsonl (its training lines: those with "loss"), without the
    terms that are not loss terms and those that are 0 on every line (the
    teacher recipe's multi-frame terms)."""
    curves = {}
    for stage, lines in _stage_metrics(log_dir, markers, "loss"):
        terms = [
            k
            for k in dict.fromkeys(k for line in lines for k in line)
            if k not in ("step", "epoch", "time", *NOT_LOSS_TERMS)
            and "/" not in k
            and any(line.get(k) for line in lines)
        ]
        points = [
            {"step": line["step"], **{k: line[k] for k in terms if k in line}} for line in lines
        ]
        if points:
            curves[stage] = points
    return curves


def plot_learning_curves(curves: dict, log_dir, training: dict | None = None) -> str:
    """figures/learning_curves.png: the training loss and its terms, one
    panel per training stage (``training``: :func:`training_curves`; a
    stage's seeds dashed in its panel), beside val AbsRel (full image,
    dynamic regions) against the step, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    training = training or {}
    train_bases = list(dict.fromkeys(base_stage(stage) for stage in training))
    panels = (("val/abs_rel", "full image"), ("val/dynamic_abs_rel", "dynamic regions"))
    count = len(train_bases) + len(panels)
    figure, axes = plt.subplots(1, count, figsize=(3.6 * count, 3.4), squeeze=False)
    axes = list(axes[0])
    for axis, base in zip(axes, train_bases, strict=False):
        for stage, points in training.items():
            if base_stage(stage) != base:
                continue
            style = "--" if SEED_SUFFIX in stage else "-"
            terms = [k for k in dict.fromkeys(k for p in points for k in p) if k != "step"]
            for i, term in enumerate(terms):
                xs = [p["step"] for p in points if p.get(term, 0) > 0]
                ys = [p[term] for p in points if p.get(term, 0) > 0]
                if xs:
                    label = term if style == "-" else None
                    axis.plot(xs, ys, style, color=f"C{i % 10}", lw=1, label=label)
        axis.set_yscale("log")
        axis.set_title(f"train loss terms, {base}", fontsize=9)
        axis.set_xlabel("step")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=6)
    bases = list(dict.fromkeys(base_stage(stage) for stage in curves))
    for axis, (key, title) in zip(axes[len(train_bases) :], panels, strict=True):
        for stage, points in curves.items():
            xs = [p["step"] for p in points if key in p]
            if xs:  # a stage's seeds share its colour, dashed
                style = "--" if SEED_SUFFIX in stage else "-"
                colour = f"C{bases.index(base_stage(stage)) % 10}"
                axis.plot(
                    xs,
                    [p[key] for p in points if key in p],
                    style,
                    marker=".",
                    color=colour,
                    label=stage,
                )
        axis.set_title(f"val AbsRel, {title}", fontsize=9)
        axis.set_xlabel("step")
        axis.grid(alpha=0.3)
    if axes[-1].get_legend_handles_labels()[0]:
        axes[-1].legend(fontsize=7)
    figure.tight_layout()
    path = Path(log_dir) / "figures" / "learning_curves.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda handle: figure.savefig(handle, format="png", dpi=100))
    plt.close(figure)
    return str(path)
