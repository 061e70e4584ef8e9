"""Your own footage: ``--dataset folder`` (a folder of frames and a video file,
mfdgeo.data.folder and mfdgeo.data.video) and ``mfdgeo-predict --video``, on
a short video encoded from the synthetic generator's frames and a folder of
the same (decoded) frames; each bad input's one line."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import SPARSE_DATA, tiny_run
from PIL import Image

from mfdgeo.cli import predict, train
from mfdgeo.data import folder as folder_data
from mfdgeo.data import video
from mfdgeo.data.folder import FolderDataset, open_sequence, write_folder_split
from mfdgeo.data.loading import build_dataset, check_image_sizes
from mfdgeo.engine.checkpoint import load_networks
from mfdgeo.tasks.prediction import predict_outputs

REPOSITORY = Path(__file__).resolve().parents[1]
K_NORMALISED = [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]
FRAMES = 8  # SPARSE_DATA's frames per drive


def drive_frames(data, drive: int = 1) -> list[np.ndarray]:
    folder = data / "2011_01_01" / f"2011_01_01_drive_{drive:04d}_sync" / "image_02" / "data"
    return [np.asarray(Image.open(path).convert("RGB")) for path in sorted(folder.glob("*.png"))]


@pytest.fixture(scope="module")
def clips(module_tmp, synthetic_data):
    """A root with ``clip.mp4`` (drive 1's frames, H.264), ``frames/`` (the
    video's frames as the decoder gives them, PNG) and intrinsics.json."""
    root = module_tmp("clips")
    with video.Mp4Writer(root / "clip.mp4", rate=10) as writer:
        for frame in drive_frames(synthetic_data(**SPARSE_DATA)):
            writer.write(frame)
    (root / "frames").mkdir()
    for index, frame in enumerate(video.iter_frames(root / "clip.mp4")):
        Image.fromarray(frame).save(root / "frames" / f"f{index}.png")
    (root / "intrinsics.json").write_text(json.dumps(K_NORMALISED))
    return root


def test_video_round_trip_and_natural_order(clips):
    """The encoded video decodes to its 8 frames near the source frames
    (H.264 is lossy), and the folder's frames come in natural order."""
    decoded = list(video.iter_frames(clips / "clip.mp4"))
    assert len(decoded) == FRAMES and decoded[0].shape == (64, 128, 3)
    sequence = open_sequence(clips, "frames")
    assert [p.name for p in sequence.frames] == [f"f{i}.png" for i in range(FRAMES)]
    assert np.array_equal(np.asarray(Image.open(sequence.frames[3])), decoded[3])
    assert (
        list(video.iter_frames(clips / "clip.mp4", stride=3))[1].tobytes() == decoded[3].tobytes()
    )


def test_video_and_folder_batches_are_identical(clips, tmp_path):
    """The same frames from the video's cache and from the folder give the
    same training samples, augmentation included."""
    root = tmp_path / "root"
    root.mkdir()
    (root / "clip.mp4").symlink_to(clips / "clip.mp4")
    (root / "frames").symlink_to(clips / "frames", target_is_directory=True)
    (root / "intrinsics.json").write_text(json.dumps(K_NORMALISED))
    lines = {
        name: [(name, i, "l") for i in range(1, FRAMES - 1)] for name in ("clip.mp4", "frames")
    }
    sets = {
        name: build_dataset("folder", root, lines[name], 64, 96, is_train=True, seed=3)
        for name in lines
    }
    assert (root / "frame_cache" / "clip.mp4" / "stride_1" / "000007.png").is_file()
    for index in range(len(lines["frames"])):
        a, b = sets["clip.mp4"][index], sets["frames"][index]
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key
    sample = sets["frames"][0]
    assert sample[("color", 0, 0)].shape == (3, 64, 96)
    expected_K = torch.tensor(K_NORMALISED) * torch.tensor([[96.0], [64.0], [1.0]])
    K = sample[("K", 0)][:3, :3]
    if sample["flip"]:  # the principal point mirrored with the image
        expected_K[0, 2] = 96 - 1 - expected_K[0, 2]
    assert torch.allclose(K, expected_K)


def test_the_cache_is_decoded_once_and_again_for_a_changed_video(clips, tmp_path, capsys):
    root = tmp_path / "root"
    root.mkdir()
    (root / "clip.mp4").write_bytes((clips / "clip.mp4").read_bytes())
    (root / "intrinsics.json").write_text(json.dumps(K_NORMALISED))
    first = open_sequence(root, "clip.mp4", stride=2)
    assert len(first.frames) == FRAMES // 2
    assert "into the cache" in capsys.readouterr().err
    open_sequence(root, "clip.mp4", stride=2)
    assert "into the cache" not in capsys.readouterr().err
    with video.Mp4Writer(root / "clip.mp4", rate=10) as writer:  # another video, 3 frames
        for frame in list(video.iter_frames(clips / "clip.mp4"))[:6]:
            writer.write(frame)
    assert len(open_sequence(root, "clip.mp4", stride=2).frames) == 3
    assert "into the cache" in capsys.readouterr().err


def test_split_lines_have_every_neighbour(clips, tmp_path):
    root = tmp_path / "root"
    (root / "frames").mkdir(parents=True)
    for path in sorted((clips / "frames").iterdir()):
        (root / "frames" / path.name).write_bytes(path.read_bytes())
    (root / "intrinsics.json").write_text(json.dumps(K_NORMALISED))
    folder = write_folder_split(root, "mine", offsets=[0, -1, 1, -2], stride=1, progress=False)
    lines = (folder / "train_files.txt").read_text().split("\n")
    assert [line.split()[1] for line in lines if line] == ["2", "3", "4", "5", "6"]
    assert (folder / "val_files.txt").read_text() == ""
    strided = write_folder_split(root, "two", offsets=[0, -1, 1], stride=2, progress=False)
    assert (strided / "train_files.txt").read_text().split() == [
        "frames",
        "1",
        "l",
        "frames",
        "2",
        "l",
    ]
    with pytest.raises(ValueError, match="--frame_stride 1: the split .* --frame_stride 2"):
        FolderDataset(root, strided / "train_files.txt", 64, 96, frame_stride=1)


# What the README's commands get besides their own flags: a tiny, fast run.
TINY_TRAINING = ["--height", "64", "--width", "96", "--batch_size", "2", "--num_workers", "0",
                 "--num_depth_bins", "16", "--threads", "1", "--max_steps", "4"]  # fmt: skip


def readme_commands() -> list[str]:
    """The commands of the README's "Your own videos" block, one a line."""
    text = (REPOSITORY / "README.md").read_text()
    section = text[text.index("## Your own videos") :]
    block = re.search(r"```sh\n(.*?)```", section, flags=re.S).group(1)
    return [line for line in block.replace("\\\n", " ").splitlines() if line.strip()]


@pytest.mark.slow
def test_the_readmes_three_commands_train_on_a_video_and_predict_it(clips, tmp_path):
    """The README's commands as written (a tiny run's sizes added), on a
    video: the split is written on the fly, four steps train, and the depth
    video has one panel a frame, the disparity of frame k the network's with
    frame k - 1 as its source (a black one for the first)."""
    commands = readme_commands()
    assert [c.split()[0] for c in commands] == ["echo", "mfdgeo-train", "mfdgeo-predict"]
    (tmp_path / "clips").mkdir()
    (tmp_path / "clips" / "drive.mp4").write_bytes((clips / "clip.mp4").read_bytes())
    scripts = Path(sys.executable).parent  # the console scripts of this environment
    env = {**os.environ, "PATH": f"{scripts}{os.pathsep}{os.environ['PATH']}",
           "OMP_NUM_THREADS": "1"}  # fmt: skip
    extra = {"mfdgeo-train": TINY_TRAINING, "mfdgeo-predict": ["--save_npy"]}
    for command in commands:
        argv = " ".join([command, *extra.get(command.split()[0], [])])
        done = subprocess.run(["bash", "-c", argv], cwd=tmp_path, env=env, capture_output=True,
                              text=True)  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "clips" / "splits" / "clips" / "train_files.txt").read_text().count(
        "\n"
    ) == 6
    assert "frames/s" in done.stderr
    panels = list(video.iter_frames(tmp_path / "drive_depth.mp4"))
    assert len(panels) == FRAMES and panels[0].shape == (128, 128, 3)  # wide: depth below
    nets = load_networks(sorted((tmp_path / "runs" / "clips" / "models").glob("weights_*"))[-1])
    decoded = list(video.iter_frames(tmp_path / "clips" / "drive.mp4"))
    saved = [np.load(tmp_path / "drive_depth_disp" / f"{k:06d}.npy") for k in range(FRAMES)]
    for k in (0, 5):
        source = np.zeros_like(decoded[0]) if k == 0 else decoded[k - 1]
        expected = predict_outputs(nets, decoded[k], source, np.array(K_NORMALISED))["disp"]
        np.testing.assert_allclose(saved[k], expected, rtol=0, atol=1e-6)
    # Another source gives another disparity, by far more than the tolerance
    # above (after a few steps the cost volume moves it by about 5e-5).
    other = predict_outputs(nets, decoded[5], decoded[5], np.array(K_NORMALISED))["disp"]
    assert np.abs(other - saved[5]).max() > 1e-5


