"""mfdgeo.cli.evaluate and its library mfdgeo.tasks.evaluation: its numbers against an
independent path through the data (images, ground truth and masks read here with PIL, depth from
predict_depth, metrics from mfdgeo.metrics.evaluate_dataset), its flags, the
Eigen layout and crop, ManyDepth folders, and one-line errors."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import architecture_options
from PIL import Image

from mfdgeo.cli import evaluate as ev
from mfdgeo.data.cityscapes import CityscapesEvalDataset
from mfdgeo.data.loading import export_ground_truth as export
from mfdgeo.engine import device, networks
from mfdgeo.engine.checkpoint import save_weights
from mfdgeo.engine.networks import batch_depth, build_networks, iter_depth, predict_depth
from mfdgeo.metrics import METRIC_NAMES, REGIONS, evaluate_dataset, evaluate_depth
from mfdgeo.models import save_manydepth
from mfdgeo.tasks import evaluation

pytestmark = pytest.mark.slow  # module fixtures that train: 45 s

W, H = 128, 64
DATE = "2011_01_01"
DRIVE = f"{DATE}/{DATE}_drive_0001_sync"
FRAMES = [1, 2, 3, 4]  # the test lines: frames 0 and 5 lack a neighbour on one side
BATCH = "4"  # one batch, as the reference: float32 convolutions differ slightly across batch sizes
CAMERA = torch.tensor(
    [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]
)  # mfdgeo.cli.synthetic's K / size


def network_options(**changes) -> dict:
    return architecture_options(width=W, **changes)


def random_networks(seed: int, **changes):
    torch.manual_seed(seed)
    nets = build_networks(network_options(**changes)).eval()
    nets.min_depth_bin, nets.max_depth_bin = 0.5, 40.0
    with torch.no_grad():
        # A random network barely listens to its cost volume: amplify it, so
        # that the matching flags move the metrics far beyond the tolerances.
        nets.depth.reduce[0].weight[:, -16:] *= 100
    return nets


@pytest.fixture(scope="module")
def data(synthetic_data, module_tmp):
    # Its first drive's frames as the test split (a copy: the split is rewritten).
    root = synthetic_data(into=module_tmp("synthetic"), sequences=2, frames=6, width=W, height=H)
    lines = "".join(f"{DRIVE} {f} l\n" for f in FRAMES)
    (root / "splits" / "synthetic" / "test_files.txt").write_text(lines)
    return root


@pytest.fixture(scope="module")
def fused(module_tmp):
    """This project's network (fusion, HRNet-18 teacher) and its weights folder."""
    nets = random_networks(1)
    folder = module_tmp("fused")
    save_weights(folder, nets, network_options())
    return nets, folder


@pytest.fixture(scope="module")
def default(data, fused):
    """The fused network's depths and metrics without flags, computed here."""
    depths = reference_depths(fused[0], data)
    return depths, expected(data, depths)


def read_image(root, frame: int) -> torch.Tensor:
    path = root / DRIVE / "image_02" / "data" / f"{frame:010d}.png"
    if not path.is_file():  # ManyDepth loads a missing neighbour as a black frame
        return torch.zeros(3, H, W)
    pixels = np.asarray(Image.open(path).convert("RGB"), np.float32) / 255
    return torch.from_numpy(pixels).permute(2, 0, 1)


def read_png(root, kind: str, frame: int) -> np.ndarray:
    return np.asarray(Image.open(root / DRIVE / kind / "image_02" / f"{frame:010d}.png"))


def reference_depths(nets, root, mode="multi_frame", offset=-1, offsets=None) -> np.ndarray:
    """[N, H, W] depth of the test frames matched against ``offsets``
    (default ``[offset]``), computed here."""
    offsets = offsets or [offset]
    target = torch.stack([read_image(root, f) for f in FRAMES])
    static = mode == "static_camera"
    chain = [*range(-1, min(offsets) - 1, -1), *range(1, max(offsets) + 1)]
    neighbours = {
        o: target if static else torch.stack([read_image(root, f + o) for f in FRAMES])
        for o in chain
    }
    K = torch.eye(4).repeat(len(FRAMES), 1, 1)
    K[:, :3, :3] = CAMERA * torch.tensor([[W], [H], [1.0]])
    out = predict_depth(nets, target, K, neighbours, mode, offsets=offsets)
    return out["depth"][:, 0].numpy()


