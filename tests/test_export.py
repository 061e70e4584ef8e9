"""mfdgeo-export (mfdgeo.cli.export, mfdgeo.tasks.export): random-weight
networks saved as weights folders (a ResNet-18 teacher run, a final run with
fusion, a ManyDepth folder), exported to ONNX at 64 x 96 or 64 x 128 and run in
onnxruntime against the library's torch inference on inputs the tests make;
and every bad input, which is one line and exit code 2."""

from __future__ import annotations

import contextlib
import io
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from helpers import architecture_options

from mfdgeo.cli import export as cli
from mfdgeo.engine.checkpoint import load_networks, save_weights
from mfdgeo.engine.networks import build_networks, predict_depth
from mfdgeo.models import save_manydepth
from mfdgeo.tasks import export

ROOT = Path(__file__).resolve().parents[1]
TEACHER = architecture_options(recipe="teacher", teacher="resnet18")
FINAL = architecture_options(recipe="final")
MANYDEPTH = architecture_options(
    recipe="manydepth", teacher="resnet18", no_fusion=True, cost_volume_grad=False
)
BINS = {"final": (2.5, 30.0), "manydepth": (1.0, 40.0)}
TOLERANCE = 1e-4


def sharpen(nets):
    """Random weights give a disparity of about 0.5 everywhere and a pose net
    that hardly moves the camera: scaled up, the disparity spans (0, 1) and
    the camera moves about 0.3 sideways and 0.1 forwards, so that the cost
    volume decides the depth and 1e-4 is a tight tolerance."""
    with torch.no_grad():
        for net in (nets.depth, nets.teacher):
            for head in [] if net is None else net.decoder.dispconv.values():
                head.conv.weight.mul_(20)
        if nets.pose is not None:
            nets.pose.decoder.pose2.bias[3:] = torch.tensor([30.0, 0.0, 10.0])
        if nets.depth is not None:  # the cost volume's channels of the reduce convolution
            nets.depth.reduce[0].weight[:, -nets.depth.num_depth_bins :].mul_(30)
    return nets


@pytest.fixture(scope="module")
def folders(module_tmp):
    """Weights folders: ``teacher`` and ``other_teacher`` (one architecture,
    two seeds; no multi-frame network), ``final`` (this project's format,
    fusion, HRNet-18 teacher) and ``manydepth`` (ManyDepth's format and
    matching rules, no teacher)."""
    root = module_tmp("weights")
    for name, seed in (("teacher", 1), ("other_teacher", 2)):
        torch.manual_seed(seed)
        save_weights(root / name, sharpen(build_networks(TEACHER)), TEACHER)
    torch.manual_seed(3)
    nets = sharpen(build_networks(FINAL))
    nets.min_depth_bin, nets.max_depth_bin = BINS["final"]
    save_weights(root / "final", nets, FINAL)
    torch.manual_seed(4)
    nets = sharpen(build_networks(MANYDEPTH))
    low, high = BINS["manydepth"]
    save_manydepth(
        root / "manydepth", nets.depth, nets.pose, height=64, width=96,
        min_depth_bin=low, max_depth_bin=high,
    )  # fmt: skip
    return {name: root / name for name in ("teacher", "other_teacher", "final", "manydepth")}


# name: (folder, the command line's flags besides the folder and --out)
EXPORTS = {
    "mono": ("teacher", ["--mode", "mono", "--height", "64", "--width", "128"]),
    "multi": ("final", ["--mode", "multi"]),
    "manydepth": ("manydepth", ["--mode", "multi", "--batch", "1"]),
}


@pytest.fixture(scope="module")
def exported(folders, module_tmp):
    """Each of EXPORTS through the command line: {name: {"path", "result",
    "printed"}} (about 35 s in all on the shared machine)."""
    root = module_tmp("onnx")
    done = {}
    for name, (folder, flags) in EXPORTS.items():
        path = root / f"{name}.onnx"
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            argv = ["--load_weights_folder", str(folders[folder]), "--out", str(path), *flags]
            result = cli.main(argv)
        done[name] = {"path": path, "result": result, "printed": printed.getvalue()}
    return done