# --- bad input -----------------------------------------------------------------------


def write_root(tmp_path, frames=4, size=(96, 64)):
    root = tmp_path / "root"
    (root / "seq").mkdir(parents=True)
    for index in range(frames):
        Image.new("RGB", size, (index * 20, 0, 0)).save(root / "seq" / f"{index}.png")
    (root / "intrinsics.json").write_text(json.dumps(K_NORMALISED))
    return root


def test_a_short_sequence_names_the_file(tmp_path):
    root = write_root(tmp_path, frames=2)
    with pytest.raises(
        ValueError, match=r"'.*seq' has 2 frames, fewer than the 3 that a line needs"
    ):
        write_folder_split(root, "s", [0, -1, 1], progress=False)


def test_missing_and_pixel_intrinsics(tmp_path):
    root = write_root(tmp_path)
    (root / "intrinsics.json").unlink()
    with pytest.raises(
        ValueError, match=r"no intrinsics for the sequence '.*seq': .*intrinsics\.json"
    ):
        open_sequence(root, "seq")
    (root / "seq" / "intrinsics.json").write_text(
        json.dumps([[700, 0, 48], [0, 700, 32], [0, 0, 1]])
    )
    with pytest.raises(ValueError, match=r"intrinsics of '.*seq'.*looks like intrinsics in pixels"):
        open_sequence(root, "seq")