def image_scaled(gts, depths, masks, crop=None) -> dict:
    """Region metrics with each image's full-image median scale: the ratio
    from evaluate_depth on the whole image, then the region alone (ground
    truth zeroed elsewhere) at that fixed scale."""
    per_image = []
    for gt, depth, mask in zip(gts, depths, masks, strict=True):
        _, ratio = evaluate_depth(gt, depth, crop=crop)
        errors, _ = evaluate_depth(
            np.where(mask, gt, 0), depth, crop=crop, median_scaling=False, fixed_scale=ratio
        )
        if errors is not None:
            per_image.append(errors)
    out = {name: float(np.mean([e[name] for e in per_image])) for name in METRIC_NAMES}
    return {**out, "images": len(per_image)}


def expected(root, depths, crop=None, gts=None) -> dict:
    """Full-image, dynamic and static metrics: each region scaled on its own
    by evaluate_dataset (the ground truth zeroed elsewhere), and with the
    image's scale by :func:`image_scaled`."""
    if gts is None:
        gts = [read_png(root, "proj_depth/groundtruth", f) / 256.0 for f in FRAMES]
    masks = [read_png(root, "dynamic_mask", f) > 0 for f in FRAMES]
    out = {}
    for prefix, keep in (
        ("", None),
        ("dynamic_region_scaled_", True),
        ("static_region_scaled_", False),
    ):
        region = gts
        if keep is not None:
            region = [np.where(m == keep, g, 0) for g, m in zip(gts, masks, strict=True)]
        found = evaluate_dataset(region, list(depths), crop=crop)
        out.update({prefix + name: found[name] for name in METRIC_NAMES})
        out[prefix + "images"] = found["images"]
    for prefix, keep in (("dynamic_", True), ("static_", False)):
        found = image_scaled(gts, list(depths), [m == keep for m in masks], crop)
        out.update({prefix + name: found[name] for name in (*METRIC_NAMES, "images")})
    return out


def assert_metrics(result: dict, wanted: dict) -> None:
    for key, value in wanted.items():
        assert result[key] == pytest.approx(value, abs=1e-9, rel=0), key


def cli(tmp_path, *argv) -> dict:
    out = tmp_path / "metrics.json"
    ev.main([*argv, "--json", str(out), "--num_workers", "0", "--batch_size", BATCH])
    return json.loads(out.read_text())


def test_synthetic_metrics_match_an_independent_computation(data, fused, default, tmp_path, capsys):
    folder = shutil.copytree(fused[1], tmp_path / "weights")
    result = cli(
        tmp_path,
        "--load_weights_folder",
        str(folder),
        "--data_path",
        str(data),
        "--eval_split",
        "synthetic",
        "--save_pred_disps",
    )
    regions = [p + name for p in REGIONS for name in METRIC_NAMES]
    assert set(regions) <= set(result)
    assert_metrics(result, default[1])
    assert result["images"] == result["dynamic_images"] == len(FRAMES)
    assert result["mode"] == "multi" and result["missing_source_frames"] == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith(" Scaling ratios | med: ") for line in lines)
    header = lines.index("  " + "".join(f"{name:>8} | " for name in METRIC_NAMES))
    row = [float(v) for v in lines[header + 1].rstrip("\\").split("&")[1:]]
    assert row == pytest.approx([result[name] for name in METRIC_NAMES], abs=5e-4)
    assert "dynamic regions, image-scaled" in lines[header + 2]
    assert "static regions, image-scaled" in lines[header + 4]
    assert "dynamic regions, each scaled on its own" in lines[header + 6]
    # --save_pred_disps: ManyDepth's disparities (1 / depth) beside the weights.
    disps = np.load(folder / "multi_synthetic_split.npy")
    assert disps.shape == (len(FRAMES), H, W)
    np.testing.assert_allclose(1 / disps, default[0], rtol=1e-6)


