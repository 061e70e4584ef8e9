"""The benchmark scripts run and report what the README quotes (no timing
is asserted: speed is measured in benchmarks/, never in unit tests)."""

import json

import pytest
from helpers import architecture_options, run_benchmark

pytestmark = pytest.mark.slow  # 11 benchmark scripts in subprocesses: 310 s


@pytest.mark.requires_cpp
def test_costvolume_benchmark_reports_every_backend_and_thread_count():
    report = json.loads(
        run_benchmark(
            "costvolume",
            "-B",
            "1",
            "-C",
            "4",
            "-H",
            "8",
            "-W",
            "12",
            "-D",
            "5",
            "-S",
            "2",
            "--threads",
            "1,2",
            "--repeats",
            "2",
            "--json",
        )
    )
    assert report["op"] == "cost_volume"
    assert "B=1 C=4 H=8 W=12 D=5 S=2" in report["setting"]
    seen = {(row["backend"], row["threads"]) for row in report["rows"]}
    assert seen == {("reference", 1), ("cpp", 1), ("reference", 2), ("cpp", 2)}
    for row in report["rows"]:
        assert row["forward_ms"] > 0 and row["backward_ms"] > 0
        assert row["total_ms"] == pytest.approx(row["forward_ms"] + row["backward_ms"])
        assert row["peak_mb"] is None or row["peak_mb"] >= 0
    assert {"speedup_forward_2t", "speedup_total_2t", "cpp_scaling_2t_over_1t"} <= set(
        report["ratios"]
    )


def test_costvolume_benchmark_prints_a_table():
    lines = run_benchmark(
        "costvolume",
        "-B",
        "1",
        "-C",
        "2",
        "-H",
        "6",
        "-W",
        "8",
        "-D",
        "3",
        "--threads",
        "1",
        "--repeats",
        "1",
        "--backends",
        "reference",
        "--no-memory",
    ).splitlines()
    assert lines[0].startswith("cost_volume: B=1 C=2 H=6 W=8 D=3 S=1 float32")
    header = next(i for i, line in enumerate(lines) if line.startswith("backend"))
    assert lines[header + 1].split()[:2] == ["reference", "1"]


@pytest.mark.requires_cpp
def test_warp_benchmark_compares_with_monodepth2():
    tiny = ("-B", "1", "-H", "8", "-W", "12", "--threads", "1", "--repeats", "1", "--json")
    report = json.loads(run_benchmark("backproject_warp", *tiny))
    assert report["op"] == "backproject_warp"
    assert {row["backend"] for row in report["rows"]} == {"reference", "cpp", "monodepth2"}
    assert "speedup_total_1t" in report["ratios"]


@pytest.mark.requires_cpp
@pytest.mark.parametrize("op", ["ssim", "photometric_error"])
def test_image_pair_benchmarks_are_named_after_their_op(op):
    tiny = ("-B", "1", "-H", "8", "-W", "12", "--threads", "1", "--repeats", "1", "--json")
    report = json.loads(run_benchmark(op, *tiny))
    assert report["op"] == op and "B=1 C=3 H=8 W=12" in report["setting"]
    assert {row["backend"] for row in report["rows"]} == {"reference", "cpp"}
    assert all(row["peak_mb"] is None or row["peak_mb"] >= 0 for row in report["rows"])


@pytest.mark.requires_cpp
def test_multiframe_benchmark_times_each_configuration():
    tiny = ("-B", "1", "-H", "64", "-W", "96", "--repeats", "1", "--no-memory", "--json")
    report = json.loads(run_benchmark("multiframe", "--backends", "grad_on,grad_off", *tiny))
    assert report["op"] == "multiframe_training_step"
    assert [row["backend"] for row in report["rows"]] == ["grad_on", "grad_off"]
    assert all(row["backward_ms"] > 0 for row in report["rows"])


