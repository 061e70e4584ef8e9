"""mfdgeo.engine.run_log: the depth colouring, metrics.jsonl, TensorBoard events,
previews, the disabled logger of the ranks that do not log, and a run
without TensorBoard or matplotlib."""

import io
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import SPARSE_DATA
from helpers import tiny_run as args
from matplotlib import colormaps
from PIL import Image

from mfdgeo.engine import hooks
from mfdgeo.engine.config import parse_config
from mfdgeo.engine.drawing import (
    colorize_depth,
    colorize_mask,
    mask_stats,
    plot_frames,
    preview_panel,
)
from mfdgeo.engine.run_log import RunLogger, read_metrics, tensorboard_tag
from mfdgeo.engine.trainer import Trainer


def luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def test_nearer_is_brighter_and_vmax_is_the_95th_percentile():
    depth = np.tile(np.linspace(1.0, 80.0, 200), (4, 1))  # depth grows to the right
    rgb = colorize_depth(torch.from_numpy(depth).float())
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 200, 3)
    lum = luminance(rgb[0])
    assert lum[0] > lum[-1] + 150  # near bright, far dark
    assert np.all(np.diff(lum) <= 1.0)  # never brighter further away (1: rounding)
    # The 10 nearest of 200 columns (5 %) lie above the 95th percentile of
    # the disparity: they saturate at the top of magma; the farthest is its bottom.
    top = np.round(np.array(colormaps["magma"](1.0)[:3]) * 255)
    bottom = np.round(np.array(colormaps["magma"](0.0)[:3]) * 255)
    assert np.array_equal(rgb[0, :9], np.tile(top, (9, 1)))
    assert not np.array_equal(rgb[0, 12], top)
    assert np.array_equal(rgb[0, -1], bottom)


def test_pixels_without_depth_are_black_and_do_not_change_the_others():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 50.0, size=(6, 7))
    invalid = np.zeros_like(depth, dtype=bool)
    invalid[0, :4] = True
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = 0.0, np.nan, np.inf, -3.0
    rgb = colorize_depth(depth)
    assert np.all(rgb[invalid] == 0)
    # The valid pixels alone, as a [1, N] image, get the same colours.
    alone = colorize_depth(depth[~invalid][None])
    assert np.array_equal(rgb[~invalid], alone[0])
    assert np.all(colorize_depth(np.zeros((3, 4))) == 0)
    assert np.all(colorize_depth(np.full((3, 4), np.nan)) == 0)
    assert colorize_depth(np.full((1, 3, 4), 5.0)).shape == (3, 4, 3)  # [1, H, W], one depth


def test_colorize_mask_is_white_on_black():
    mask = torch.tensor([[True, False], [False, True]])
    rgb = colorize_mask(mask)
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 2, 3)
    assert np.all(rgb[0, 0] == 255) and np.all(rgb[1, 1] == 255)
    assert np.all(rgb[0, 1] == 0) and np.all(rgb[1, 0] == 0)
    assert np.array_equal(colorize_mask(np.array([[0.0, 0.9]])), colorize_mask([[False, True]]))


