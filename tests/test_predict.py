"""mfdgeo.train.predict (ManyDepth's test_simple): real photographs (the Middlebury
motorcycle pair that scikit-image ships) and synthetic frames, through
random-weight networks saved as this project's checkpoints and as a ManyDepth
folder; the files written, the inputs the networks get, and bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import architecture_options
from PIL import Image

from mfdgeo.models import save_manydepth
from mfdgeo.train import networks, predict, prediction
from mfdgeo.train.checkpoint import load_networks, save_weights
from mfdgeo.train.networks import build_networks
from mfdgeo.train.scenes import generate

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


def run(target, model, out, mode="multi", source=None, K=None):
    argv = [TARGET, str(target), MODEL, str(model), "--mode", mode, "--output_dir", str(out)]
    argv += [SOURCE, str(source)] if source is not None else []
    argv += [INTRINSICS, str(K)] if K is not None else []
    return predict.main(argv)


@pytest.mark.parametrize("kind", ["project", "manydepth"])
def test_motorcycle_depth_files(kind, folders, loaded, motorcycle, tmp_path, capsys):
    m = motorcycle
    paths = run(m["target"], folders[kind], tmp_path, "multi", m["source"], m["K"])
    assert paths == {
        "npy": tmp_path / "left_depth_multi.npy",
        "png": tmp_path / "left_depth_multi.png",
    }
    assert capsys.readouterr().out.split() == [str(paths["npy"]), str(paths["png"])]
    depth = np.load(paths["npy"])
    assert depth.dtype == np.float32 and depth.shape == m["size"] == (500, 741)
    assert np.all(np.isfinite(depth)) and depth.min() > 0
    with Image.open(paths["png"]) as picture:
        assert picture.size == (741, 500) and picture.mode == "RGB"
    # The file holds what the function gives in-process on the same frames.
    expected = prediction.predict_frames(
        loaded[kind], Image.open(m["target"]), Image.open(m["source"]), MOTORCYCLE_K, "multi_frame"
    )
    assert np.array_equal(depth, expected)


def test_motorcycle_mono_needs_no_source_and_differs_from_multi(
    folders, loaded, motorcycle, tmp_path
):
    m = motorcycle
    paths = run(m["target"], folders["project"], tmp_path, "mono")
    assert paths["png"] == tmp_path / "left_depth_mono.png" and paths["png"].is_file()
    mono = np.load(paths["npy"])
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


def test_the_network_gets_resized_frames_and_pixel_intrinsics(loaded, monkeypatch):
    """predict_depth replaced: it records its inputs and returns depth 2 on the
    left half and 8 on the right half of the network's 96 x 64 image."""
    calls = []

    def fake_predict_depth(nets, target, K, previous=None, mode="multi_frame", **flags):
        calls.append({"target": target, "K": K, "previous": previous, "mode": mode, **flags})
        depth = torch.full((1, 1, 64, 96), 8.0)
        depth[..., :48] = 2.0
        return {"depth": depth}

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
    predict.main([TARGET, str(target), SOURCE, str(source), INTRINSICS, str(K), MODEL, str(model)])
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
    (blocked / "left_depth_multi.npy").mkdir(parents=True)  # where the depth goes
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
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("python -m mfdgeo.train.predict: error: ")
    for name in names:
        assert name.format(**bad_inputs) in err


def test_command_line(folders, motorcycle, tmp_path):
    """``python -m mfdgeo.train.predict`` as a user runs it."""
    command = [sys.executable, "-m", "mfdgeo.train.predict", "--mode", "mono", "--output_dir"]
    command += [str(tmp_path), TARGET, str(motorcycle["target"]), MODEL, str(folders["manydepth"])]
    done = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    npy, png = tmp_path / "left_depth_mono.npy", tmp_path / "left_depth_mono.png"
    assert done.stdout.split() == [str(npy), str(png)]
    assert np.load(npy).shape == (500, 741) and png.is_file()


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
