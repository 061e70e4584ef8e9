"""Stage 3, ``python -m mfdgeo.cli.make_masks``: the written masks are the
library's masks of the networks' depths, a rerun skips finished drives and
redoes unfinished ones, storage and quality summaries are what the files and
the ground truth say, and bad inputs end with one line."""

import json
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import architecture_options
from PIL import Image

import mfdgeo.cli.make_masks as mm
from mfdgeo.data import mask_store
from mfdgeo.data.kitti import load_image, read_split
from mfdgeo.data.mask_store import PackedMasks
from mfdgeo.data.motion_truth import MOVING_KINDS, STATIC, kind_map
from mfdgeo.data.scenes import intrinsics
from mfdgeo.data.transforms import resize
from mfdgeo.engine import networks
from mfdgeo.engine.checkpoint import load_networks, save_weights
from mfdgeo.engine.networks import build_networks, predict_depth
from mfdgeo.masks import (
    depth_inconsistency_mask,
    manydepth_consistency_mask,
    mask_quality,
)
from mfdgeo.tasks import inconsistency

pytestmark = pytest.mark.slow  # module fixtures that train: 52 s

H, W = 64, 96
RAW_W, RAW_H = 128, 64
OPTIONS = architecture_options(recipe="teacher")


def _sharpen(nets, factor=20.0):
    """Random networks predict almost constant depth (a sigmoid near 0.5),
    which makes every mask empty or full: larger disparity weights make
    depth vary from pixel to pixel, so that the masks are mixed."""
    for net in (nets.teacher, nets.depth):
        if net is None:
            continue
        for name, parameter in net.named_parameters():
            if "dispconv" in name and name.endswith("weight"):
                parameter.data *= factor


@pytest.fixture(scope="module")
def setup(module_tmp, synthetic_data):
    root = module_tmp("make_masks")
    data = synthetic_data(sequences=2, frames=6, width=RAW_W, height=RAW_H)  # read only
    torch.manual_seed(0)
    teacher = build_networks(OPTIONS)
    teacher.depth = None  # a teacher run's folder holds the teacher and the pose net
    _sharpen(teacher)
    save_weights(root / "teacher", teacher, OPTIONS)
    options = {**OPTIONS, "recipe": "inconsistent"}
    inconsistent = build_networks(options)
    _sharpen(inconsistent)
    save_weights(root / "inconsistent", inconsistent, options)
    splits = data / "splits" / "synthetic"
    return {
        "root": root,
        "data": data,
        "teacher": root / "teacher",
        "inconsistent": root / "inconsistent",
        "train": read_split(splits / "train_files.txt"),
        # both drives (the split's train lines hold one): for the per-drive tests
        "both": read_split(splits / "train_files.txt") + read_split(splits / "test_files.txt"),
    }


def _argv(setup, out, *extra):
    return [
        "--teacher_folder",
        str(setup["teacher"]),
        "--inconsistent_folder",
        str(setup["inconsistent"]),
        "--data_path",
        str(setup["data"]),
        "--split",
        "synthetic",
        "--dataset",
        "synthetic",
        "--out",
        str(out),
        "--num_workers",
        "0",
        "--device",
        "cpu",
        "--no_progress",
        *extra,
    ]


@pytest.fixture(scope="module")
def cli_run(setup):
    """The command line on the train split, batches of 3 (the test below predicts in one)."""
    out = setup["root"] / "cli"
    summary = mm.main(_argv(setup, out, "--batch_size", "3"))
    return out, summary


@pytest.fixture(scope="module")
def nets(setup):
    return load_networks(setup["teacher"]), load_networks(setup["inconsistent"])


def _frames(setup, entries):
    """Targets, previous frames and K at the networks' size, read here
    without the dataset class: PIL, the resize, the generator's K."""
    images = {0: [], -1: []}
    for folder, frame, _ in entries:
        for offset in (0, -1):
            path = setup["data"] / folder / "image_02" / "data" / f"{frame + offset:010d}.png"
            images[offset].append(resize(load_image(path), H, W).clamp(0, 1))
    K = torch.eye(4)
    K[:3, :3] = torch.from_numpy(intrinsics(RAW_W, RAW_H)).float()
    K[0] *= W / RAW_W
    K[1] *= H / RAW_H
    K = K.expand(len(entries), 4, 4).clone()
    return torch.stack(images[0]), torch.stack(images[-1]), K


def _motion_truth(setup, folder, frame):
    path = setup["data"] / folder / "dynamic_mask" / "image_02" / f"{frame:010d}.png"
    truth = torch.from_numpy(np.asarray(Image.open(path)) == 255)
    return F.interpolate(truth[None, None].float(), size=(H, W), mode="nearest")[0, 0] > 0.5


