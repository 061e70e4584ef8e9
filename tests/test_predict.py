"""mfdgeo.cli.predict (ManyDepth's test_simple): real photographs (the Middlebury
motorcycle pair that scikit-image ships) and synthetic frames, through
random-weight networks saved as this project's checkpoints and as a ManyDepth
folder; the files written, the inputs the networks get, and bad input."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import architecture_options
from PIL import Image

from mfdgeo.cli import predict
from mfdgeo.data.scene_writer import generate
from mfdgeo.engine import checkpoint, networks
from mfdgeo.engine.checkpoint import load_networks, save_weights
from mfdgeo.engine.networks import build_networks
from mfdgeo.models import save_manydepth
from mfdgeo.tasks import prediction

REPOSITORY = Path(__file__).resolve().parents[1]
OPTIONS = architecture_options(
    recipe="manydepth", teacher="resnet18", no_fusion=True, cost_volume_grad=False
)
TARGET, SOURCE, INTRINSICS, MODEL = (
    "--target_image_path", "--source_image_path", "--intrinsics_json_path", "--model_path",
)  # fmt: skip
# The motorcycle's left camera (Middlebury 2014: f = 3979.911, c = (1244.772,
# 1019.507) at 2964 x 1988), normalised as ManyDepth's JSON.
MOTORCYCLE_K = [
    [3979.911 / 2964, 0, 1244.772 / 2964],
    [0, 3979.911 / 1988, 1019.507 / 1988],
    [0, 0, 1],
]


@pytest.fixture(scope="module")
def folders(module_tmp):
    """One set of random weights written twice: by ``save_weights`` (a
    project checkpoint, with opt.json) and by ``save_manydepth`` (ManyDepth's
    folder: no opt.json, ManyDepth's matching rules when read)."""
    torch.manual_seed(1)
    root = module_tmp("weights")
    nets = build_networks(OPTIONS)
    nets.min_depth_bin, nets.max_depth_bin = 1.0, 40.0
    save_weights(root / "project", nets, OPTIONS)
    save_manydepth(
        root / "manydepth",
        nets.depth,
        nets.pose,
        nets.teacher,
        height=64,
        width=96,
        min_depth_bin=1.0,
        max_depth_bin=40.0,
    )
    return {"project": root / "project", "manydepth": root / "manydepth"}


@pytest.fixture(scope="module")
def loaded(folders):
    return {kind: load_networks(folder) for kind, folder in folders.items()}


@pytest.fixture(scope="module")
def motorcycle(module_tmp):
    from skimage.data import stereo_motorcycle

    left, right, _ = stereo_motorcycle()
    root = module_tmp("motorcycle")
    Image.fromarray(left).save(root / "left.png")
    Image.fromarray(right).save(root / "right.png")
    (root / "K.json").write_text(json.dumps(MOTORCYCLE_K))
    return {
        "target": root / "left.png",
        "source": root / "right.png",
        "K": root / "K.json",
        "size": left.shape[:2],
    }


def run(target, model, out, mode="multi", source=None, K=None, *extra):
    argv = [TARGET, str(target), MODEL, str(model), "--mode", mode, "--output_dir", str(out)]
    argv += [SOURCE, str(source)] if source is not None else []
    argv += [INTRINSICS, str(K)] if K is not None else []
    return predict.main(argv + list(extra))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["project", "manydepth"])