def test_preview_panel_stacks_image_depths_and_resized_masks():
    H, W = 64, 96
    image = torch.rand(3, H, W)
    mask = torch.zeros(1, H // 2, W // 2, dtype=torch.bool)
    mask[..., :, W // 4 :] = True  # the right half, at half resolution
    depth = torch.full((1, H, W), 10.0)
    depth[..., : H // 2, :] = 2.0  # the top half is near
    panel = preview_panel(image, {"depth": depth, "teacher": depth[0]}, {"auto": mask})
    assert panel.dtype == np.uint8 and panel.shape == (4 * H, W, 3)
    assert np.array_equal(
        panel[:H], np.round(image.numpy() * 255).astype(np.uint8).transpose(1, 2, 0)
    )
    depth_tile = panel[H : 2 * H]
    assert luminance(depth_tile[H // 2 - 2, W // 2]) > luminance(depth_tile[-1, W // 2]) + 100
    mask_tile = panel[3 * H :]
    assert np.all(mask_tile[H // 2 :, W // 2 :] == 255)  # below the title, right half
    assert np.all(mask_tile[H // 2 :, : W // 2] == 0)


def test_metrics_lines_parse_and_a_second_logger_appends(tmp_path):
    with RunLogger(tmp_path, tensorboard=False) as logger:
        logger.log_scalars(1, {"loss": torch.tensor(0.5), "lr": 1e-4}, epoch=0)
        logger.log_scalars(2, {"loss": 0.25, "photometric/0": np.float32(0.125)}, epoch=0)
    with RunLogger(tmp_path, tensorboard=False) as logger:  # the resumed run
        logger.log_scalars(3, {"min_depth_bin": 0.75}, epoch=1)
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["step"] for r in records] == [1, 2, 3]
    assert [r["epoch"] for r in records] == [0, 0, 1]
    assert records[0]["loss"] == 0.5 and records[0]["lr"] == 1e-4
    assert records[1]["photometric/0"] == 0.125 and records[2]["min_depth_bin"] == 0.75
    assert all(abs(r["time"] - time.time()) < 60 for r in records)
    assert read_metrics(tmp_path) == records == read_metrics(tmp_path / "metrics.jsonl")


def test_every_line_is_on_disk_before_close_and_a_cut_line_is_dropped(tmp_path):
    logger = RunLogger(tmp_path, tensorboard=False)
    logger.log_scalars(1, {"loss": 1.0})
    # Read by someone else while the run goes on (or after it is killed).
    assert json.loads((tmp_path / "metrics.jsonl").read_text())["loss"] == 1.0
    logger.close()
    with open(tmp_path / "metrics.jsonl", "a") as handle:
        handle.write('{"step": 2, "lo')  # killed mid-line
    assert [r["step"] for r in read_metrics(tmp_path)] == [1]
    with RunLogger(tmp_path, tensorboard=False) as logger:
        logger.log_scalars(2, {"loss": 0.5})
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2]
    with open(tmp_path / "metrics.jsonl", "a") as handle:
        handle.write('{"step": 3, "loss": 0.25}')  # whole, killed before its newline
    with RunLogger(tmp_path, tensorboard=False) as logger:
        logger.log_scalars(4, {"loss": 0.125})
    assert [r["step"] for r in read_metrics(tmp_path)] == [1, 2, 3, 4]
    with open(tmp_path / "metrics.jsonl", "a") as handle:
        handle.write("garbage\n")
        handle.write('{"step": 3}\n')
    with pytest.raises(ValueError, match="metrics.jsonl:5"):
        read_metrics(tmp_path)


def test_nan_and_reserved_names(tmp_path):
    with RunLogger(tmp_path, tensorboard=False) as logger:
        logger.log_scalars(1, {"loss": float("nan")})
        with pytest.raises(ValueError, match="step"):
            logger.log_scalars(2, {"step": 3.0})
        with pytest.raises(ValueError, match="'loss'"):
            logger.log_scalars(2, {"loss": "high"})
    assert np.isnan(read_metrics(tmp_path)[0]["loss"])


def test_tensorboard_events_hold_the_scalars_and_images(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with RunLogger(tmp_path) as logger:
        logger.log_scalars(10, {"loss": 0.5, "loss/photometric": 0.25}, epoch=0)
        logger.log_scalars(20, {"loss": 0.375}, epoch=0)
        image = np.zeros((8, 12, 3), dtype=np.uint8)
        logger.log_images(20, {"preview": image, "input": torch.rand(3, 16, 24)})
    events = list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert len(events) == 1
    accumulator = EventAccumulator(str(events[0]), size_guidance={"images": 0, "scalars": 0})
    accumulator.Reload()
    assert {"train/loss", "train/loss/photometric"} <= set(accumulator.Tags()["scalars"])
    assert [(e.step, e.value) for e in accumulator.Scalars("train/loss")] == [
        (10, 0.5),
        (20, 0.375),
    ]
    assert [(e.step, e.value) for e in accumulator.Scalars("train/loss/photometric")] == [
        (10, 0.25)
    ]
    (preview,) = accumulator.Images("preview")
    assert (preview.step, preview.width, preview.height) == (20, 12, 8)
    (tensor_image,) = accumulator.Images("input")
    assert (tensor_image.width, tensor_image.height) == (24, 16)


def test_disabled_logger_writes_nothing(tmp_path):
    run_dir = tmp_path / "rank1"
    logger = RunLogger(run_dir, enabled=False)
    logger.log_scalars(1, {"loss": 1.0}, epoch=0)
    logger.log_images(1, {"x": np.zeros((4, 4, 3), dtype=np.uint8)})
    assert logger.write_preview(0, torch.rand(3, 8, 8), {"d": torch.ones(8, 8)}) is None
    bar = logger.progress(range(3), desc="epoch 0")
    assert list(bar) == [0, 1, 2]
    bar = logger.progress(total=5, initial=2)
    bar.set_postfix(loss=0.1, samples_s=3.0)
    bar.update(1)
    bar.close()
    logger.close()
    assert not run_dir.exists()


def test_progress_bar_counts_from_initial(tmp_path):
    with RunLogger(tmp_path, tensorboard=False) as logger:
        bar = logger.progress(total=10, desc="train", initial=4)
        bar.set_postfix(loss=0.5, samples_s=12.0)
        bar.update(1)
        assert (bar.n, bar.total) == (5, 10)
        bar.close()


def test_without_tensorboard_one_warning_and_metrics_still_written(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with RunLogger(tmp_path) as logger:
            for step in range(3):
                logger.log_scalars(step, {"loss": 1.0 / (step + 1)})
            logger.log_images(2, {"x": np.zeros((4, 4, 3), dtype=np.uint8)})
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "TensorBoard" in messages[0]
    assert [r["loss"] for r in read_metrics(tmp_path)] == [1.0, 0.5, 1.0 / 3]
    assert not (tmp_path / "tensorboard").exists()


def test_without_matplotlib_no_preview_and_one_warning(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with RunLogger(tmp_path, tensorboard=False) as logger:
            for epoch in range(2):
                assert (
                    logger.write_preview(epoch, torch.rand(3, 8, 8), {"d": torch.ones(8, 8)})
                    is None
                )
            logger.log_scalars(0, {"loss": 1.0})
    assert len(caught) == 1 and "matplotlib" in str(caught[0].message)
    assert not (tmp_path / "previews").exists() and len(read_metrics(tmp_path)) == 1


def test_preview_png_has_the_panel_size(tmp_path):
    H, W = 32, 48
    with RunLogger(tmp_path, tensorboard=False) as logger:
        path = logger.write_preview(
            3,
            torch.rand(3, H, W),
            {"depth": torch.rand(1, H, W) + 1.0, "teacher": torch.rand(H, W) + 1.0},
            {"automask": torch.rand(H // 2, W // 2) > 0.5},
        )
    assert path == tmp_path / "previews" / "epoch_003.png"
    with Image.open(path) as picture:
        assert picture.size == (W, 4 * H) and picture.mode == "RGB"


def scalar_tags(run_dir) -> set:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for events in (Path(run_dir) / "tensorboard").glob("events.out.tfevents.*"):
        accumulator = EventAccumulator(str(events), size_guidance={"scalars": 0})
        accumulator.Reload()
        tags |= set(accumulator.Tags()["scalars"])
    return tags


def test_tensorboard_tags_are_grouped_and_metrics_keep_their_names(tmp_path):
    scalars = {
        "loss": 0.5,
        "teacher_photometric": 0.25,
        "photometric": 0.0,
        "lr": 1e-4,
        "min_depth_bin": 0.1,
        "max_depth_bin": 10.0,
        "samples_per_s": 3.0,
        "val/abs_rel": 0.3,
    }
    with RunLogger(tmp_path) as logger:
        logger.log_scalars(1, scalars, epoch=0, tensorboard_skip=("photometric",))
    assert scalar_tags(tmp_path) == {
        "train/loss",
        "train/teacher_photometric",
        "lr/lr",
        "depth_range/min_depth_bin",
        "depth_range/max_depth_bin",
        "train/samples_per_s",
        "val/abs_rel",
    }
    (line,) = read_metrics(tmp_path)
    assert {k: line[k] for k in scalars} == scalars  # metrics.jsonl: the plain names, all
    assert tensorboard_tag("val/dynamic_abs_rel") == "val/dynamic_abs_rel"
    assert tensorboard_tag("loss/photometric") == "train/loss/photometric"


def test_mask_stats_coverage_and_iou():
    mask = np.zeros((4, 5), dtype=bool)
    mask[0, :4] = True  # 4 pixels
    truth = np.zeros((4, 5), dtype=bool)
    truth[0, 2:] = True  # 3 pixels, 2 shared: union 5
    assert mask_stats(mask, truth) == {"coverage": pytest.approx(4 / 20), "iou": 0.4}
    assert mask_stats(mask) == {"coverage": pytest.approx(0.2), "iou": None}
    assert mask_stats(np.zeros((4, 5)), np.zeros((4, 5)))["iou"] is None


def fake_frame(seed: int, H: int = 64, W: int = 192) -> dict:
    g = torch.Generator().manual_seed(seed)
    depth = 1 + 9 * torch.rand(H, W, generator=g)
    motion = torch.rand(H, W, generator=g) > 0.7
    masks = {"M_i": torch.rand(H, W, generator=g) > 0.5, "true motion": motion}
    return {
        "name": f"frame {seed}",
        "image": torch.rand(3, H, W, generator=g),
        "gt": depth,
        "depths": {"D_c": depth * 1.1, "D_i": depth * 0.9, "final": depth},
        "error": torch.rand(H, W, generator=g) * 0.3,
        "masks": masks,
        "mask_stats": {k: mask_stats(m, motion) for k, m in masks.items()},
    }


def test_frame_panel_has_a_row_per_frame_and_is_small(tmp_path, monkeypatch):
    import matplotlib.figure

    made = []
    original = matplotlib.figure.Figure.savefig

    def savefig(self, *args, **kwargs):
        made.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    path = plot_frames([fake_frame(i) for i in range(3)], tmp_path / "frames.png")
    assert path.is_file() and path.stat().st_size < 300_000
    (figure,) = made
    images = [axis for axis in figure.axes if axis.get_images()]
    # Per frame: image, truth, 3 depths, error, 2 masks; one depth colour bar and one
    # error colour bar per frame (the colour bars hold no image).
    assert len(images) == 3 * 8
    titles = [axis.get_title() for axis in images]
    assert sum(t.startswith("image") for t in titles) == 3
    assert sum("IoU 1.00" in t for t in titles) == 3  # the true motion against itself
    depth_scales = {axis.get_images()[0].get_clim() for axis in images[1:5]}
    assert len(depth_scales) == 1  # truth and the depths of a frame: one colour scale
    assert len(figure.axes) == 3 * 8 + 3 * 2


@pytest.fixture(scope="module")
def teacher_run(synthetic_data, tmp_path_factory):
    """Two epochs of the teacher recipe (3 steps each); the previews' images
    and the stderr it printed."""
    data = synthetic_data(**SPARSE_DATA)
    log_dir = tmp_path_factory.mktemp("teacher_run")
    argv = args(data, log_dir, "teacher", "--recipe", "teacher", "--num_epochs", "2")
    trainer = Trainer(parse_config(argv))
    previews = []
    original = RunLogger.write_preview

    def record(self, epoch, image, depths, masks=None):
        previews.append((epoch, image.clone()))
        return original(self, epoch, image, depths, masks)

    stderr = io.StringIO()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(RunLogger, "write_preview", record)
        patch.setattr(sys, "stderr", stderr)
        trainer.train()
    return trainer, previews, stderr.getvalue()


def test_preview_is_the_same_val_frame_every_epoch(teacher_run):
    trainer, previews, _ = teacher_run
    assert [epoch for epoch, _ in previews] == [0, 1]
    val_image = trainer.data.val[0][("color", 0, 0)]
    for _, image in previews:
        assert torch.equal(image, val_image)
    train = trainer.data.train
    train_images = [train[i][("color", 0, 0)] for i in range(len(train))]
    assert not any(torch.equal(previews[0][1], image) for image in train_images)
    for epoch in (0, 1):
        assert (trainer.run_dir / "previews" / f"epoch_{epoch:03d}.png").is_file()


def test_one_validation_line_per_epoch_on_stderr(teacher_run):
    trainer, _, stderr = teacher_run
    lines = [line for line in stderr.splitlines() if " val: " in line]
    assert [line.split(" (")[0] for line in lines] == ["epoch 0", "epoch 1"]
    logged = [line for line in read_metrics(trainer.run_dir) if "val/abs_rel" in line]
    for line, record in zip(lines, logged, strict=True):
        assert f"AbsRel {record['val/abs_rel']:.4f}" in line
        assert f"static {record['val/static_abs_rel']:.4f}" in line
        assert f"dynamic {record['val/dynamic_abs_rel']:.4f}" in line


def test_teacher_run_logs_no_multi_frame_terms_to_tensorboard(teacher_run):
    trainer, _, _ = teacher_run
    tags = scalar_tags(trainer.run_dir)
    assert {"train/loss", "train/teacher_photometric", "lr/lr", "val/abs_rel"} <= tags
    assert not {f"train/{term}" for term in hooks.MULTI_FRAME_TERMS} & tags
    groups = {tag.split("/")[0] for tag in tags}
    assert groups <= {"train", "val", "lr", "depth_range"}
    # metrics.jsonl keeps every recipe's columns
    first = read_metrics(trainer.run_dir)[0]
    assert set(hooks.MULTI_FRAME_TERMS) <= set(first)