def test_frames_of_different_sizes_and_an_unreadable_frame(tmp_path):
    root = write_root(tmp_path)
    Image.new("RGB", (48, 32)).save(root / "seq" / "2.png")
    dataset = FolderDataset(root, [("seq", 1, "l")], 64, 96)
    with pytest.raises(ValueError, match=r"2\.png is 48 x 32, but the first frame .* is 96 x 64"):
        check_image_sizes(dataset)
    (root / "seq" / "2.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"cannot read the frame .*2\.png"):
        check_image_sizes(dataset)


def test_a_video_the_decoder_cannot_open(tmp_path):
    root = write_root(tmp_path)
    (root / "broken.mp4").write_bytes(b"\x00" * 1000)
    with pytest.raises(ValueError, match=r"the decoder cannot open the video '.*broken\.mp4'"):
        open_sequence(root, "broken.mp4")


def test_without_pyav_the_error_names_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "av", None)  # import av raises ImportError
    with pytest.raises(ValueError, match=r"pip install 'mfdgeo\[video\]'"):
        list(video.iter_frames(tmp_path / "x.mp4"))


def test_a_name_with_white_space(tmp_path):
    root = write_root(tmp_path)
    (root / "seq").rename(root / "my seq")
    with pytest.raises(ValueError, match="may not hold white space"):
        folder_data.sequence_names(root)


def train_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as stop:
        train.main(argv)
    assert stop.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err[-1].startswith("python -m mfdgeo.cli.train: error: ")
    return err[-1]