def test_written_masks_are_the_inconsistency_masks_of_the_networks_depths(setup, cli_run, nets):
    out, summary = cli_run
    teacher, inconsistent = nets
    entries = setup["train"]
    target, previous, K = _frames(setup, entries)
    d_c = predict_depth(teacher, target, K, mode="teacher")["depth"]
    multi = predict_depth(inconsistent, target, K, previous={-1: previous}, mode="multi_frame")
    store = mask_store.MaskStore(out)
    manydepth_file = PackedMasks(mask_store.manydepth_mask_path(out, entries[0][0]))
    expected_all, fitted = [], None
    for j, (folder, frame, side) in enumerate(entries):  # one drive, frames in order
        expected = depth_inconsistency_mask(
            multi["depth"][j : j + 1], d_c[j : j + 1], K[j : j + 1], 2.0, 0.85, fallback=fitted
        )
        if expected.planes[0].source == "fit":
            fitted = expected.planes[0]
        assert torch.equal(store[folder, side, frame], expected.inconsistent[0, 0])
        expected_all.append(expected.inconsistent)
        lowest = F.interpolate(multi["lowest_cost"][j : j + 1], size=(H, W), mode="nearest")
        confident = F.interpolate(multi["confidence"][j : j + 1].float(), size=(H, W)) > 0.5
        consistent = manydepth_consistency_mask(lowest, d_c[j : j + 1], confident)
        assert torch.equal(manydepth_file[folder, side, frame], ~consistent[0, 0])
    written = torch.cat(expected_all)
    assert 0 < written.sum() < written.numel()  # mixed masks: the comparison can fail
    assert summary["frames"] == len(entries) and summary["computed"] == 1


def test_lowest_cost_depth_and_median_alignment_are_options(setup, nets):
    """--inconsistent_depth lowest_cost: D_i is the cost volume's lowest-cost
    depth where it is confident, D_c elsewhere; --alignment median is the
    paper's; masks.json records both."""
    out = setup["root"] / "lowest_cost"
    mm.main(_argv(setup, out, "--inconsistent_depth", "lowest_cost", "--alignment", "median"))
    teacher, inconsistent = nets
    entries = setup["train"]
    target, previous, K = _frames(setup, entries)
    d_c = predict_depth(teacher, target, K, mode="teacher")["depth"]
    multi = predict_depth(inconsistent, target, K, previous={-1: previous}, mode="multi_frame")
    lowest = F.interpolate(multi["lowest_cost"], size=(H, W), mode="nearest")
    confident = F.interpolate(multi["confidence"].float(), size=(H, W)) > 0.5
    d_i = torch.where(confident, lowest, d_c)
    store, fitted, differs = mask_store.MaskStore(out), None, 0
    for j, (folder, frame, side) in enumerate(entries):
        one = slice(j, j + 1)
        expected = depth_inconsistency_mask(
            d_i[one], d_c[one], K[one], alignment="median", fallback=fitted
        )
        if expected.planes[0].source == "fit":
            fitted = expected.planes[0]
        assert torch.equal(store[folder, side, frame], expected.inconsistent[0, 0])
        network = depth_inconsistency_mask(
            multi["depth"][one], d_c[one], K[one], alignment="median", fallback=fitted
        )
        differs += int((network.inconsistent != expected.inconsistent).sum())
    assert differs > 0  # the option changes the masks
    info = json.loads((out / "masks.json").read_text())
    assert (info["alignment"], info["inconsistent_depth"]) == ("median", "lowest_cost")


def test_rerun_skips_finished_drives_and_redoes_a_deleted_one(setup, nets, monkeypatch):
    out = setup["root"] / "resume"
    predicted = []

    def counting(nets, target, *args, **kwargs):
        if kwargs.get("mode") == "teacher":
            predicted.append(target.shape[0])
        return predict_depth(nets, target, *args, **kwargs)

    monkeypatch.setattr(networks, "predict_depth", counting)
    run = dict(batch_size=4, progress=False)
    first = inconsistency.make_masks(*nets, setup["data"], setup["both"], out, **run)
    folders = sorted({e[0] for e in setup["both"]})
    assert first["computed"] == 2 and sum(predicted) == 8
    files = [mask_store.mask_path(out, f) for f in folders]
    stamps = [p.stat().st_mtime_ns for p in files]
    before = [PackedMasks(p) for p in files]

    predicted.clear()
    again = inconsistency.make_masks(*nets, setup["data"], setup["both"], out, **run)
    assert predicted == [] and again["skipped"] == 2 and again["computed"] == 0
    assert [p.stat().st_mtime_ns for p in files] == stamps

    files[1].unlink()  # a run killed inside the second drive leaves no M_i file for it
    third = inconsistency.make_masks(*nets, setup["data"], setup["both"], out, **run)
    assert sum(predicted) == 4 and third["computed"] == 1 and third["skipped"] == 1
    assert files[0].stat().st_mtime_ns == stamps[0]
    redone = PackedMasks(files[1])
    assert redone.keys() == before[1].keys()
    for key in redone.keys():
        assert torch.equal(redone[key], before[1][key])