def session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def frames(seed: int, batch: int, height: int, width: int):
    """A smooth random scene and the frame before it (the scene moved 2 px
    left, with a little noise), as a video gives them, and pixel intrinsics
    of the size (another camera per seed)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch, 3, height // 8, width // 8 + 1, generator=g)
    scene = F.interpolate(coarse, size=(height, width + 8), mode="bilinear", align_corners=False)
    target = scene[..., 4 : 4 + width]
    source = (scene[..., 6 : 6 + width] + 0.02 * torch.randn(target.shape, generator=g)).clamp(0, 1)
    focal = (0.5 + torch.rand(batch, generator=g)) * width
    K = torch.zeros(batch, 3, 3)
    K[:, 0, 0], K[:, 1, 1], K[:, 2, 2] = focal, focal * 1.02, 1.0
    K[:, 0, 2], K[:, 1, 2] = width / 2 - 1.5, height / 2 + 0.5
    return target.contiguous(), source.contiguous(), K


def onnx_outputs(model, target, source=None, K=None) -> tuple[np.ndarray, np.ndarray]:
    """The model's (disp, depth) for the frames (and K, for a multi-frame model)."""
    feed = {"image": target.numpy()}
    if source is not None:
        feed.update(source_image=source.numpy(), K=K.numpy())
    disp, depth = model.run(["disp", "depth"], feed)
    return disp, depth


@pytest.mark.slow
@pytest.mark.parametrize("name", list(EXPORTS))
def test_onnxruntime_gives_torchs_disparity_on_new_frames(name, exported, folders):
    """The library's inference in torch (predict_depth, the C++ kernels) and
    the exported model agree to 1e-4 on inputs of three seeds, at every
    batch size the model takes, and its depth is Monodepth2's of its
    disparity with the folder's depth range."""
    nets = load_networks(folders[EXPORTS[name][0]])
    model = session(exported[name]["path"])
    height, width = (64, 128) if name == "mono" else (64, 96)
    batches = (1,) if name == "manydepth" else (1, 3)
    worst = 0.0
    for seed in (10, 11, 12):
        for batch in batches:
            target, source, K = frames(seed, batch, height, width)
            if name == "mono":
                expected = predict_depth(nets, target, K, mode="teacher")
                disp, depth = onnx_outputs(model, target)
            else:
                expected = predict_depth(nets, target, K, {-1: source}, mode="multi_frame")
                disp, depth = onnx_outputs(model, target, source, K)
            assert disp.shape == (batch, 1, height, width)
            worst = max(worst, float(np.abs(disp - expected["disp"].numpy()).max()))
            scaled = 1 / nets.max_depth + (1 / nets.min_depth - 1 / nets.max_depth) * disp
            np.testing.assert_allclose(depth, 1 / scaled, rtol=1e-5)
    print(f"{name}: onnxruntime vs torch disparity max abs difference {worst:.3g}")
    assert worst <= TOLERANCE


@pytest.mark.slow
@pytest.mark.parametrize("name", ["multi", "manydepth"])
def test_the_cost_volume_is_in_the_graph(name, exported, folders):
    """The source frame and K change the disparity as they change torch's:
    the graph matches the frames at run time, it has not folded a cost
    volume of the export's example into constants. Each change moves the
    disparity by ten times the tolerance or more."""
    nets = load_networks(folders[EXPORTS[name][0]])
    model = session(exported[name]["path"])
    target, source, K = frames(20, 1, 64, 96)
    other_source = frames(21, 1, 64, 96)[1]
    long_lens = K.clone()
    long_lens[:, :2, :2] *= 3
    seen = []
    for src, cam in ((source, K), (other_source, K), (source, long_lens)):
        disp = onnx_outputs(model, target, src, cam)[0]
        expected = predict_depth(nets, target, cam, {-1: src}, mode="multi_frame")["disp"]
        assert np.abs(disp - expected.numpy()).max() <= TOLERANCE
        seen.append(disp)
    assert np.abs(seen[0] - seen[1]).max() > 10 * TOLERANCE
    assert np.abs(seen[0] - seen[2]).max() > 10 * TOLERANCE


