"""How `import mfdgeo.ops` finds its kernels: built, JIT-built, or none."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import mfdgeo.ops as ops

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import json, warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import torch
    import mfdgeo.ops as ops
    import mfdgeo.ops  # a second import must not warn again
info = ops.backend_info()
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
    "warnings": [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)],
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


@pytest.mark.skipif(not (ROOT / "csrc").is_dir(), reason="needs a source checkout")
def test_source_checkout_without_build_compiles_csrc_just_in_time(tmp_path):
    out = probe(tmp_path, MFDGEO_IGNORE_BUILT="1")
    assert (out["backend"], out["source"]) == ("cpp", "jit"), out["reason"]
    assert out["warnings"] == []
    assert out["max_diff"] < 1e-12 and out["same_count"] and out["count"] > 0
    assert out["cpp_error"] is None