def test_the_trainer_names_a_bad_folder_in_one_line(tmp_path, capsys):
    root = write_root(tmp_path, frames=2)
    argv = tiny_run(root, tmp_path / "runs", "m", "--recipe", "manydepth", "--max_steps", "1")
    line = train_error([*argv, "--dataset", "folder", "--split", "s"], capsys)
    assert "has 2 frames, fewer than the 3 that a line needs" in line
    line = train_error([*argv, "--frame_stride", "2"], capsys)  # --dataset synthetic
    assert "--frame_stride must be >= 1, and is for --dataset folder" in line


def predict_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as stop:
        predict.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("python -m mfdgeo.cli.predict: error: ")
    return err


def test_predict_video_bad_input(clips, tmp_path, capsys, monkeypatch):
    base = ["--video", str(clips / "clip.mp4"), "--model_path", str(tmp_path), "--mode", "mono"]
    assert "--out must name an .mp4 file" in predict_error([*base, "--out", "x.avi"], capsys)
    line = predict_error(
        ["--video", str(tmp_path / "no.mp4"), "--model_path", str(tmp_path), "--mode", "mono"],
        capsys,
    )
    assert "--video: no such file" in line
    line = predict_error([*base[:4], "--mode", "multi"], capsys)
    assert "--intrinsics_json_path is required with --mode multi" in line
    assert "--out: only with --video" in predict_error(
        ["--sequence", str(clips / "frames"), "--model_path", str(tmp_path), "--mode", "mono",
         "--out", "x.mp4"], capsys)  # fmt: skip
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "av" else real(name, *a)
    )
    assert "pip install 'mfdgeo[video]'" in predict_error(base, capsys)


@pytest.fixture(scope="module")
def random_weights(module_tmp):
    from helpers import architecture_options

    from mfdgeo.engine.checkpoint import save_weights
    from mfdgeo.engine.networks import build_networks

    torch.manual_seed(0)
    folder = module_tmp("weights") / "w"
    options = architecture_options(height=64, width=128, teacher="resnet18")
    save_weights(folder, build_networks(options), options)
    return folder


def level_road(height: int, width: int, camera_height: float) -> np.ndarray:
    """The depth of a flat road ``camera_height`` below a level camera with
    K_NORMALISED at height x width (0 above the horizon: no depth)."""
    fy, cy = K_NORMALISED[1][1] * height, K_NORMALISED[1][2] * height
    rows = np.arange(height, dtype=np.float64)[:, None]  # pixel centres at integer rows
    depth = np.where(rows > cy + 1, camera_height * fy / np.maximum(rows - cy, 1e-9), 0.0)
    return np.broadcast_to(depth, (height, width)).astype(np.float32).copy()


def test_predict_video_with_the_camera_height_writes_metric_depth(
    clips, random_weights, tmp_path, monkeypatch, capsys
):
    """--camera_height with --save_npy: each frame's depth in metres, from a
    network whose depth is the road 1.65 m below in another unit (x 0.3)."""
    from mfdgeo.tasks import video_prediction

    truth = level_road(64, 128, 1.65)

    def road_outputs(nets, frame, source, K, mode, keep_aspect):
        return {"depth": truth * np.float32(0.3), "disp": np.zeros((1, 1, 64, 128), np.float32)}

    monkeypatch.setattr(video_prediction, "predict_outputs", road_outputs)
    out = tmp_path / "metric.mp4"
    predict.main(["--video", str(clips / "clip.mp4"), "--out", str(out), "--model_path",
                  str(random_weights), "--intrinsics_json_path", str(clips / "intrinsics.json"),
                  "--camera_height", "1.65", "--save_npy"])  # fmt: skip
    err = capsys.readouterr().err
    assert f"--camera_height 1.65 m: scale x{1 / 0.3:.4g} (median of {FRAMES} frames)" in err
    for k in (0, FRAMES - 1):
        depth = np.load(tmp_path / "metric_depth" / f"{k:06d}.npy")
        valid = truth > 0
        np.testing.assert_allclose(depth[valid], truth[valid], rtol=5e-3)
    assert len(list((tmp_path / "metric_disp").iterdir())) == FRAMES
    line = predict_error(["--video", str(clips / "clip.mp4"), "--model_path", str(random_weights),
                          "--mode", "mono", "--camera_height", "1.65"], capsys)  # fmt: skip
    assert "--camera_height needs --intrinsics_json_path" in line