def test_masks_json_sizes_and_one_bit_storage_beats_png(setup, cli_run, tmp_path):
    out, summary = cli_run
    info = json.loads((out / "masks.json").read_text())
    folders = sorted({e[0] for e in setup["train"]})
    assert info["bytes"] == sum(os.path.getsize(mask_store.mask_path(out, f)) for f in folders)
    assert (info["height"], info["width"], info["frames"]) == (H, W, len(setup["train"]))
    assert (info["alpha"], info["beta"]) == (2.0, 0.85)
    assert info["teacher_folder"] == str(setup["teacher"].resolve())
    # The measured PNG size is that of files PIL writes.
    store = mask_store.MaskStore(out)
    written = 0
    for i, (folder, frame, side) in enumerate(setup["train"]):
        mask = store[folder, side, frame].numpy().astype(np.uint8) * 255
        Image.fromarray(mask).save(tmp_path / f"{i}.png")
        written += os.path.getsize(tmp_path / f"{i}.png")
    assert info["png_bytes"] == written
    assert info["bytes"] < info["png_bytes"] < info["raw_bytes"]


def test_mask_quality_pools_the_counts_of_all_frames(setup, cli_run):
    out, _ = cli_run
    quality = json.loads((out / "mask_quality.json").read_text())
    store = mask_store.MaskStore(out)
    manydepth = PackedMasks(mask_store.manydepth_mask_path(out, setup["train"][0][0]))
    counts = {"mi": np.zeros(3), "manydepth": np.zeros(3)}
    by_kind = {name: {k: np.zeros(2) for k in MOVING_KINDS} for name in counts}  # tp, fn
    static_fp = {name: 0 for name in counts}
    assert len(quality["frames"]) == len(setup["train"])
    for (folder, frame, side), row in zip(setup["train"], quality["frames"], strict=True):
        assert (row["folder"], row["frame"], row["side"]) == (folder, frame, side)
        truth = _motion_truth(setup, folder, frame)
        for name, pred in (
            ("mi", store[folder, side, frame]),
            ("manydepth", manydepth[folder, side, frame]),
        ):
            assert row[name] == pytest.approx(mask_quality(pred, truth))
            counts[name] += [(pred & truth).sum(), (pred & ~truth).sum(), (~pred & truth).sum()]
            kinds = torch.from_numpy(kind_map(setup["data"], folder, side, frame, H, W))
            static_fp[name] += int((pred & (kinds == STATIC)).sum())
            for code, kind in enumerate(MOVING_KINDS):
                by_kind[name][kind] += [
                    (pred & (kinds == code)).sum(),
                    (~pred & (kinds == code)).sum(),
                ]
    assert counts["mi"].sum() > 0
    for name, kinds in by_kind.items():
        for kind, (tp, fn) in kinds.items():
            row = quality[name]["by_kind"][kind]
            assert row["pixels"] == tp + fn and row["fp"] == static_fp[name]
            assert row["recall"] == pytest.approx(tp / (tp + fn) if tp + fn else 1.0)
    for name, (tp, fp, fn) in counts.items():
        overall = quality[name]
        assert overall["precision"] == pytest.approx(tp / (tp + fp))
        assert overall["recall"] == pytest.approx(tp / (tp + fn))
        assert overall["iou"] == pytest.approx(tp / (tp + fp + fn))
    # pooled differs from the mean of the frames' scores (so the test tells them apart)
    mean_iou = np.mean([row["mi"]["iou"] for row in quality["frames"]])
    assert quality["mi"]["iou"] != pytest.approx(mean_iou)