@pytest.mark.parametrize(
    "flags, reference",
    [
        ({"mode": "teacher"}, {"mode": "teacher"}),
        ({"mode": "zero_cost_volume"}, {"mode": "zero_cost_volume"}),
        # ManyDepth: poses between copies too
        ({"mode": "static_camera"}, {"mode": "static_camera"}),
        ({"source_offset": -2}, {"offset": -2}),
        ({"source_offset": -3}, {"offset": -3}),
        # ManyDepth's --use_future_frame: frame +1 first, then -1
        ({"use_future_frame": True}, {"offsets": [1, -1]}),
    ],
)
def test_flags_change_what_is_evaluated(data, fused, default, flags, reference):
    nets, _ = fused
    test_set = evaluation.load_test_set(data, "synthetic", H, W, frames=(0, -1, -2, -3, 1))
    result = evaluation.evaluate(nets, test_set, batch_size=int(BATCH), **flags)
    wanted = expected(data, reference_depths(nets, data, **reference))
    assert_metrics(result, wanted)
    assert max(abs(wanted[k] - default[1][k]) for k in wanted if k[-6:] != "images") > 1e-6
    # Black frames, as ManyDepth: frame 1 lacks frame -1 (offset -2); frame 2 lacks -1 too (-3).
    assert result["missing_source_frames"] == {-2: 1, -3: 2}.get(flags.get("source_offset"), 0)


def test_a_manydepth_folder_gives_the_numbers_of_its_network(data, tmp_path):
    nets = random_networks(
        2,
        recipe="manydepth",
        teacher="resnet18",
        no_fusion=True,
        matching="manydepth",
        cost_volume_grad=False,
    )
    folder = tmp_path / "manydepth"
    save_manydepth(
        folder,
        nets.depth,
        nets.pose,
        nets.teacher,
        height=H,
        width=W,
        min_depth_bin=0.5,
        max_depth_bin=40.0,
    )
    assert not (folder / "opt.json").exists()
    args = [
        "--load_weights_folder",
        str(folder),
        "--data_path",
        str(data),
        "--eval_split",
        "synthetic",
    ]
    assert_metrics(cli(tmp_path, *args), expected(data, reference_depths(nets, data)))
    teacher = cli(tmp_path, *args, "--eval_teacher", "--save_pred_disps")
    assert teacher["mode"] == "mono"
    assert_metrics(teacher, expected(data, reference_depths(nets, data, mode="teacher")))
    assert np.load(folder / "teacher_synthetic_split.npy").shape == (len(FRAMES), H, W)