def test_motorcycle_depth_files(kind, folders, loaded, motorcycle, tmp_path, capsys):
    """ManyDepth's test_simple files: the sigmoid disparity at the network's
    resolution as .npy, magma .jpeg of it at the image's size and of the cost
    volume's lowest-cost depth at a quarter of the network's."""
    m = motorcycle
    paths = run(m["target"], folders[kind], tmp_path, "multi", m["source"], m["K"])
    assert paths == {
        "disp_npy": tmp_path / "left_disp_multi.npy",
        "disp_jpeg": tmp_path / "left_disp_multi.jpeg",
        "costvol_min_jpeg": tmp_path / "left_costvol_min_multi.jpeg",
    }
    assert capsys.readouterr().out.split() == [str(path) for path in paths.values()]
    assert sorted(tmp_path.iterdir()) == sorted(paths.values())  # no depth without --save_depth
    disp = np.load(paths["disp_npy"])
    assert disp.dtype == np.float32 and disp.shape == (1, 1, 64, 96)
    assert np.all(np.isfinite(disp)) and disp.min() >= 0 and disp.max() <= 1
    for name, size in (("disp_jpeg", (741, 500)), ("costvol_min_jpeg", (96 // 4, 64 // 4))):
        with Image.open(paths[name]) as picture:
            assert picture.format == "JPEG" and picture.size == size and picture.mode == "RGB"
    # The file holds what the function gives in-process on the same frames,
    # the disparity that disp_to_depth maps to its depth.
    nets = loaded[kind]
    raw = {}
    hook = nets.depth.register_forward_hook(lambda module, args, out: raw.update(out))
    try:
        outputs = prediction.predict_outputs(
            nets, Image.open(m["target"]), Image.open(m["source"]), MOTORCYCLE_K, "multi_frame"
        )
    finally:
        hook.remove()
    assert np.array_equal(disp, outputs["disp"])
    # ... which is the network's own output, bit for bit, as test_simple saves it.
    assert np.array_equal(disp, raw[("disp", 0)].numpy())
    scaled = 1 / nets.max_depth + (1 / nets.min_depth - 1 / nets.max_depth) * disp
    depth = 1.0 / torch.nn.functional.interpolate(
        torch.from_numpy(scaled), size=(500, 741), mode="bilinear", align_corners=False
    )
    assert np.allclose(depth[0, 0].numpy(), outputs["depth"], rtol=1e-4)
    assert outputs["lowest_cost"].shape == (16, 24)
    assert nets.min_depth_bin <= outputs["lowest_cost"].min() <= outputs["lowest_cost"].max()


def test_save_depth_keeps_the_depth_files(folders, loaded, motorcycle, tmp_path, capsys):
    m = motorcycle
    paths = run(
        m["target"], folders["project"], tmp_path, "multi", m["source"], m["K"], "--save_depth"
    )
    assert paths["depth_npy"] == tmp_path / "left_depth_multi.npy"
    assert paths["depth_png"] == tmp_path / "left_depth_multi.png"
    assert list(paths) == ["disp_npy", "disp_jpeg", "costvol_min_jpeg", "depth_npy", "depth_png"]
    assert capsys.readouterr().out.split() == [str(path) for path in paths.values()]
    depth = np.load(paths["depth_npy"])
    assert depth.dtype == np.float32 and depth.shape == m["size"] == (500, 741)
    assert np.all(np.isfinite(depth)) and depth.min() > 0
    with Image.open(paths["depth_png"]) as picture:
        assert picture.size == (741, 500) and picture.mode == "RGB"
    expected = prediction.predict_frames(
        loaded["project"], Image.open(m["target"]), Image.open(m["source"]), MOTORCYCLE_K
    )
    assert np.array_equal(depth, expected)


def test_bfloat16_precision_stays_near_float32(
    folders, loaded, motorcycle, tmp_path, capsys, monkeypatch
):
    """--precision bfloat16: the networks under bfloat16 autocast (8 bits of
    mantissa), so the depth moves by about a percent, not more; a CPU
    without bfloat16 instructions is named, as it emulates them."""
    import mfdgeo.models

    monkeypatch.setattr(mfdgeo.models, "cpu_has_bfloat16", lambda: False)
    m = motorcycle
    plain = run(m["target"], folders["project"], tmp_path / "f32", "multi", m["source"], m["K"])
    half = run(
        m["target"], folders["project"], tmp_path / "bf16", "multi", m["source"], m["K"],
        "--precision", "bfloat16",
    )  # fmt: skip
    a, b = np.load(plain["disp_npy"]), np.load(half["disp_npy"])
    relative = np.abs(b - a) / a
    assert 0 < np.median(relative) < 0.01 and relative.max() < 0.1
    warnings = [line for line in capsys.readouterr().err.splitlines() if "bfloat16" in line]
    assert len(warnings) == 1 and "no bfloat16 instructions" in warnings[0]


def test_motorcycle_mono_needs_no_source_and_differs_from_multi(
    folders, loaded, motorcycle, tmp_path
):
    m = motorcycle
    paths = run(m["target"], folders["project"], tmp_path, "mono", None, None, "--save_depth")
    assert paths["disp_jpeg"] == tmp_path / "left_disp_mono.jpeg" and paths["disp_jpeg"].is_file()
    assert (tmp_path / "left_costvol_min_mono.jpeg").is_file()  # ManyDepth writes it in mono too
    assert np.load(paths["disp_npy"]).shape == (1, 1, 64, 96)
    mono = np.load(paths["depth_npy"])
    assert mono.shape == (500, 741) and np.all(np.isfinite(mono)) and mono.min() > 0
    multi = prediction.predict_frames(loaded["project"], m["target"], m["source"], MOTORCYCLE_K)
    assert np.abs(mono - multi).max() > 1e-6


def test_same_weights_same_single_frame_depth_in_both_formats(loaded, motorcycle):
    # The empty cost volume and the teacher do not depend on the matching
    # rules, so both readings of the same weights agree exactly.
    target = motorcycle["target"]
    for mode in ("zero_cost_volume", "teacher"):
        a = prediction.predict_frames(loaded["project"], target, None, None, mode)
        b = prediction.predict_frames(loaded["manydepth"], target, None, None, mode)
        assert np.array_equal(a, b), mode
    # Mono ignores the source frame and the intrinsics (ManyDepth zeroes the poses).
    nets = loaded["project"]
    with_source = prediction.predict_frames(
        nets, target, motorcycle["source"], MOTORCYCLE_K, "zero_cost_volume"
    )
    assert np.array_equal(
        with_source, prediction.predict_frames(nets, target, None, None, "zero_cost_volume")
    )
    teacher = prediction.predict_frames(nets, target, None, None, "teacher")
    assert np.abs(teacher - with_source).max() > 1e-6


def sigmoid_disparity(depth, min_depth=0.1, max_depth=100.0):
    """The sigmoid output that Monodepth2's disp_to_depth maps to ``depth``."""
    return (1 / depth - 1 / max_depth) / (1 / min_depth - 1 / max_depth)


def test_the_network_gets_resized_frames_and_pixel_intrinsics(loaded, monkeypatch):
    """predict_depth replaced: it records its inputs and returns depth 2 on the
    left half and 8 on the right half of the network's 96 x 64 image."""
    calls = []

    def fake_predict_depth(nets, target, K, previous=None, mode="multi_frame", **flags):
        calls.append({"target": target, "K": K, "previous": previous, "mode": mode, **flags})
        depth = torch.full((1, 1, 64, 96), 8.0)
        depth[..., :48] = 2.0
        return {"depth": depth, "disp": sigmoid_disparity(depth)}

    monkeypatch.setattr(networks, "predict_depth", fake_predict_depth)
    nets = loaded["project"]
    # A 200 x 100 target: red on top, blue below; the source is grey.
    target = np.zeros((100, 200, 3), dtype=np.uint8)
    target[:50, :, 0] = 255
    target[50:, :, 2] = 255
    source = np.full((100, 200, 3), 128, dtype=np.uint8)
    K = [[0.5, 0.0, 0.5], [0.0, 2.0, 0.25], [0.0, 0.0, 1.0]]
    depth = prediction.predict_frames(nets, target, source, K, "multi_frame")

    (call,) = calls
    assert call["mode"] == "multi_frame" and list(call["target"].shape) == [1, 3, 64, 96]
    expected_K = torch.tensor([[48.0, 0, 48, 0], [0, 128, 16, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    assert torch.allclose(call["K"][0], expected_K)
    red, blue = torch.tensor([1.0, 0, 0]), torch.tensor([0, 0, 1.0])
    image = call["target"][0]
    assert torch.allclose(image[:, :28, :], red[:, None, None].expand(3, 28, 96))
    assert torch.allclose(image[:, 36:, :], blue[:, None, None].expand(3, 28, 96))
    assert torch.allclose(call["previous"][-1], torch.full((1, 3, 64, 96), 128 / 255))
    # Back at the image's size, the right way round.
    assert depth.shape == (100, 200) and depth.dtype == np.float32
    assert np.allclose(depth[:, :95], 2.0) and np.allclose(depth[:, 105:], 8.0)

    calls.clear()
    prediction.predict_frames(nets, target, None, None, "zero_cost_volume")
    assert calls[0]["mode"] == "zero_cost_volume"
    calls.clear()
    # Columns alternating black and white at 3x the network's width are
    # averaged away by the antialiased resize (plain bilinear keeps 0 and 1).
    stripes = np.zeros((192, 288, 3), dtype=np.uint8)
    stripes[:, ::2] = 255
    prediction.predict_frames(nets, stripes, None, None, "teacher")
    assert calls[0]["mode"] == "teacher"
    seen = calls[0]["target"]
    assert seen.min() > 0.4 and seen.max() < 0.6


def test_synthetic_frames_written_beside_the_target(folders, loaded, tmp_path, capsys):
    generate(str(tmp_path), sequences=1, frames=3, width=128, height=64, progress=False)
    frames = tmp_path / "2011_01_01" / "2011_01_01_drive_0001_sync" / "image_02" / "data"
    K = tmp_path / "K.json"
    K.write_text(json.dumps([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]))  # the generator's
    target, source = frames / "0000000001.png", frames / "0000000000.png"
    model = folders["manydepth"]
    argv = [TARGET, str(target), SOURCE, str(source), INTRINSICS, str(K), MODEL, str(model)]
    predict.main(argv + ["--save_depth"])
    assert (frames / "0000000001_disp_multi.jpeg").is_file()
    depth = np.load(frames / "0000000001_depth_multi.npy")
    assert depth.shape == (64, 128) and np.all(np.isfinite(depth)) and depth.min() > 0
    assert (frames / "0000000001_depth_multi.png").is_file()
    nets = loaded["manydepth"]
    assert np.array_equal(
        depth, prediction.predict_frames(nets, target, source, json.loads(K.read_text()))
    )
    teacher = prediction.predict_frames(nets, target, None, None, "teacher")
    assert teacher.shape == (64, 128) and np.all(np.isfinite(teacher)) and teacher.min() > 0


@pytest.fixture(scope="module")
def odd_weights(folders, module_tmp):
    """Weights folders whose opt.json does not fit them: the project folder's
    weights (linked, 160 MB) read as this project's format, which they are
    not, and an opt.json another program could have written."""
    root = module_tmp("odd_weights")
    made = {}
    for name, opt in (
        (
            "misfit",
            {**json.loads((folders["project"] / "opt.json").read_text()), "format": "mfdgeo"},
        ),
        ("foreign", [1, 2, 3]),
    ):
        made[name] = root / name
        made[name].mkdir()
        for weights in folders["project"].glob("*.pth"):
            (made[name] / weights.name).symlink_to(weights)
        (made[name] / "opt.json").write_text(json.dumps(opt))
    return made


@pytest.fixture
def bad_inputs(tmp_path, motorcycle, folders, odd_weights):
    def write(name, content):
        path = tmp_path / name
        path.write_text(content)
        return path

    blocked = tmp_path / "blocked"
    (blocked / "left_disp_multi.npy").mkdir(parents=True)  # where the depth goes
    return {
        **odd_weights,
        "blocked": blocked,
        "K_nan": write("Knan.json", "[[null, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]"),
        "K_negative": write("Kneg.json", json.dumps([[-0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]])),
        "target": motorcycle["target"],
        "source": motorcycle["source"],
        "K": motorcycle["K"],
        "model": folders["project"],
        "missing": tmp_path / "nowhere.png",
        "K_2x3": write("K23.json", json.dumps([[1, 0, 0.5], [0, 1, 0.5]])),
        "K_text": write("Knot.json", "fx = 0.58"),
        "K_pixels": write("Kpx.json", json.dumps([[580, 0, 320], [0, 580, 96], [0, 0, 1]])),
        "not_image": write("notes.png", "not a picture"),
        "small": tmp_path / "small.png",
        "out": tmp_path / "out",
    }


CASES = {  # the argument changed and its value, then what the message must name
    "target missing": ([TARGET, "{missing}"], TARGET, "{missing}"),
    "target not an image": ([TARGET, "{not_image}"], TARGET, "{not_image}"),
    "source missing": ([SOURCE, "{missing}"], SOURCE, "{missing}"),
    "source of another size": ([SOURCE, "{small}"], SOURCE, "{small}"),
    "intrinsics missing": ([INTRINSICS, "{missing}"], INTRINSICS, "{missing}"),
    "intrinsics 2x3": ([INTRINSICS, "{K_2x3}"], INTRINSICS, "3x3", "{K_2x3}"),
    "intrinsics not JSON": ([INTRINSICS, "{K_text}"], INTRINSICS, "{K_text}"),
    "intrinsics in pixels": ([INTRINSICS, "{K_pixels}"], INTRINSICS, "pixels", "{K_pixels}"),
    # The matrix as a list, on one line (numpy's repr takes three).
    "intrinsics not finite": (
        [INTRINSICS, "{K_nan}"],
        INTRINSICS,
        "{K_nan}",
        "[[nan, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]]",
    ),
    "intrinsics with fx < 0": (
        [INTRINSICS, "{K_negative}"],
        INTRINSICS,
        "[[-0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]]",
    ),
    "model folder missing": ([MODEL, "{missing}"], MODEL, "{missing}"),
    # torch's report of the mismatch, a line for each kind of key, joined.
    "weights unlike their opt.json": ([MODEL, "{misfit}"], MODEL, "{misfit}", "Missing key(s)"),
    "opt.json of another program": ([MODEL, "{foreign}"], MODEL, "{foreign}", "opt.json"),
    "output folder is a file": (["--output_dir", "{target}"], "--output_dir", "{target}"),
    "output file is a folder": (["--output_dir", "{blocked}"], "--output_dir", "{blocked}"),
    "multi without source": ([SOURCE, None], SOURCE, "--mode multi"),
    "multi without intrinsics": ([INTRINSICS, None], INTRINSICS, "--mode multi"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_exit_code_2(case, bad_inputs, capsys):
    Image.new("RGB", (32, 16)).save(bad_inputs["small"])
    (option, value), *names = CASES[case]
    args = {TARGET: "{target}", SOURCE: "{source}", INTRINSICS: "{K}", MODEL: "{model}"}
    args["--output_dir"] = "{out}"
    args[option] = value
    argv = [x.format(**bad_inputs) for k, v in args.items() if v is not None for x in (k, v)]
    with pytest.raises(SystemExit) as exit_info:
        predict.main(argv)
    assert exit_info.value.code == 2
    # The start-up and aspect lines come before an error found in writing.
    lines = capsys.readouterr().err.splitlines(keepends=True)
    assert all(line.startswith("predict: ") for line in lines[:-1])
    err = lines[-1]
    assert err.count("\n") == 1 and err.startswith("python -m mfdgeo.cli.predict: error: ")
    for name in names:
        assert name.format(**bad_inputs) in err


@pytest.mark.slow
def test_command_line(folders, motorcycle, tmp_path):
    """``python -m mfdgeo.cli.predict`` as a user runs it."""
    command = [sys.executable, "-m", "mfdgeo.cli.predict", "--mode", "mono", "--output_dir"]
    command += [str(tmp_path), TARGET, str(motorcycle["target"]), MODEL, str(folders["manydepth"])]
    done = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    names = ["left_disp_mono.npy", "left_disp_mono.jpeg", "left_costvol_min_mono.jpeg"]
    assert done.stdout.split() == [str(tmp_path / name) for name in names]
    assert np.load(tmp_path / names[0]).shape == (1, 1, 64, 96)
    # One line of start-up, one of the aspect ratio (741 x 500 into 96 x 64).
    startup, aspect = done.stderr.splitlines()
    assert re.fullmatch(
        r"predict: start-up \d+\.\d s \(imports \d+\.\d s, the model on c(pu|uda) \d+\.\d s\)",
        startup,
    )
    assert aspect.startswith("predict: warning: the image is 741x500 (1.48:1)")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message without CUDA")
def test_cuda_without_a_device(folders, motorcycle, capsys):
    with pytest.raises(SystemExit) as exit_info:
        predict.main(
            [
                TARGET,
                str(motorcycle["target"]),
                MODEL,
                str(folders["project"]),
                "--mode",
                "mono",
                "--device",
                "cuda",
            ]
        )
    assert exit_info.value.code == 2 and "--device cuda" in capsys.readouterr().err


def magma(value: float) -> np.ndarray:
    from matplotlib import colormaps

    return np.array(colormaps["magma"](value)[:3]) * 255


def test_jpeg_colours_are_manydepths_magma(tmp_path):
    """Three bands of disparity 1, 2 and 3 (a third of the pixels each): vmin is
    the minimum (1), vmax the 95th percentile (3), so the bands are magma at 0,
    0.5 and 1; the cost volume's image colours its depth itself, not the
    inverse (ManyDepth normalises lowest_cost as it is)."""
    disp_bands = np.repeat(np.array([1.0, 2.0, 3.0]), 32)[None].repeat(48, axis=0)
    outputs = {
        "depth": (1.0 / disp_bands).astype(np.float32),
        "disp": np.zeros((1, 1, 4, 4), dtype=np.float32),
        "lowest_cost": disp_bands.astype(np.float32),  # depth 1, 2, 3: far is bright
    }
    paths = prediction.write_outputs(outputs, tmp_path, "bands", "multi")
    for name in ("disp_jpeg", "costvol_min_jpeg"):
        with Image.open(paths[name]) as picture:
            pixels = np.asarray(picture.convert("RGB")).astype(float)
        assert pixels.shape == (48, 96, 3)
        for band, value in enumerate((0.0, 0.5, 1.0)):
            inside = pixels[8:40, band * 32 + 8 : band * 32 + 24].reshape(-1, 3)
            assert np.abs(inside - magma(value)).max() <= 8, (name, band)  # JPEG's loss
    assert not (tmp_path / "bands_depth_multi.npy").exists()


def test_no_cost_volume_image_for_the_teacher(folders, motorcycle, tmp_path):
    paths = run(motorcycle["target"], folders["project"], tmp_path, "teacher")
    assert list(paths) == ["disp_npy", "disp_jpeg"]
    assert paths["disp_npy"] == tmp_path / "left_disp_teacher.npy"
    assert np.load(paths["disp_npy"]).shape == (1, 1, 64, 96)
    assert not list(tmp_path.glob("*costvol_min*"))


def test_aspect_warning_only_for_another_ratio(folders, motorcycle, tmp_path, capsys):
    run(motorcycle["target"], folders["project"], tmp_path / "a", "mono")
    lines = capsys.readouterr().err.splitlines()
    warnings = [line for line in lines if "warning" in line]
    assert warnings == [
        "predict: warning: the image is 741x500 (1.48:1), the network takes 96x64 (1.50:1): "
        "stretched to fit; --keep_aspect pads it instead"
    ]
    same = tmp_path / "same.png"  # 3:2, the network's 96 x 64
    Image.fromarray(np.full((128, 192, 3), 90, dtype=np.uint8)).save(same)
    run(same, folders["project"], tmp_path / "b", "mono")
    assert "warning" not in capsys.readouterr().err


def test_keep_aspect_pads_and_maps_back_to_the_image(loaded, monkeypatch, tmp_path):
    """A square 100 x 100 image in the 96 x 64 network: scaled to 64 x 64,
    columns 16-80, the edges repeated into the padding; the intrinsics follow;
    a fake network's depth (2 on the image's left half, 8 on its right, 100 in
    the padding) comes back at 100 x 100 without the padding."""
    calls = []

    def fake_predict_depth(nets, target, K, previous=None, mode="multi_frame", **flags):
        calls.append({"target": target, "K": K, "previous": previous})
        depth = torch.full((1, 1, 64, 96), 100.0)
        depth[..., 16:48] = 2.0
        depth[..., 48:80] = 8.0
        lowest = torch.full((1, 1, 16, 24), 50.0)
        lowest[..., 4:12], lowest[..., 12:20] = 3.0, 5.0
        return {"depth": depth, "disp": sigmoid_disparity(depth), "lowest_cost": lowest}

    monkeypatch.setattr(networks, "predict_depth", fake_predict_depth)
    nets = loaded["project"]
    image = np.zeros((100, 100, 3), dtype=np.uint8)
    image[:, :50, 0] = 255  # red left half, blue right half
    image[:, 50:, 2] = 255
    K = [[0.5, 0.0, 0.5], [0.0, 0.8, 0.5], [0.0, 0.0, 1.0]]
    out = prediction.predict_outputs(nets, image, image, K, "multi_frame", keep_aspect=True)
    (call,) = calls
    seen = call["target"][0]
    assert list(seen.shape) == [3, 64, 96]
    assert torch.allclose(seen[:, :, :16], torch.tensor([1.0, 0, 0])[:, None, None])  # left edge
    assert torch.allclose(seen[:, :, 80:], torch.tensor([0, 0, 1.0])[:, None, None])  # right edge
    expected_K = torch.tensor([[32.0, 0, 48, 0], [0, 51.2, 32, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    assert torch.allclose(call["K"][0], expected_K)
    depth = out["depth"]
    assert depth.shape == (100, 100) and depth.max() < 9  # the padding's 100 is cut off
    assert np.allclose(depth[:, :45], 2.0) and np.allclose(depth[:, 55:], 8.0)
    assert out["disp"].shape == (1, 1, 100, 100)
    lowest = out["lowest_cost"]
    assert lowest.shape == (100, 100) and set(np.unique(lowest)) == {3.0, 5.0}
    # Stretched (no keep_aspect), the network's whole frame is the image.
    calls.clear()
    out = prediction.predict_outputs(nets, image, image, K, "multi_frame")
    assert out["depth"].max() == pytest.approx(100.0) and out["disp"].shape == (1, 1, 64, 96)
    assert torch.allclose(calls[0]["K"][0, 0, :3], torch.tensor([48.0, 0, 48]))


def test_keep_aspect_outputs_at_the_image_size(folders, motorcycle, tmp_path, capsys):
    m = motorcycle
    paths = run(
        m["target"], folders["project"], tmp_path, "multi", m["source"], m["K"], "--keep_aspect"
    )
    assert np.load(paths["disp_npy"]).shape == (1, 1, 500, 741)
    for name in ("disp_jpeg", "costvol_min_jpeg"):
        with Image.open(paths[name]) as picture:
            assert picture.size == (741, 500), name
    assert "padded to fit (--keep_aspect)" in capsys.readouterr().err


@pytest.fixture
def sequence(tmp_path):
    generate(str(tmp_path), sequences=1, frames=3, width=96, height=64, progress=False)
    frames = tmp_path / "2011_01_01" / "2011_01_01_drive_0001_sync" / "image_02" / "data"
    K = tmp_path / "K.json"
    K.write_text(json.dumps([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]))
    return frames, K


def test_sequence_loads_once_and_writes_every_frame(folders, loaded, sequence, monkeypatch, capsys):
    frames, K = sequence
    names = sorted(path.name for path in frames.iterdir())
    assert names == ["0000000000.png", "0000000001.png", "0000000002.png"]
    loads = []

    def counting_load(path, device):
        loads.append(device)
        return loaded["project"]

    monkeypatch.setattr(checkpoint, "load_networks", counting_load)
    argv = ["--sequence", str(frames), INTRINSICS, str(K), MODEL, str(folders["project"])]
    written = predict.main(argv)
    assert len(loads) == 1 and len(written) == 3
    captured = capsys.readouterr()
    assert "3/3" in captured.err  # tqdm's bar
    for paths, name in zip(written, names, strict=True):
        stem = name[:-4]
        assert paths["disp_npy"] == frames / f"{stem}_disp_multi.npy"  # beside the frame
        assert paths["disp_jpeg"].is_file() and paths["costvol_min_jpeg"].is_file()
    assert len(captured.out.split()) == 9
    # Each frame with the one before as its source; the first with a black one.
    nets, Kn = loaded["project"], json.loads(K.read_text())
    black = np.zeros((64, 96, 3), dtype=np.uint8)
    for index, paths in enumerate(written):
        source = frames / names[index - 1] if index else black
        expected = prediction.predict_outputs(nets, frames / names[index], source, Kn)["disp"]
        assert np.array_equal(np.load(paths["disp_npy"]), expected), index
    # Run again over the same folder (a glob this time): the outputs are not frames.
    loads.clear()
    written = predict.main(["--sequence", str(frames / "*"), *argv[2:], "--mode", "mono"])
    assert len(loads) == 1 and [paths["disp_npy"].name[:10] for paths in written] == [
        name[:10] for name in names
    ]


def test_sequence_errors(folders, sequence, tmp_path, capsys):
    frames, K = sequence
    base = [INTRINSICS, str(K), MODEL, str(folders["project"])]
    for argv, message in (
        (["--sequence", str(tmp_path / "none*.png")], "--sequence: no frames"),
        (["--sequence", str(frames), SOURCE, str(frames / "0000000000.png")], SOURCE),
        (["--sequence", str(frames), TARGET, str(frames / "0000000000.png")], "not allowed"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            predict.main(argv + base)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and err.count("\n") == 1 and message in err, err


@pytest.mark.parametrize("cuda", [False, True])
def test_device_is_cuda_when_available(cuda, folders, loaded, motorcycle, monkeypatch, tmp_path):
    devices = []

    def recording_load(path, device):
        devices.append(device)
        return loaded["project"]  # on the CPU: the test needs no GPU

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(checkpoint, "load_networks", recording_load)
    run(motorcycle["target"], folders["project"], tmp_path, "mono")
    assert devices == ["cuda" if cuda else "cpu"]
    devices.clear()
    run(motorcycle["target"], folders["project"], tmp_path, "mono", None, None, "--device", "cpu")
    assert devices == ["cpu"]


def test_non_finite_weights_are_refused_naming_the_file_and_the_tensor(
    folders, motorcycle, tmp_path, capsys
):
    nets = load_networks(folders["project"])
    name = "decoder.pose2.bias"
    with torch.no_grad():
        nets.pose.state_dict()[name][2] = float("inf")
    folder = tmp_path / "diverged"
    save_weights(folder, nets, OPTIONS)
    with pytest.raises(SystemExit) as stop:
        run(motorcycle["target"], folder, tmp_path / "out", "mono")
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert f"{folder / 'pose.pth'}: tensor pose2.bias holds 1 non-finite value" in err
    assert not list(tmp_path.rglob("*.npy"))  # nothing written


def test_a_16_bit_png_is_read_at_its_depth_not_clipped_to_white(loaded, tmp_path):
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (64, 96)).astype(np.uint16)
    Image.fromarray(grey.astype(np.uint8)).convert("RGB").save(tmp_path / "eight.png")
    Image.fromarray(grey * 257).save(tmp_path / "sixteen.png")  # 0..65535, the same image
    with Image.open(tmp_path / "sixteen.png") as picture:
        assert picture.mode.startswith("I")  # PIL opens it as 16-bit
    sixteen = prediction.image_tensor(tmp_path / "sixteen.png")
    eight = prediction.image_tensor(tmp_path / "eight.png")
    assert torch.equal(sixteen, eight)
    # convert("RGB") would clip every value above 255 of 65535: nearly all white.
    assert float((sixteen == 1.0).float().mean()) < 0.01