def test_training_benchmark_reports_every_recipe():
    report = json.loads(
        run_benchmark(
            "training",
            "--steps",
            "3",
            "--threads",
            "1",
            "--configs",
            "96x64x2",
            "--no_resume",
            "--json",
        )
    )
    recipes = [r["recipe"] for r in report["training"]]
    assert recipes == ["teacher", "manydepth", "inconsistent"]
    for record in report["training"]:
        assert record["samples_per_s"] > 0 and record["peak_mb"] > 100
        assert (record["width"], record["height"], record["batch"]) == (96, 64, 2)
    assert report["resume"] is None  # timed in the README's run, skipped here for time


def test_mask_diagnosis_counts_the_parts_of_m_i_on_moving_pixels(tmp_path, synthetic_data):
    import numpy as np
    import torch

    from mfdgeo.data.loading import data_motion_masks
    from mfdgeo.engine.checkpoint import save_weights
    from mfdgeo.engine.networks import build_networks

    data = synthetic_data(sequences=2, frames=5, width=96, height=64)
    options = architecture_options(num_depth_bins=8, cost_volume_grad=False)
    torch.manual_seed(0)
    nets = build_networks(options)
    nets.min_depth_bin, nets.max_depth_bin = 1.0, 40.0
    save_weights(tmp_path / "w", nets, options)  # its teacher is D_c, its network D_i
    w = str(tmp_path / "w")
    report = json.loads(
        run_benchmark(
            "mask_diagnosis",
            "--teacher_folder",
            w,
            "--inconsistent_folder",
            w,
            "--data_path",
            str(data),
            "--every",
            "2",
            "--json",
        )
    )
    lines = (data / "splits" / "synthetic" / "train_files.txt").read_text().split()
    entries = [(lines[i], int(lines[i + 1]), lines[i + 2]) for i in range(0, len(lines), 3)]
    frames = entries[::2]
    motion = data_motion_masks(data, frames)  # 64 x 96 already
    moving = sum(int(np.asarray(motion[i]).sum()) for i in range(len(frames)))
    assert report["frames"] == len(frames) and report["moving_pixels"] == moving > 0
    assert report["moving_pixels"] + report["static_pixels"] == len(frames) * 64 * 96
    for region in ("moving", "static"):
        part = {p: report[f"{p}_of_{region}"] for p in ("over", "under", "ground", "inconsistent")}
        assert all(0 <= v <= 1 for v in part.values())
        # M_i = (M_o or M_u) and M_g
        assert part["inconsistent"] <= min(part["ground"], part["over"] + part["under"]) + 1e-12
    quantiles = list(report["moving_ratio_quantiles"].values())
    assert len(quantiles) == 5 and quantiles == sorted(quantiles)


@pytest.mark.requires_cpp
def test_train_step_benchmark_reports_both_configurations():
    records = json.loads(
        run_benchmark(
            "train_step",
            "--configs",
            "64x64x1",
            "--recipes",
            "teacher",
            "--repeats",
            "1",
            "--warmup",
            "0",
            "--no_memory",
            "--json",
        )
    )
    assert [r["config"] for r in records] == ["mfdgeo", "manydepth-style"]
    for r in records:
        assert (r["recipe"], r["width"], r["height"], r["batch"]) == ("teacher", 64, 64, 1)
        assert r["step_ms"] >= r["forward_ms"] > 0 and r["backward_ms"] > 0
        assert r["step_ms"] >= r["step_min_ms"] > 0
        assert r["peak_mb"] is None  # --no_memory (the memory path: the op benchmarks' tests)
    fast, slow = records
    assert fast["speedup"] == pytest.approx(slow["step_ms"] / fast["step_ms"])