def test_eigen_layout_applies_the_crop(data, fused, default, tmp_path):
    root = tmp_path / "kitti"
    (root / "splits" / "eigen").mkdir(parents=True)
    os.symlink(data / DATE, root / DATE)
    lines = "".join(f"{DRIVE} {f} l\n" for f in FRAMES)
    (root / "splits" / "eigen" / "test_files.txt").write_text(lines)
    npz = export(str(root), "eigen", dense=True, progress=False)
    gts = np.load(npz)["data"]
    result = cli(
        tmp_path, "--load_weights_folder", str(fused[1]), "--data_path", str(root), "--png"
    )
    assert_metrics(result, expected(data, default[0], crop="eigen", gts=list(gts)))

    def abs_rel(changed) -> float:  # the split's ground truth and crop, as the CLI loads them
        np.savez_compressed(npz, data=changed)
        test_set = evaluation.load_test_set(root, "eigen", H, W, png=True)
        return evaluate_dataset(test_set.gt_depths, default[0], crop=test_set.crop)["abs_rel"]

    # A far-off value above the crop (row 2 of 64; the crop starts at row 26)
    # changes nothing, though it would without the crop; inside, it does.
    outside, inside = gts.copy(), gts.copy()
    outside[:, 2, W // 2] = inside[:, 40, W // 2] = 79.0
    assert abs_rel(outside) == pytest.approx(result["abs_rel"], abs=1e-12)
    uncropped = evaluate_dataset(list(outside), list(default[0]), crop=None)["abs_rel"]
    assert abs(uncropped - result["abs_rel"]) > 1e-6
    assert abs(abs_rel(inside) - result["abs_rel"]) > 1e-6


def test_cityscapes_reads_manydepths_gt_folder_and_crops(fused, tmp_path):
    """ManyDepth's layout at a quarter of the size: gt_depths/ beside the
    split file, the bottom quarter and then the sides and top cropped."""
    nets, folder = fused
    city, names = "berlin", ["berlin_000123_000019", "berlin_000124_000019"]
    rng = np.random.default_rng(0)
    for name in names:
        previous = name[:-6] + "000018"
        for sub, frame in (("leftImg8bit", name), ("leftImg8bit_sequence", previous)):
            (tmp_path / sub / "test" / city).mkdir(parents=True, exist_ok=True)
            pixels = rng.integers(0, 256, (256, 512, 3), dtype=np.uint8)
            Image.fromarray(pixels).save(
                tmp_path / sub / "test" / city / f"{frame}_leftImg8bit.png"
            )
        camera = tmp_path / "camera_trainvaltest" / "camera" / "test" / city / f"{name}_camera.json"
        camera.parent.mkdir(parents=True, exist_ok=True)
        camera.write_text(json.dumps({"intrinsic": {"fx": 565, "fy": 566, "u0": 274, "v0": 128}}))
    split = tmp_path / "splits" / "cityscapes"
    (split / "gt_depths").mkdir(parents=True)
    (split / "test_files.txt").write_text("".join(f"{city} {name}\n" for name in names))
    gts = [rng.uniform(2, 60, (256, 512)).astype(np.float32) for _ in names]
    for i, gt in enumerate(gts):
        gt[192:] = 1e4  # the bottom quarter (the ego car): cropped away before anything else
        np.save(split / "gt_depths" / f"{i:03d}_depth.npy", gt)
    result = cli(
        tmp_path,
        "--load_weights_folder",
        str(folder),
        "--data_path",
        str(tmp_path),
        "--eval_split",
        "cityscapes",
    )
    items = [CityscapesEvalDataset(tmp_path, split / "test_files.txt", H, W)[i] for i in (0, 1)]
    batch = {k: torch.stack([item[k] for item in items]) for k in items[0]}
    previous = {-1: batch[("color", -1, 0)]}
    depths = predict_depth(nets, batch[("color", 0, 0)], batch[("K", 0)], previous)["depth"][:, 0]
    wanted = evaluate_dataset([gt[:192] for gt in gts], list(depths.numpy()), crop="cityscapes")
    assert_metrics(result, {name: wanted[name] for name in METRIC_NAMES})
    assert "dynamic_abs_rel" not in result


def test_a_dynamic_masks_folder_replaces_the_datas_masks(data, tmp_path):
    masks = [np.zeros((H, W), bool) for _ in FRAMES]
    masks[1][30:, : W // 2] = True
    masks[2][40:, 20:] = True
    masks[3][:, ::3] = True  # masks[0] has no dynamic pixel: left out of the dynamic mean
    for i, mask in enumerate(masks):
        Image.fromarray(mask.astype(np.uint8) * 255).save(tmp_path / f"{i:03d}_mask.png")
    test_set = evaluation.load_test_set(
        data, "synthetic", H, W, frames=(0,), dynamic_masks=tmp_path
    )
    depths = np.random.default_rng(0).uniform(1, 30, (len(FRAMES), H // 2, W // 2))
    result = evaluate_dataset(test_set.gt_depths, depths, test_set.dynamic_masks, crop=None)
    gts = [read_png(data, "proj_depth/groundtruth", f) / 256.0 for f in FRAMES]
    regions = [np.where(m, g, 0) for g, m in zip(gts, masks, strict=True)]
    dynamic = evaluate_dataset(regions, list(depths), crop=None)
    assert result["dynamic_images"] == result["dynamic_region_scaled_images"] == 3
    wanted = {"dynamic_region_scaled_" + name: dynamic[name] for name in METRIC_NAMES}
    scaled = image_scaled(gts, list(depths), masks)
    wanted.update({"dynamic_" + name: scaled[name] for name in METRIC_NAMES})
    assert_metrics(result, wanted)


def test_dynamic_regions_take_the_images_scale_a_hand_computed_case():
    # Three static pixels at 10 m, a car at 20 m; the prediction is 5 m
    # everywhere. The image's median scale is 10 / 5 = 2: the car comes out
    # at 10 m, AbsRel |20 - 10| / 20 = 0.5, RMSE 10. Scaled on its own
    # (20 / 5 = 4) the car would score 0, as would the constant map anywhere.
    gt = np.array([[10.0, 10.0, 10.0, 20.0]])
    mask = np.array([[False, False, False, True]])
    result = evaluate_dataset([gt], [np.full((1, 4), 5.0)], [mask], crop=None)
    assert result["dynamic_abs_rel"] == pytest.approx(0.5)
    assert result["dynamic_rmse"] == pytest.approx(10.0)
    assert result["dynamic_a1"] == 0.0
    assert result["static_abs_rel"] == 0.0
    assert result["dynamic_region_scaled_abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert result["static_region_scaled_abs_rel"] == pytest.approx(0.0, abs=1e-12)
    # The full image is scaled over all its pixels: pixels at 10 m come out at
    # 10, the car at 10: AbsRel (0 + 0 + 0 + 0.5) / 4.
    assert result["abs_rel"] == pytest.approx(0.125)


def fails(capsys, *argv) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exit_info:
        ev.main(list(argv))
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return exit_info.value.code, err


def test_bad_input_gives_one_line_naming_the_file(data, fused, tmp_path, capsys):
    _, folder = fused
    nowhere = tmp_path / "nowhere"
    code, err = fails(capsys, "--load_weights_folder", str(nowhere), "--data_path", str(data))
    assert code == 2 and str(nowhere) in err
    no_gt = tmp_path / "no_gt"
    (no_gt / "splits" / "eigen").mkdir(parents=True)
    (no_gt / "splits" / "eigen" / "test_files.txt").write_text(f"{DRIVE} 2 l\n")
    code, err = fails(capsys, "--load_weights_folder", str(folder), "--data_path", str(no_gt))
    assert code == 2 and str(no_gt / "splits" / "eigen" / "gt_depths.npz") in err
    args = ["--load_weights_folder", str(folder), "--data_path", str(data)]
    code, err = fails(capsys, *args, "--eval_split", "cityscapes")
    assert code == 2 and "test_files.txt" in err
    code, err = fails(
        capsys, *args, "--eval_split", "synthetic", "--eval_teacher", "--source_offset", "-2"
    )
    assert code == 2 and "--source_offset" in err
    broken = shutil.copytree(folder, tmp_path / "broken")
    (broken / "encoder.pth").write_bytes(b"not a checkpoint")
    code, err = fails(
        capsys,
        "--load_weights_folder",
        str(broken),
        "--data_path",
        str(data),
        "--eval_split",
        "synthetic",
    )
    assert code == 1 and str(broken / "encoder.pth") in err


# --- the one inference path (mfdgeo.engine.networks) that evaluation runs on ------------


def test_iter_depth_yields_each_batch_with_its_predict_depth(data, fused):
    nets, _ = fused
    test_set = evaluation.load_test_set(data, "synthetic", H, W, frames=(0, -1, -2))
    loader = torch.utils.data.DataLoader(test_set.dataset, batch_size=3)
    nets.teacher.train()  # unused here: iter_depth leaves the networks' modes alone
    found = list(iter_depth(nets, loader, "multi_frame", device="cpu", offsets=(-2,)))
    assert nets.teacher.training and not nets.depth.training
    nets.teacher.eval()
    assert [batch[("color", 0, 0)].shape[0] for batch, _ in found] == [3, 1]
    for batch, out in found:
        previous = {f: batch[("color", f, 0)] for f in (-1, -2)}
        expected = predict_depth(
            nets, batch[("color", 0, 0)], batch[("K", 0)], previous, "multi_frame", offsets=[-2]
        )
        assert set(out) == {"depth", "disp", "lowest_cost", "confidence", "poses"}
        for key, value in expected.items():
            assert torch.equal(out[key], value), key
    batch = next(iter(loader))
    teacher = batch_depth(nets, batch, "teacher", device="cpu")
    assert set(teacher) == {"depth", "disp"} and teacher["depth"].shape == (3, 1, H, W)
    with pytest.raises(ValueError, match="iter_depth: argument 'mode'"):
        iter_depth(nets, loader, "mono_depth", device="cpu")  # refused before any batch


def test_static_camera_matches_the_target_against_itself_and_modes_combine(data, fused):
    nets, _ = fused
    test_set = evaluation.load_test_set(data, "synthetic", H, W, frames=(0, -1))
    batch = next(iter(torch.utils.data.DataLoader(test_set.dataset, batch_size=4)))
    target, K, real = batch[("color", 0, 0)], batch[("K", 0)], {-1: batch[("color", -1, 0)]}

    def depth(previous, mode):
        return predict_depth(nets, target, K, previous, mode)["depth"]

    # ManyDepth's --static_camera: the earlier frames become the target before the poses.
    copies = depth({-1: target}, "multi_frame")
    assert torch.equal(depth(real, "static_camera"), copies)
    assert torch.equal(depth(None, "static_camera"), copies)
    both = depth(real, "zero_cost_volume+static_camera")
    assert torch.equal(both, depth(real, "static_camera+zero_cost_volume"))
    assert torch.equal(both, depth({-1: target}, "zero_cost_volume"))
    assert not torch.equal(both, copies)
    multi = predict_depth(nets, target, K, real, "multi_frame")
    lowest = predict_depth(nets, target, K, real, "lowest_cost")
    assert torch.equal(lowest["depth"], F.interpolate(multi["lowest_cost"], (H, W)))
    assert torch.equal(lowest["lowest_cost"], multi["lowest_cost"])
    for bad in (
        "teacher+zero_cost_volume",
        "multi_frame+static_camera",
        "",
        "bogus",
        "static_camera+static_camera",
    ):
        with pytest.raises(ValueError, match="predict_depth: argument 'mode' must be one of"):
            predict_depth(nets, target, K, real, bad)


def test_manydepths_flag_names_map_to_the_library_modes_in_one_place():
    assert networks.evaluation_mode() == "multi_frame"
    assert networks.evaluation_mode(eval_teacher=True, zero_cost_volume=True) == "teacher"
    assert networks.evaluation_mode(zero_cost_volume=True) == "zero_cost_volume"
    assert networks.evaluation_mode(static_camera=True) == "static_camera"
    both = networks.evaluation_mode(zero_cost_volume=True, static_camera=True)
    assert networks.mode_flags(both) == {"zero_cost_volume", "static_camera"}
    # predict --mode mono is ManyDepth's empty cost volume, not the teacher
    assert networks.PREDICT_MODES == {
        "multi": "multi_frame",
        "mono": "zero_cost_volume",
        "teacher": "teacher",
    }
    assert set(networks.MODES) == {"teacher", "multi_frame", *networks.VARIANTS}
    assert device.resolve_device("cpu") == "cpu"
    assert device.resolve_device(None) == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda was requested"):
            device.resolve_device("cuda")


# --- --post_process and --ext_disp_to_eval (Monodepth2's flags) --------------------


def mirrored_reference_depths(nets, root, mode="multi_frame") -> np.ndarray:
    """[N, H, W] depth of the test frames seen by a mirrored camera (every
    frame flipped left-right, cx -> W - 1 - cx), not flipped back."""
    target = torch.stack([read_image(root, f) for f in FRAMES]).flip(-1)
    previous = {-1: torch.stack([read_image(root, f - 1) for f in FRAMES]).flip(-1)}
    K = torch.eye(4).repeat(len(FRAMES), 1, 1)
    K[:, :3, :3] = CAMERA * torch.tensor([[W], [H], [1.0]])
    K[:, 0, 2] = W - 1 - K[:, 0, 2]
    out = predict_depth(nets, target, K, None if mode == "teacher" else previous, mode)
    return out["depth"][:, 0].numpy()


def hand_blend(depth: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """Monodepth2's post-processing, written out: disparities d (the image's)
    and e (the mirror image's, flipped back); d near the right border, e near
    the left one (ramps over the outer 5 - 10 % of the width), their mean between."""
    d, e = 1 / depth, (1 / mirrored)[:, :, ::-1]
    x = np.linspace(0, 1, depth.shape[-1])[None, None, :]
    left = 1 - np.clip(20 * (x - 0.05), 0, 1)  # 1 on the left 5 %, 0 from 10 %
    right = left[:, :, ::-1]
    return 1 / (right * d + left * e + (1 - left - right) * (d + e) / 2)


@pytest.mark.parametrize("mode", ["teacher", "multi_frame"])
def test_post_process_blends_the_prediction_with_its_mirror_images(data, fused, mode):
    nets, _ = fused
    frames = evaluation.matching_frames(mode, -1)
    test_set = evaluation.load_test_set(data, "synthetic", H, W, frames=frames)
    found, _ = evaluation.predict(
        nets, test_set.dataset, mode=mode, batch_size=4, progress=False, post_process=True
    )
    plain = reference_depths(nets, data, mode)
    wanted = hand_blend(plain, mirrored_reference_depths(nets, data, mode))
    np.testing.assert_allclose(found, wanted, rtol=1e-5, atol=0)
    assert np.abs(found - plain).max() > 1e-3  # the mirror image's prediction counts
    # The middle of the image is the mean of the two disparities, the borders one each.
    mirrored = mirrored_reference_depths(nets, data, mode)[:, :, ::-1]
    np.testing.assert_allclose(1 / found[:, :, 0], 1 / mirrored[:, :, 0], rtol=1e-5)
    np.testing.assert_allclose(1 / found[:, :, -1], 1 / plain[:, :, -1], rtol=1e-5)


def test_the_post_process_flag_evaluates_the_blend(data, fused, tmp_path, capsys):
    nets, folder = fused
    args = ["--data_path", str(data), "--eval_split", "synthetic"]
    result = cli(tmp_path, "--load_weights_folder", str(folder), *args, "--post_process")
    assert "Post-processing" in capsys.readouterr().out
    blended = hand_blend(reference_depths(nets, data), mirrored_reference_depths(nets, data))
    for key, value in expected(data, blended).items():
        assert result[key] == pytest.approx(value, rel=1e-4, abs=1e-7), key


def test_ext_disp_to_eval_scores_a_disparity_file(data, default, tmp_path, capsys):
    depths, wanted = default
    path = tmp_path / "disps.npy"
    np.save(path, 1 / depths)
    result = cli(tmp_path, "--ext_disp_to_eval", str(path), "--data_path", str(data),
                 "--eval_split", "synthetic")  # fmt: skip
    assert result["mode"] == "external"
    assert "-> Loading predictions from" in capsys.readouterr().out
    for key, value in wanted.items():
        assert result[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
    np.save(path, (1 / depths)[:, None])  # [N, 1, H, W] as well
    assert cli(tmp_path, "--ext_disp_to_eval", str(path), "--data_path", str(data),
               "--eval_split", "synthetic")["abs_rel"] == result["abs_rel"]  # fmt: skip


def test_a_disparity_file_that_does_not_fit_is_one_line_exit_2(data, tmp_path, capsys):
    args = ["--data_path", str(data), "--eval_split", "synthetic"]
    path = tmp_path / "disps.npy"
    cases = [
        (np.ones((4, H)), "must hold disparities [N, H, W], got float64 [4, 64]"),
        (np.ones((3, H, W)), "holds 3 disparities for the 4 test images of synthetic"),
        (np.zeros((4, H, W)), "holds a disparity that is not positive and finite (image 0)"),
    ]
    for disps, message in cases:
        np.save(path, disps)
        code, err = fails(capsys, "--ext_disp_to_eval", str(path), *args)
        assert code == 2 and message in err and str(path) in err, err
    path.write_bytes(b"not numpy")
    code, err = fails(capsys, "--ext_disp_to_eval", str(path), *args)
    assert code == 2 and f"cannot read {path} as .npy" in err
    code, err = fails(capsys, "--ext_disp_to_eval", str(tmp_path / "none.npy"), *args)
    assert code == 2 and "--ext_disp_to_eval: no such file" in err
    np.save(path, np.ones((4, H, W)))
    code, err = fails(capsys, "--ext_disp_to_eval", str(path), "--post_process", *args)
    assert code == 2 and "--post_process needs a network" in err
    code, err = fails(capsys, *args)
    assert code == 2 and "give --load_weights_folder DIR (or --ext_disp_to_eval FILE)" in err


def test_non_finite_weights_are_refused_naming_the_file_and_the_tensor(data, tmp_path, capsys):
    nets = random_networks(3)
    name, tensor = next(iter(nets.depth.decoder.state_dict().items()))
    with torch.no_grad():
        tensor.view(-1)[0] = float("nan")  # a state dict's tensors are the parameters
    folder = tmp_path / "diverged"
    save_weights(folder, nets, network_options())  # checksums of the NaN weights: they match
    args = ("--load_weights_folder", str(folder), "--data_path", str(data))
    code, err = fails(capsys, *args, "--eval_split", "synthetic")
    assert code == 1  # as any weights file evaluation cannot use (the broken one above)
    assert f"{folder / 'depth.pth'}: tensor {name} holds 1 non-finite value" in err
    assert not (tmp_path / "metrics.json").exists()


def test_a_weights_file_with_flipped_bits_is_refused_by_its_checksum(data, fused, tmp_path, capsys):
    folder = shutil.copytree(fused[1], tmp_path / "weights")
    path = folder / "encoder.pth"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x10  # inside a tensor's bytes: torch.load would not notice
    path.write_bytes(bytes(raw))
    torch.load(path, weights_only=True)  # it still loads
    code, err = fails(
        capsys, "--load_weights_folder", str(folder), "--data_path", str(data),
        "--eval_split", "synthetic",
    )  # fmt: skip
    assert code == 1
    assert f"{path} does not match its checksum in {folder / 'checksums.sha256'}" in err