@pytest.mark.slow
def test_the_models_are_standard_onnx_with_named_inputs_and_fixed_bins(exported):
    """Only the standard domain (no custom op: the cost volume is GridSample),
    the names and shapes the docstring gives, and the bins in the metadata."""
    for name, done in exported.items():
        model = onnx.load(str(done["path"]))
        onnx.checker.check_model(model, full_check=True)
        assert {node.domain for node in model.graph.node} <= {"", "ai.onnx"}, name
        assert model.opset_import[0].version == 18
        ops = {node.op_type for node in model.graph.node}
        inputs = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]
                  for i in model.graph.input}  # fmt: skip
        outputs = [o.name for o in model.graph.output]
        assert outputs == ["disp", "depth"], name
        meta = {p.key: p.value for p in model.metadata_props}
        if name == "mono":
            assert inputs["image"][1:] == [3, 64, 128] and isinstance(inputs["image"][0], str)
            assert list(inputs) == ["image"] and "GridSample" not in ops
            continue
        assert list(inputs) == ["image", "source_image", "K"], name
        assert "GridSample" in ops, name
        batch = 1 if name == "manydepth" else inputs["K"][0]
        assert inputs["K"] == [batch, 3, 3] and inputs["source_image"] == [batch, 3, 64, 96]
        low, high = BINS[EXPORTS[name][0]]
        assert float(meta["mfdgeo.min_depth_bin"]) == pytest.approx(low)
        assert float(meta["mfdgeo.max_depth_bin"]) == pytest.approx(high)


@pytest.mark.slow
def test_the_command_line_prints_what_it_wrote_and_the_difference(exported):
    for name, done in exported.items():
        lines = done["printed"].splitlines()
        assert len(lines) == 2, lines
        assert str(done["path"]) in lines[0] and "opset 18" in lines[0]
        assert ("depth bins" in lines[0]) == (name != "mono")
        assert lines[1].startswith("export: onnxruntime vs torch: disparity max abs difference")
        assert lines[1].endswith(": ok")


@pytest.mark.slow
def test_a_model_that_differs_from_torch_fails_the_check_with_exit_1(
    exported, folders, tmp_path, monkeypatch, capsys
):
    """The check runs the model it was given: a model of other weights (the
    teacher of another seed) in place of the export fails it, exit 1, one
    line, and the model stays for inspection."""
    made = exported["mono"]
    info = {k: v for k, v in made["result"].items() if k not in ("folder", "out", "check")}

    def other_model(nets, mode, out, height, width, batch=None):
        shutil.copy(made["path"], out)
        return dict(info)

    monkeypatch.setattr(export, "export_graph", other_model)
    out = tmp_path / "other.onnx"
    argv = ["--load_weights_folder", str(folders["other_teacher"]), "--out", str(out)]
    with pytest.raises(SystemExit) as stopped:
        cli.main([*argv, "--mode", "mono", "--height", "64", "--width", "128"])
    assert stopped.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{cli.PROG}: error: onnxruntime vs torch")
    assert "differs from torch" in err[0] and out.is_file()
    difference = float(err[0].split("difference ")[1].split()[0])
    assert difference > 1e-3


@pytest.mark.filterwarnings("ignore::FutureWarning")  # torch.export's own
def test_the_inverse_of_k_exports_for_any_invertible_3x3_matrix(tmp_path):
    """The translation of linalg_inv_ex that the cost volume needs: a batch
    of skewed, rotated, badly scaled 3 x 3 matrices, against numpy."""
    pytest.importorskip("onnxscript")

    class Inverse(torch.nn.Module):  # no parameters: training mode changes nothing
        def forward(self, A):
            return torch.linalg.inv_ex(A)[0]

    inverse = Inverse().eval()
    g = torch.Generator().manual_seed(5)
    A = torch.randn(4, 3, 3, generator=g, dtype=torch.float64) + 3 * torch.eye(3)
    A[0] = torch.tensor([[700.0, 0.3, 320.0], [0.0, 710.0, 96.0], [0.0, 0.0, 1.0]])
    with contextlib.redirect_stdout(io.StringIO()), export._quiet_exporter():
        program = torch.onnx.export(
            inverse,
            (A[:2].float(),),
            dynamo=True,
            opset_version=export.OPSET,
            input_names=["A"],
            dynamic_shapes=({0: torch.export.Dim("batch", min=1)},),
            custom_translation_table={torch.ops.aten.linalg_inv_ex.default: export._inverse_3x3},
        )
    program.save(str(tmp_path / "inverse.onnx"))
    got = session(tmp_path / "inverse.onnx").run(None, {"A": A.float().numpy()})[0]
    expected = np.linalg.inv(A.numpy())
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-6)