def test_mask_store_gives_every_training_key_and_names_unknown_keys(setup, cli_run):
    out, _ = cli_run
    store = mask_store.MaskStore(out)
    assert (store.height, store.width) == (H, W)
    for folder, frame, side in setup["train"]:
        assert (folder, side, frame) in store
        mask = store[folder, side, frame]
        assert mask.dtype == torch.bool and mask.shape == (H, W)
    keys = [(folder, side, frame) for folder, frame, side in setup["train"]]
    folder = keys[0][0]
    assert store.missing(keys + [(folder, "l", 999)]) == [(folder, "l", 999)]
    for unknown in ((folder, "l", 999), (folder, "r", 1), ("2011_01_01/nowhere", "l", 1)):
        assert unknown not in store
        with pytest.raises(KeyError, match=str(unknown[2])) as error:
            store[unknown]
        assert repr(unknown) in str(error.value)
    assert mask_store.mask_path(out, folder) == out / (folder.replace("/", "__") + ".npz")


def test_a_training_split_opens_its_store_or_names_the_first_frame_without_a_mask(setup, cli_run):
    out, _ = cli_run
    store = mask_store.open_for_split(out, setup["train"])
    folder, frame, side = setup["train"][0]
    assert torch.equal(store[folder, side, frame], mask_store.MaskStore(out)[folder, side, frame])
    others = [e for e in setup["both"] if e not in setup["train"]]
    first = (others[0][0], others[0][2], others[0][1])
    with pytest.raises(ValueError) as error:
        mask_store.open_for_split(out, setup["both"])
    assert str(error.value) == (
        f"--inconsistency_masks {out}: no mask for {len(others)} of {len(setup['both'])} "
        f"training frames, e.g. {first} (run mfdgeo.cli.make_masks on this split)"
    )
    with pytest.raises(FileNotFoundError, match="no mask folder"):
        mask_store.open_for_split(out / "nowhere", setup["train"])


def test_a_frame_without_a_road_takes_the_last_fitted_plane_of_its_drive(setup, monkeypatch):
    """D_c a level road 1.65 m below the camera, except in the second frame
    (a wall): that frame's plane is the first frame's, the others are fits."""
    out = setup["root"] / "planes"

    def road(nets, target, K, *args, mode="multi_frame", **kwargs):
        if mode != "teacher":
            return predict_depth(nets, target, K, *args, mode=mode, **kwargs)
        B = target.shape[0]
        v = torch.arange(H, dtype=torch.float32).reshape(1, 1, H, 1)
        fy, cy = K[:, 1, 1].reshape(B, 1, 1, 1), K[:, 1, 2].reshape(B, 1, 1, 1)
        depth = torch.where(v > cy + 1, 1.65 * fy / (v - cy).clamp(min=1e-3), 80.0)
        depth = depth.clamp(max=80.0).expand(B, 1, H, W).clone()
        depth[1] = 5.0
        return {"depth": depth}

    monkeypatch.setattr(networks, "predict_depth", road)
    teacher, inconsistent = load_networks(setup["teacher"]), load_networks(setup["inconsistent"])
    inconsistency.make_masks(
        teacher, inconsistent, setup["data"], setup["train"], out, batch_size=4, progress=False
    )
    record = json.loads(mask_store.sequence_record_path(out, setup["train"][0][0]).read_text())
    planes = [row["plane"] for row in record["frames"]]
    assert [p["source"] for p in planes] == ["fit", "fallback", "fit", "fit"]
    assert planes[0]["height"] == pytest.approx(1.65, rel=0.02)
    assert planes[1]["height"] == planes[0]["height"]


def test_other_settings_in_the_same_folder_are_refused(setup, cli_run, capsys):
    out, _ = cli_run
    with pytest.raises(SystemExit) as error:
        mm.main(_argv(setup, out, "--alpha", "1.5"))
    assert error.value.code == 2
    message = capsys.readouterr().err.strip()
    assert "masks.json" in message and "alpha" in message and "\n" not in message


@pytest.mark.parametrize(
    "flag, value, expected",
    [
        ("--teacher_folder", "/no/such/teacher", "/no/such/teacher"),
        ("--inconsistent_folder", "/no/such/run", "/no/such/run"),
        ("--data_path", "/no/such/data", "/no/such/data"),
        ("--split", "nosplit", "nosplit"),
        ("--inconsistent_folder", "TEACHER", "holds no multi-frame network"),
    ],
)
def test_bad_inputs_exit_2_with_one_line_naming_them(setup, capsys, flag, value, expected):
    argv = _argv(setup, setup["root"] / "bad")
    value = str(setup["teacher"]) if value == "TEACHER" else value
    argv[argv.index(flag) + 1] = value
    with pytest.raises(SystemExit) as error:
        mm.main(argv)
    assert error.value.code == 2
    message = capsys.readouterr().err.strip()
    assert expected in message and value in message and "\n" not in message
    assert not (setup["root"] / "bad" / "masks.json").exists()
