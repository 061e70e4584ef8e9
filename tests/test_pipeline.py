"""``python -m mfdgeo.cli.pipeline`` end to end at a tiny size: the four stages on
generated data, report.json equal to ``mfdgeo.cli.evaluate`` of the stage folders,
a report that embeds its figures (a panel of several test frames, the learning
curves), the "stage k/N" lines' ETA; a second run skips every stage, a deleted
marker redoes only its stage, an interrupted stage resumes; the full preset's
ablation runs get their switches and initialisation, and its Table-4
analogue is written."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from mfdgeo.cli import pipeline
from mfdgeo.data.kitti import read_split
from mfdgeo.data.motion_truth import oracle_quality
from mfdgeo.engine.checkpoint import load_networks
from mfdgeo.engine.run_log import read_metrics
from mfdgeo.metrics import METRIC_NAMES, evaluate_dataset
from mfdgeo.tasks import report as pipeline_report
from mfdgeo.tasks import report_figures, stage_table
from mfdgeo.tasks import stages as pipeline_stages
from mfdgeo.tasks.evaluation import evaluate, load_test_set

# 3 drives of 6 frames: 4 train, 4 val and 4 test lines; 2 steps an epoch.
TINY = {
    **pipeline_stages.PRESETS["demo"],
    "name": "tiny",
    "data": {"sequences": 3, "frames": 6, "width": 96, "height": 64, "static": 3, "moving": 2,
             "seed": 0},
    "height": 64, "width": 96, "batch_size": 2, "num_depth_bins": 8, "num_val_images": 0,
    "log_frequency": 1,
    # The four stages and one of the ablation's runs, the one without masks.
    "stages": ["teacher", "inconsistent", "masks", "final", "baseline"],
    "steps": {"teacher": 2, "inconsistent": 2, "final": 2, "baseline": 2},
}  # fmt: skip
STAGES = ("teacher", "inconsistent", "masks", "final", "baseline")
TRAINED = ("teacher", "inconsistent", "final", "baseline")
NETWORKS = {
    "teacher": "teacher",
    "inconsistent": "multi_frame",
    "final": "multi_frame",
    "final_teacher": "teacher",
    "baseline": "multi_frame",
    "baseline_teacher": "teacher",
}


def markers(log_dir: Path) -> dict:
    return {s: json.loads((log_dir / s / pipeline_stages.MARKER).read_text()) for s in STAGES}


def steps_logged(run_dir: Path) -> list[int]:
    return [line["step"] for line in read_metrics(run_dir)]


@pytest.fixture(scope="module")
def run(module_tmp):
    root = module_tmp("pipeline")
    data, log_dir = root / "data", root / "runs"
    report = pipeline_stages.run_pipeline(data, log_dir, TINY, threads=1)
    return data, log_dir, report


@pytest.mark.slow
def test_report_holds_every_stage_and_table(run):
    data, log_dir, report = run
    saved = json.loads((log_dir / "report.json").read_text())
    assert saved == json.loads(json.dumps(report))
    for key in NETWORKS:
        for prefix in ("", "static_", "dynamic_"):
            values = [saved[key][prefix + name] for name in METRIC_NAMES]
            assert all(isinstance(v, float) and np.isfinite(v) for v in values), (key, prefix)
            assert saved[key][prefix + "images"] == 4
    quality = json.loads((log_dir / "masks" / "mask_quality.json").read_text())
    for name in ("mi", "manydepth"):
        assert set(saved["mask_quality"][name]) == {"precision", "recall", "iou", "by_kind"}
        assert all(0 <= saved["mask_quality"][name][k] <= 1 for k in ("precision", "recall", "iou"))
        assert saved["mask_quality"][name]["by_kind"] == quality[name]["by_kind"]
    assert saved["mask_quality"]["mi"]["iou"] == quality["mi"]["iou"]
    # The ceiling: M_i of ideal depths on the training frames, both alignments.
    entries = read_split(data / "splits" / "synthetic" / "train_files.txt")
    oracle = oracle_quality(data, entries)
    assert saved["oracle"]["frames"] == oracle["frames"] == len(entries)
    for alignment in ("mode", "median"):
        assert saved["oracle"][alignment]["iou"] == pytest.approx(oracle[alignment]["iou"])
    assert saved["oracle"]["mode"]["iou"] > 0.8
    # How much each multi-frame stage uses its cost volume.
    assert set(saved["cost_volume_use"]) == {"inconsistent", "final", "baseline"}
    for use in saved["cost_volume_use"].values():
        assert use["static_median"] >= 0 and np.isfinite(use["static_mean"])
    assert list(saved["stage_seconds"]) == ["data", *STAGES]
    assert all(saved["stage_seconds"][s] > 0 for s in STAGES)
    assert saved["preset"] == "tiny" and saved["schedule"]["final"]["steps"] == 2
    assert "pose_encoder pose" in saved["initialisation"]
    for stage in TRAINED:
        assert steps_logged(log_dir / stage) == [1, 2]
        assert not (log_dir / stage / "resume.pt").exists()
    text = (log_dir / "report.md").read_text()
    titles = (
        "full image",
        "static regions (image-scaled)",
        "dynamic regions (image-scaled",
        "dynamic regions, each scaled on its own",
        "Mask quality",
        "ceiling: M_i of ideal",
        "Use of the cost volume",
        "Stage times",
    )
    for title in titles:
        assert title in text
    assert "Table 4 analogue" not in text  # only with the whole ablation
    baseline = pipeline_stages.weights_folder(log_dir / "baseline")
    opt = json.loads((baseline / "opt.json").read_text())
    assert opt["no_inconsistency_mask"] and opt["no_robust_mask"] and opt["recipe"] == "final"
    assert opt["inconsistency_masks"] is None and opt["mono_weights_folder"].endswith("weights_0")
    row = next(line for line in text.splitlines() if line.startswith("| final, stage 4"))
    assert row.split("|")[2].strip() == f"{saved['final']['abs_rel']:.3f}"
    # Every multi-frame run beside the teacher trained with it, in the report's own numbers.
    assert set(saved["against_teacher"]) == {"final", "baseline"}
    for key, row in saved["against_teacher"].items():
        mine, theirs = saved[key], saved[key + "_teacher"]
        assert row["static_abs_rel"] == mine["static_abs_rel"]
        assert row["teacher_static_abs_rel"] == theirs["static_abs_rel"]
        assert row["teacher_abs_rel"] == theirs["abs_rel"] != mine["abs_rel"]
        ratio = mine["static_abs_rel"] / theirs["static_abs_rel"]
        assert row["static_ratio"] == pytest.approx(ratio)
        assert row["cost_volume_static_median"] == saved["cost_volume_use"][key]["static_median"]
    assert "against its own teacher" in text
    table = text.split("against its own teacher")[1].splitlines()
    line = next(t for t in table if t.startswith("| baseline (no M_i, no M_r) |"))
    ratio = saved["against_teacher"]["baseline"]["static_ratio"]
    assert line.split("|")[6].strip() == f"{ratio:.3f}"


@pytest.mark.slow
def test_report_numbers_are_those_of_evaluate(run):
    data, log_dir, report = run
    test_set = load_test_set(data, "synthetic", 64, 96, frames=(0, -1))
    for key, mode in NETWORKS.items():
        stage = key.removesuffix("_teacher")
        nets = load_networks(pipeline_stages.weights_folder(log_dir / stage))
        expected = evaluate(nets, test_set, mode=mode)
        for name in METRIC_NAMES:
            for prefix in ("", "static_", "dynamic_"):
                assert report[key][prefix + name] == pytest.approx(expected[prefix + name]), key
    # The constant map: ones, median-scaled, evaluated by the metrics module itself.
    gts = [test_set.gt_depths[i] for i in range(len(test_set.gt_depths))]
    expected = evaluate_dataset(gts, [np.ones_like(gt) for gt in gts], crop=None)
    for name in METRIC_NAMES:
        assert report["constant_depth"][name] == pytest.approx(expected[name])
    # The networks beat nothing at 2 steps, but they differ from each other.
    assert report["teacher"]["abs_rel"] != report["final"]["abs_rel"]


# (The name is the older test's: the report now has one panel of several test frames.)
@pytest.mark.slow
def test_one_figure_per_test_sequence(run):
    data, log_dir, report = run
    figures = sorted((log_dir / "figures").glob("*.png"))
    assert [f.name for f in figures] == ["learning_curves.png", report_figures.PANEL_FILE]
    assert sorted(report["figures"]) == [str(f) for f in figures]
    assert all(f.stat().st_size < 300_000 for f in figures)
    lines = (data / "splits" / "synthetic" / "test_files.txt").read_text().split("\n")
    entries = [line.split() for line in lines if line.strip()]
    frames = report_figures.panel_frames(log_dir, data, torch.device("cpu"), TINY["masks"])
    # 4 test lines: each its own row, in order
    assert [f["index"] for f in frames] == [0, 1, 2, 3] == report_figures.panel_indices(4)
    assert [f["name"] for f in frames] == [f"{Path(e[0]).name} {int(e[1])}" for e in entries]
    for frame in frames:
        assert list(frame["depths"]) == [
            "D_c (teacher, stage 1)",
            "D_i* (stage 2)",
            "final (stage 4)",
        ]
        assert list(frame["masks"]) == ["M_i (stages 2, 1)", "ManyDepth's mask", "true motion"]
        motion = frame["masks"]["true motion"]
        for title, mask in frame["masks"].items():
            stats = frame["mask_stats"][title]
            assert stats["coverage"] == pytest.approx(float(mask.float().mean()))
            if motion.any():
                union = (mask | motion).sum()
                assert stats["iou"] == pytest.approx(float((mask & motion).sum() / union))
        assert frame["mask_stats"]["true motion"]["iou"] in (None, 1.0)
        assert frame["image"].shape == (3, 64, 96) and frame["error"].shape == (64, 96)


def test_panel_indices_spread_over_the_split():
    assert report_figures.panel_indices(28) == [0, 9, 18, 27]
    assert report_figures.panel_indices(3) == [0, 1, 2]
    assert report_figures.panel_indices(0) == []


def test_report_embeds_its_figures_with_links_to_existing_files(run):
    data, log_dir, report = run
    text = (log_dir / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(links) == ["figures/learning_curves.png", f"figures/{report_figures.PANEL_FILE}"]
    for link in links:
        assert not Path(link).is_absolute() and (log_dir / link).is_file()
        assert f"File: `{log_dir / link}`" in text  # where the file is


def test_figure_lines_link_each_figure_relative_to_the_report(tmp_path):
    report = {"figures": [str(tmp_path / "figures" / "test_frames.png"), "/x/figures/other.png"]}
    text = "\n".join(pipeline_report.figure_lines(report))
    assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text) == [
        "figures/test_frames.png",
        "figures/other.png",
    ]
    assert pipeline_report.figure_lines({"figures": []}) == []


def test_stage_lines_count_the_stages_and_estimate_from_the_steps_timed():
    preset = {"stages": ["teacher", "inconsistent", "masks", "final"],
              "steps": {"teacher": 100, "inconsistent": 50, "final": 50}}  # fmt: skip
    progress = pipeline_stages.StageProgress(preset)
    assert progress.line(1, "teacher") == (
        "== stage 1/4: teacher (100 steps); ETA after the first timed training stage"
    )
    now = time.time()
    progress.done("teacher", {"seconds": 200.0, "finished": now + 1}, now)  # 2 s a step
    assert progress.eta() == pytest.approx(200.0)  # 100 steps left
    assert progress.line(2, "inconsistent").startswith(
        "== stage 2/4: inconsistent (50 steps); ETA 200 s for the 100 steps left (2.00 s"
    )
    # a stage finished before this run (skipped) and the masks count no time
    progress.done("inconsistent", {"seconds": 9999.0, "finished": now - 100}, now)
    progress.done("masks", {"seconds": 30.0, "finished": now + 2}, now)
    assert progress.eta() == pytest.approx(100.0)
    assert progress.line(4, "final").startswith("== stage 4/4: final (50 steps); ETA 100 s")


@pytest.mark.slow
def test_reruns_skip_redo_and_resume(run, monkeypatch):
    data, log_dir, report = run
    before = markers(log_dir)
    # A second run trains nothing.
    again = pipeline_stages.run_pipeline(data, log_dir, TINY, threads=1)
    assert markers(log_dir) == before
    assert again["stage_seconds"] == report["stage_seconds"]
    assert steps_logged(log_dir / "final") == [1, 2]
    # Another schedule is refused, not mixed into the report.
    with pytest.raises(RuntimeError, match="another schedule"):
        pipeline_stages.run_pipeline(data, log_dir, TINY, threads=1, steps_scale=2.0)
    # Deleting a marker redoes that stage only.
    (log_dir / "final" / pipeline_stages.MARKER).unlink()
    redone = pipeline_stages.run_pipeline(data, log_dir, TINY, threads=1)
    after = markers(log_dir)
    others = [s for s in STAGES if s != "final"]
    assert {s: after[s]["id"] for s in others} == {s: before[s]["id"] for s in others}
    assert after["final"]["id"] != before["final"]["id"] and not after["final"]["resumed"]
    assert steps_logged(log_dir / "final") == [1, 2]
    assert redone["stage_seconds"]["teacher"] == report["stage_seconds"]["teacher"]
    assert redone["stage_seconds"]["final"] != report["stage_seconds"]["final"]

    # An interrupted stage resumes: the trainer stops after step 1 as on SIGINT.
    (log_dir / "final" / pipeline_stages.MARKER).unlink()
    real_train = pipeline_stages.train_main

    def interrupted(config):
        real_train(config.replace(max_steps=1))
        raise SystemExit(130)

    monkeypatch.setattr(pipeline_stages, "train_main", interrupted)
    started = time.time()
    with pytest.raises(SystemExit):
        pipeline_stages.run_pipeline(data, log_dir, TINY, threads=1)
    assert not (log_dir / "final" / pipeline_stages.MARKER).exists()
    assert (log_dir / "final" / "resume.pt").is_file()
    monkeypatch.setattr(pipeline_stages, "train_main", real_train)
    resumed = pipeline_stages.run_pipeline(data, log_dir, TINY, threads=1)
    final = markers(log_dir)["final"]
    assert final["resumed"] and "--resume" in final["argv"]
    assert steps_logged(log_dir / "final") == [1, 2]
    assert resumed["resumed"] == ["final"]
    assert 0 < resumed["stage_seconds"]["final"] <= time.time() - started
    nets = load_networks(pipeline_stages.weights_folder(log_dir / "final"))
    test_set = load_test_set(data, "synthetic", 64, 96, frames=(0, -1))
    assert resumed["final"]["abs_rel"] == pytest.approx(evaluate(nets, test_set)["abs_rel"])


def test_full_preset_ablation_runs(tmp_path):
    for stage in ("teacher", "inconsistent"):
        (tmp_path / stage / "models" / "weights_3").mkdir(parents=True)
        (tmp_path / stage / "models" / "weights_12").mkdir(parents=True)
    preset = pipeline_stages.resolve_preset("full", steps_scale=0.15, max_steps_per_stage=100)
    preset["steps"]["manydepth"] = 1000  # capped below
    preset = pipeline_stages.resolve_preset(preset, steps_scale=1.0, max_steps_per_stage=100)
    assert preset["steps"]["teacher"] == 60 and preset["steps"]["manydepth"] == 100
    assert pipeline_stages.PRESETS["full"]["steps"]["teacher"] == 400  # not changed in place
    system = {"threads": 1, "num_workers": 0, "device": None}
    argv = {}
    for stage in ("final", "baseline", "mi", "manydepth", "final_seed1", "baseline_seed1"):
        schedule = pipeline_stages.stage_schedule(preset, stage, train_lines=580)
        argv[stage] = " ".join(pipeline_stages.train_argv(stage, schedule, "D", tmp_path, system))
    init = (
        f"--mono_weights_folder {tmp_path}/teacher/models/weights_12 --load_weights_folder "
        f"{tmp_path}/inconsistent/models/weights_12 --models_to_load pose_encoder pose"
    )
    masks = f"--inconsistency_masks {tmp_path}/masks"
    for stage in ("final", "baseline", "mi", "manydepth"):  # every Table-4 row starts alike
        assert init in argv[stage] and f"--model_name {stage}" in argv[stage]
        assert ("--recipe manydepth" if stage == "manydepth" else "--recipe final") in argv[stage]
    assert masks in argv["final"] and "--no_" not in argv["final"]
    assert argv["baseline"].endswith("--no_inconsistency_mask --no_robust_mask")
    assert masks not in argv["baseline"]
    assert masks in argv["mi"] and argv["mi"].endswith("--no_robust_mask")
    assert argv["manydepth"].endswith("--teacher hrnet18")  # the stage-1 teacher's network
    assert masks not in argv["manydepth"]
    assert "--freeze_teacher_step 75" in argv["manydepth"]  # 3/4 of its 100 steps
    full = pipeline_stages.PRESETS["full"]
    assert {full["steps"][k] for k in stage_table.TABLE4_STAGES} == {200}  # equal steps
    for row in stage_table.TABLE4_STAGES:  # three seeds of every row
        assert {row, f"{row}_seed1", f"{row}_seed2"} <= set(full["stages"]), row
    # 580 lines / batch 4 = 145 steps an epoch: 30 steps are one epoch.
    assert "--num_epochs 1 " in argv["final"] and "--max_steps 30 " in argv["final"]
    assert "--val_steps 50" in argv["final"] and "--pytorch_random_seed 0 " in argv["final"]
    # Stage 2's bins and stage 3's settings come from the preset.
    stage2 = pipeline_stages.stage_schedule(preset, "inconsistent", train_lines=580)
    stage2_argv = pipeline_stages.train_argv("inconsistent", stage2, "D", tmp_path, system)
    assert stage2_argv[-2:] == ["--max_depth_bin_scale", "4"]
    masks_schedule = pipeline_stages.stage_schedule(preset, "masks", 580)
    masks_argv = pipeline_stages.masks_argv(masks_schedule, "D", tmp_path, system)
    assert " --alignment mode --inconsistent_depth lowest_cost" in " ".join(masks_argv)
    assert "--max_depth_bin_scale" not in argv["final"]  # stage 2's own
    # A repeat is its stage with another seed, in its own folder.
    for stage in ("final", "baseline"):
        repeat = argv[f"{stage}_seed1"]
        expected = argv[stage].replace(f"--model_name {stage} ", f"--model_name {stage}_seed1 ")
        assert repeat == expected.replace("--pytorch_random_seed 0 ", "--pytorch_random_seed 1 ")


def test_table_4_analogue_lists_the_ablation_with_standard_errors():
    metrics = {
        p + n: 0.1 * i for i, n in enumerate(METRIC_NAMES) for p in ("", "static_", "dynamic_")
    }
    metrics.update(images=4, static_images=4, dynamic_images=3, static_abs_rel=0.2)
    stages = [
        "teacher",
        "inconsistent",
        "masks",
        "final",
        "baseline",
        "mi",
        "manydepth",
        "final_seed1",
        "baseline_seed1",
        "manydepth_seed1",
        "manydepth_seed2",
    ]
    report = {key: dict(metrics) for key in stage_table.evaluated_networks(stages)}
    assert "final_teacher_seed1" in report and "mi_seed1" not in report
    report["baseline"]["dynamic_abs_rel"] = 0.5
    report["baseline_seed1"]["dynamic_abs_rel"] = 0.3
    for key, value in (("manydepth", 0.6), ("manydepth_seed1", 0.62), ("manydepth_seed2", 0.64)):
        report[key]["dynamic_abs_rel"] = value
    report["final"]["dynamic_abs_rel"] = 0.1
    report["final_seed1"]["dynamic_abs_rel"] = 0.2
    report["mi"]["dynamic_abs_rel"] = 0.35
    report.update(
        preset="full",
        preset_definition=pipeline_stages.PRESETS["full"],
        constant_depth=metrics,
        initialisation=pipeline_report.INITIALISATION,
        resumed=["mi"],
        report_seconds=3.0,
        mask_quality={
            "mi": {"precision": 0.5, "recall": 0.25, "iou": 0.2},
            "manydepth": {"precision": 0.1, "recall": 0.9, "iou": 0.1},
        },
        stage_seconds={"data": 1.0, "teacher": 2.0, "mi": 4.0},
        schedule={stage: {} for stage in stages},
    )
    pipeline_report.add_ablation(report)
    assert report["ablation"]["baseline"]["seeds"] == ["baseline", "baseline_seed1"]
    assert report["ablation"]["mi"]["standard_error"]["abs_rel"] is None  # one seed
    # Standard errors: std (n - 1) / sqrt(n): 0.02 / sqrt(3), 0.1414 / sqrt(2), 0.0707 / sqrt(2).
    errors = {
        k: report["ablation"][k]["standard_error"]["abs_rel"]
        for k in ("manydepth", "baseline", "final")
    }
    assert errors == pytest.approx({"manydepth": 0.02 / 3**0.5, "baseline": 0.1, "final": 0.05})
    # 0.62 >= 0.4 > 0.35 > 0.15: the paper's order, for the means
    assert report["paper_order_holds"]
    # ManyDepth -> baseline gains 0.22 > 2 x hypot(0.0115, 0.1) = 0.201: real. The steps to
    # and from + M_i (one seed) have no standard error: not real, however large.
    effects = [
        (e["from"], e["to"], round(e["improvement"], 6), e["combined_standard_error"], e["real"])
        for e in report["ablation_effects"]
    ]
    assert effects == [
        ("manydepth", "baseline", 0.22, pytest.approx(0.100664, abs=1e-6), True),
        ("baseline", "mi", 0.05, None, False),
        ("mi", "final", 0.2, None, False),
    ]
    assert not report["paper_order_real"]
    report["baseline_seed1"]["dynamic_abs_rel"] = 0.45  # baseline 0.475 +- 0.025: closer
    pipeline_report.add_ablation(report)
    assert report["ablation_effects"][0]["real"]  # 0.145 > 2 x 0.0276
    report["baseline_seed1"]["dynamic_abs_rel"] = 0.5
    report["baseline"]["dynamic_abs_rel"] = 0.7  # worse than ManyDepth: a real loss
    pipeline_report.add_ablation(report)
    first = report["ablation_effects"][0]
    assert first["improvement"] == pytest.approx(0.02) and not first["real"]  # 0.02 < 2 x 0.1
    report["baseline"]["dynamic_abs_rel"] = 0.5
    report["baseline_seed1"]["dynamic_abs_rel"] = 0.3
    pipeline_report.add_ablation(report)
    # Each multi-frame run beside its own teacher (the same seed's), with its cost volume's use.
    report["baseline_seed1"]["static_abs_rel"] = 0.12
    report["baseline_teacher_seed1"]["static_abs_rel"] = 0.15
    use = {"static_median": 0.02, "static_mean": 0.03, "dynamic_median": 0.04, "dynamic_mean": 0.05}
    report["cost_volume_use"] = {"baseline_seed1": use}
    report["against_teacher"] = pipeline_report.against_teacher(report)
    assert set(report["against_teacher"]) == set(stages[3:])
    row = report["against_teacher"]["baseline_seed1"]
    assert row["static_ratio"] == pytest.approx(0.8) and row["cost_volume_static_median"] == 0.02
    assert report["against_teacher"]["baseline"]["static_ratio"] == pytest.approx(1.0)
    assert report["against_teacher"]["mi"]["cost_volume_static_median"] is None
    text = pipeline_report.report_markdown(report)
    assert (
        "| baseline (no M_i, no M_r), seed 1 | 0.000 | 0.000 | 0.120 | 0.150 | 0.800 | 2.0 % |"
        in text.split("against its own teacher")[1]
    )
    table = text.split("## Table 4 analogue")[1].split("##")[0].splitlines()
    table = table[: next(i for i, line in enumerate(table) if line.startswith("| step |"))]
    rows = [line.split("|")[1:-1] for line in table if line.startswith("| ")]
    assert [row[0].strip() for row in rows] == [
        "method",
        "ManyDepth",
        "Baseline",
        "Baseline + M_i",
        "Baseline + M_i + M_r",
    ]
    assert rows[0][2:] == [" AbsRel ", " RMSE ", " RMSE log ", " δ<1.25 ", " δ<1.25² "]
    assert rows[2][1].strip() == "2" and rows[2][2].strip() == "0.400 ± 0.100"
    assert rows[3][1].strip() == "1" and rows[3][2].strip() == "0.350"
    assert "holds for the means" in text
    assert "| Baseline → Baseline + M_i | +0.050 | - | no |" in text
    assert "| ManyDepth → Baseline | +0.220 | 0.101 | yes |" in text
    assert "| baseline + M_i | " in text and "| baseline (no M_i, no M_r), seed 1 |" in text
    assert "| M_i (stage 3) | 0.500 | 0.250 | 0.200 |" in text
    assert "| mi (resumed) | 4 |" in text and "| total | 7 |" in text
    assert "short run" not in text  # the demo's note
    report["mi"]["dynamic_abs_rel"] = 0.45  # now above the baseline's mean
    pipeline_report.add_ablation(report)
    assert not report["paper_order_holds"]
    assert "does not hold" in pipeline_report.report_markdown(report)


def test_command_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        pipeline.main(
            ["--data_path", str(tmp_path), "--log_dir", str(tmp_path), "--steps_scale", "0"]
        )
    assert error.value.code == 2
    with pytest.raises(SystemExit) as error:
        pipeline.main(["--data_path", str(tmp_path), "--log_dir", str(tmp_path), "--preset", "x"])
    assert error.value.code == 2


def test_learning_curves_are_the_runs_validation_lines(tmp_path):
    for stage, values in (("final", [0.5, 0.4]), ("final_seed1", [0.6, 0.3])):
        (tmp_path / stage).mkdir()
        lines = [{"step": 1, "epoch": 0, "loss": 0.2}]  # a training line: not a point
        lines += [
            {"step": 50 * (i + 1), "epoch": 0, "val/abs_rel": v, "val/dynamic_abs_rel": v / 2}
            for i, v in enumerate(values)
        ]
        text = "".join(json.dumps(line) + "\n" for line in lines)
        (tmp_path / stage / "metrics.jsonl").write_text(text)
    markers_ = {"teacher": {}, "masks": {}, "final": {}, "final_seed1": {}}  # teacher: no log
    curves = report_figures.learning_curves(tmp_path, markers_)
    assert list(curves) == ["final", "final_seed1"]
    assert curves["final_seed1"] == [
        {"step": 50, "val/abs_rel": 0.6, "val/dynamic_abs_rel": 0.3},
        {"step": 100, "val/abs_rel": 0.3, "val/dynamic_abs_rel": 0.15},
    ]
    training = report_figures.training_curves(tmp_path, markers_)
    # The training lines' loss; a term that is 0 on every line is left out.
    assert training["final"] == [{"step": 1, "loss": 0.2}]
    path = report_figures.plot_learning_curves(curves, tmp_path, training=training)
    # one training panel (final, its seed dashed in it) beside the two val panels
    with Image.open(path) as image:
        assert image.size == (1080, 340)
    path = report_figures.plot_learning_curves(curves, tmp_path)
    with Image.open(path) as image:
        assert image.size == (720, 340)


def test_training_curves_keep_the_loss_terms_and_leave_out_the_rest(tmp_path):
    (tmp_path / "teacher").mkdir()
    lines = [
        {"step": s, "epoch": 0, "loss": 1.0 / s, "teacher_photometric": 0.5 / s,
         "photometric": 0.0, "lr": 1e-4, "min_depth_bin": 0.1, "samples_per_s": 2.0}
        for s in (1, 2)
    ] + [{"step": 2, "epoch": 0, "val/abs_rel": 0.3}]  # fmt: skip
    text = "".join(json.dumps(line) + "\n" for line in lines)
    (tmp_path / "teacher" / "metrics.jsonl").write_text(text)
    curves = report_figures.training_curves(tmp_path, {"teacher": {}})
    assert curves == {
        "teacher": [
            {"step": 1, "loss": 1.0, "teacher_photometric": 0.5},
            {"step": 2, "loss": 0.5, "teacher_photometric": 0.25},
        ]
    }