# --- bad input: one line, exit code 2 -----------------------------------------


def refused(capsys, argv) -> str:
    """The one line with which ``mfdgeo-export argv`` ends, asserting exit 2."""
    with pytest.raises(SystemExit) as stopped:
        cli.main(argv)
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"{cli.PROG}: error: ")
    return err[0]


def test_a_folder_without_the_modes_network_is_refused(folders, tmp_path, capsys):
    out = str(tmp_path / "m.onnx")
    line = refused(capsys, ["--load_weights_folder", str(folders["teacher"]), "--out", out])
    assert "has no multi-frame network" in line and "--mode mono" in line
    flags = ["--load_weights_folder", str(folders["manydepth"]), "--out", out, "--mode", "mono"]
    assert "has no single-frame network" in refused(capsys, flags)
    assert not Path(out).exists()


@pytest.mark.parametrize(
    "flags, says",
    [
        (["--height", "50"], "--height must be a multiple of 32 of at least 64, got 50"),
        (["--width", "32"], "--width must be a multiple of 32 of at least 64, got 32"),
        (["--batch", "0"], "--batch must be >= 1"),
        (["--mode", "zero_cost_volume"], "invalid choice"),
    ],
)
def test_bad_flags_are_refused_before_torch_runs(flags, says, folders, tmp_path, capsys):
    argv = ["--load_weights_folder", str(folders["teacher"]), "--out", str(tmp_path / "m.onnx")]
    assert says in refused(capsys, [*argv, *flags])


def test_a_missing_folder_and_a_folder_as_out_are_refused(folders, tmp_path, capsys):
    missing = str(tmp_path / "no_such_weights")
    line = refused(capsys, ["--load_weights_folder", missing, "--out", str(tmp_path / "m.onnx")])
    assert line.endswith(f"--load_weights_folder: no such folder {missing}")
    line = refused(
        capsys, ["--load_weights_folder", str(folders["teacher"]), "--out", str(tmp_path)]
    )
    assert "--out" in line and "is a folder" in line


@pytest.mark.parametrize("module", export.EXTRAS)
def test_a_missing_extra_names_the_install_command(module, folders, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
    out = tmp_path / "m.onnx"
    argv = ["--load_weights_folder", str(folders["teacher"]), "--out", str(out), "--mode", "mono"]
    line = refused(capsys, argv)
    assert module in line and "pip install 'mfdgeo[export]'" in line
    assert not out.exists()


def test_the_library_refuses_bad_sizes_and_modes_with_value_errors(folders, tmp_path):
    with pytest.raises(ValueError, match="--width must be a multiple of 32"):
        export.export_onnx(folders["teacher"], tmp_path / "m.onnx", "mono", 64, 100)
    with pytest.raises(ValueError, match="--mode must be one of"):
        export.export_onnx(folders["teacher"], tmp_path / "m.onnx", "mono_frame")
    with pytest.raises(FileNotFoundError):
        export.export_onnx(tmp_path / "none", tmp_path / "m.onnx", "mono")


def test_the_parsers_modes_are_the_librarys_and_help_needs_no_torch():
    assert cli.MODES == export.MODES and cli.MIN_SIZE == export.MIN_SIZE
    code = "import sys, mfdgeo.cli.export; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert done.stdout.strip() == "False", done.stderr
