"""How mfdgeo.ops finds its kernels: built, JIT-built, or none, and only when
an op first needs them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import mfdgeo.ops as ops
from mfdgeo.ops import _loader

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import json, os, sys, warnings
warnings.simplefilter("always")
caught = []
warnings.showwarning = lambda message, category, *args: caught.append((message, category))
import torch
import mfdgeo.ops as ops
import mfdgeo.ops
extensions = os.environ["TORCH_EXTENSIONS_DIR"]
loaded_at_import = "mfdgeo._C" in sys.modules or os.path.exists(extensions)
info = ops.backend_info()
ops.backend_info()  # a second call must not warn again
target = torch.randn(1, 2, 6, 7, dtype=torch.float64)
sources = torch.randn(1, 2, 6, 7, dtype=torch.float64)
K = torch.tensor([[4.0, 0, 3], [0, 4, 2.5], [0, 0, 1]], dtype=torch.float64)
T = torch.eye(4, dtype=torch.float64)[None].clone(); T[0, 0, 3] = 0.1
bins = torch.linspace(1, 4, 3, dtype=torch.float64)
cost, count = ops.cost_volume(target, sources, K, T, bins, border=1)
ref, ref_count = ops.cost_volume(target, sources, K, T, bins, border=1, backend="reference")
try:
    ops.cost_volume(target, sources, K, T, bins, backend="cpp")
    cpp_error = None
except ValueError as error:
    cpp_error = str(error)
print(json.dumps({
    "backend": info.backend, "source": info.source, "reason": info.reason,
    "warnings": [str(m) for m, category in caught if issubclass(category, RuntimeWarning)],
    "loaded_at_import": loaded_at_import,
    "max_diff": float((cost - ref).abs().max()), "same_count": bool((count == ref_count).all()),
    "count": int(count.sum()), "cpp_error": cpp_error,
}))
"""


def probe(tmp_path, **env):
    full_env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(tmp_path / "torch_extensions"), **env}
    result = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=tmp_path, env=full_env, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_backend_info_describes_the_active_backend():
    info = ops.backend_info()
    assert info.backend in ("cpp", "reference")
    assert info.reason and str(info).startswith("mfdgeo ops backend:")
    if info.backend == "cpp":
        assert "openmp=" in info.build_info


def test_forced_reference_warns_once_and_still_computes(tmp_path):
    out = probe(tmp_path, MFDGEO_NO_EXTENSION="1")
    assert not out["loaded_at_import"]
    assert (out["backend"], out["source"]) == ("reference", "none")
    assert len(out["warnings"]) == 1 and "MFDGEO_NO_EXTENSION" in out["warnings"][0]
    assert out["max_diff"] == 0 and out["same_count"] and out["count"] > 0
    assert "backend='cpp' is not available" in out["cpp_error"]


def test_without_a_compiler_falls_back_to_the_reference(tmp_path):
    out = probe(tmp_path, MFDGEO_IGNORE_BUILT="1", CXX=str(tmp_path / "no-such-compiler"))
    assert out["backend"] == "reference"
    assert "no C++ compiler" in out["reason"]
    assert len(out["warnings"]) == 1
    assert out["count"] > 0


@pytest.mark.slow
@pytest.mark.skipif(not (ROOT / "csrc").is_dir(), reason="needs a source checkout")
def test_source_checkout_without_build_compiles_csrc_just_in_time(tmp_path):
    out = probe(tmp_path, MFDGEO_IGNORE_BUILT="1")
    assert not out["loaded_at_import"]  # importing mfdgeo.ops compiled nothing
    assert (out["backend"], out["source"]) == ("cpp", "jit"), out["reason"]
    assert out["warnings"] == []
    assert out["max_diff"] < 1e-12 and out["same_count"] and out["count"] > 0
    assert out["cpp_error"] is None


IMPORTS_ONLY = """
import os, sys
import mfdgeo.geometry, mfdgeo.masks, mfdgeo.metrics, mfdgeo.losses
import mfdgeo.data.kitti, mfdgeo.cli.synthetic, mfdgeo.data.kitti_format
import mfdgeo.ops
assert "mfdgeo._C" not in sys.modules, "an import loaded the extension"
assert not os.path.exists(os.environ["TORCH_EXTENSIONS_DIR"]), "an import compiled csrc/"
print("ok")
"""


@pytest.mark.slow
def test_importing_data_geometry_and_ops_loads_no_extension(tmp_path):
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext"), "MFDGEO_IGNORE_BUILT": "1"}
    result = subprocess.run(
        [sys.executable, "-c", IMPORTS_ONLY], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


COMPILE_FIRST = """
import torch
import mfdgeo.ops as ops

@torch.compile(fullgraph=True, backend="aot_eager")
def loss(x, y):
    return ops.photometric_error(x, y).mean()

x = torch.rand(1, 3, 8, 8, requires_grad=True)
value = loss(x, torch.rand(1, 3, 8, 8))
value.backward()
print(ops.backend_info().backend, bool(x.grad.abs().sum() > 0))
"""


@pytest.mark.slow
@pytest.mark.requires_cpp
def test_first_call_inside_torch_compile_loads_the_kernels(tmp_path):
    """The kernels are loaded while torch.compile traces the first call."""
    result = subprocess.run(
        [sys.executable, "-c", COMPILE_FIRST], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["cpp", "True"]


EAGER_ONLY = """
import sys
import torch
import mfdgeo.ops as ops

ops.photometric_error(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))
print(ops.backend_info().backend, "torch._dynamo" in sys.modules)
"""


@pytest.mark.requires_cpp
def test_eager_calls_do_not_import_torch_compiles_tracer(tmp_path):
    """torch._dynamo costs 1-2 s of every tool's start-up (predict, evaluate):
    an eager program that never compiles must not import it."""
    result = subprocess.run(
        [sys.executable, "-c", EAGER_ONLY], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["cpp", "False"]


def test_a_build_for_another_torch_is_refused_with_a_clear_message(monkeypatch):
    import torch

    running = torch.__version__.split("+")[0]
    assert _loader.torch_version_mismatch(f"openmp=201511 torch={running}") is None
    message = _loader.torch_version_mismatch("openmp=201511 simd=avx2 torch=1.0.0")
    assert "compiled against torch 1.0.0" in message and running in message
    assert "rebuild" in message
    # A local or pre-release build of the same release is the same torch.
    monkeypatch.setattr(torch, "__version__", f"{running}a0+git1234abc")
    assert _loader.torch_version_mismatch(f"openmp=201511 torch={running}") is None