@pytest.mark.requires_cpp
def test_train_step_profile_attributes_forward_and_backward_to_each_part():
    import mfdgeo.ops
    from benchmarks import train_step
    from benchmarks.step_inputs import synthetic_batch, trainer_options
    from mfdgeo.engine.trainer import Trainer

    opt = trainer_options("final", 64, 64, 1, 8)
    opt.threads = None
    trainer = Trainer(opt, load_data=False)
    batch = synthetic_batch(opt)
    for backend in ("auto", "reference"):  # the C++ ops, then their references
        with mfdgeo.ops.use_backend(backend):
            shares = train_step.profile_step(trainer, batch)
        assert set(shares) == {*train_step.PARTS, "other"}
        assert sum(shares.values()) == pytest.approx(1.0)
        assert shares["networks"] > 0.2 and shares["optimiser"] > 0
        for part in ("cost volume", "warps", "photometric errors", "mask logic"):
            assert shares[part] > 0, (backend, part)
    # The wrappers are gone afterwards.
    assert "forward" not in vars(trainer.nets.depth)
    assert mfdgeo.ops.cost_volume.__module__ == "mfdgeo.ops._cost_volume"


@pytest.mark.requires_cpp
def test_inference_benchmark_reports_frames_per_second():
    records = json.loads(
        run_benchmark(
            "inference",
            "--sizes",
            "64x64",
            "--repeats",
            "1",
            "--precision",
            "float32",
            "--no_memory",
            "--json",
        )
    )
    assert [r["config"] for r in records] == ["mfdgeo", "manydepth-style", "teacher"]
    for r in records:
        assert r["batch"] == 1 and r["fps"] == pytest.approx(1000.0 / r["ms"])
        assert r["ms"] >= r["min_ms"] > 0
    assert records[0]["fps_ratio"] == pytest.approx(records[0]["fps"] / records[1]["fps"])


def test_predict_video_benchmark_splits_the_time_into_its_parts():
    report = json.loads(
        run_benchmark(
            "predict_video",
            "--frames",
            "3",
            "--size",
            "96x64",
            "--networks",
            "manydepth",
            "--threads",
            "1",
            "--json",
        )  # fmt: skip
    )
    (record,) = report["records"]
    assert record["frames"] == 3 and record["network"] == "manydepth"
    parts = record["seconds_by_part"]
    assert set(parts) == {"decode", "predict", "draw", "encode"} and parts["predict"] > 0
    assert sum(parts.values()) <= record["seconds"] + 0.02  # printed to 0.01 s
    assert record["frames_per_s"] == pytest.approx(3 / record["seconds"], rel=0.05)


def test_gpu_benchmark_runs_every_op_and_step_configuration(tmp_path):
    """benchmarks/gpu.py at tiny sizes on the CPU (the GPU check runs it at
    full size on CUDA): the ops on Triton in its interpreter and in torch, and
    the training steps' configurations that differ from the trainer's defaults
    (on CPU tensors the "triton" step would be the C++ kernels' one)."""
    out = tmp_path / "gpu.json"
    stdout = run_benchmark(
        "gpu", "--tiny", "--device", "cpu", "--repeats", "1", "--step_repeats", "1",
        "--warmup", "0", "--recipes", "final", "--step_configs", "chunked,manydepth-style",
        "--json", str(out),
    )  # fmt: skip
    rows = json.loads(out.read_text())
    steps = {(r["name"], r["config"]) for r in rows if r["part"] == "step"}
    assert steps == {("final", "chunked"), ("final", "manydepth-style")}
    assert all(r["step_ms"] > 0 for r in rows if r["part"] == "step")
    rows = [r for r in rows if r["part"] == "op"]
    configs = {(r["name"], r["config"]) for r in rows}
    assert configs == {
        ("cost_volume", "triton"), ("cost_volume", "chunked"), ("cost_volume", "manydepth"),
        ("backproject_warp", "triton"), ("backproject_warp", "torch"),
        ("ssim", "triton"), ("ssim", "torch"),
        ("photometric_error", "triton"), ("photometric_error", "torch"),
    }  # fmt: skip
    assert all(r["forward_ms"] > 0 and r["backward_ms"] > 0 for r in rows)
    assert "| cost_volume (op) | chunked |" in stdout and "Triton's speed-up" in stdout
