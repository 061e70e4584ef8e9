#!/usr/bin/env bash
# The one prepared GPU check (issue 32), for a machine with one CUDA GPU and
# its own torch and Triton (written for an H100 with torch 2.11 and Triton
# 3.6), run from the repository with nothing installed: builds the C++
# extension against that torch, runs the Triton tests on
# the GPU (tests/test_triton_*.py with MFDGEO_TRITON_DEVICE=cuda, against the
# C++ kernels and the references on the CPU), then benchmarks/gpu.py. About
# 5 minutes on one H100; every step has its own time limit (90 + 170 + 200 s:
# under 8 minutes in all).
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]   (default: $OUT, else ./gpu-check)
#
# Writes machine.txt, build.log, tests.log, gpu.md (the table) and gpu.json.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-gpu-check}}"
mkdir -p "$out"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export MFDGEO_TRITON_DEVICE=cuda MAX_JOBS="${MAX_JOBS:-16}"
export TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-/tmp/mfdgeo-torch-extensions}"
unset TRITON_INTERPRET  # compiled kernels, not the interpreter
status=0

{
  python3 -c 'import platform, torch, triton; print("python", platform.python_version(), "torch", torch.__version__, "triton", triton.__version__, "gpu", torch.cuda.get_device_name(0))'
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader
  lscpu | grep -E 'Model name|^CPU\(s\)'
} 2>&1 | tee "$out/machine.txt"

echo "== build (the C++ extension against this torch, JIT-compiled from csrc/)"
# The loader's JIT build (torch.utils.cpp_extension.load, the flags of
# setup.py) needs no packaging tools; later processes load it from the cache.
timeout 90 python3 -c 'import mfdgeo.ops as ops; info = ops.backend_info(); print(info); raise SystemExit(info.backend != "cpp")' \
  > "$out/build.log" 2>&1 || { echo "build failed (tail of build.log):"; tail -5 "$out/build.log"; status=1; }
tail -1 "$out/build.log"

echo "== tests (the Triton kernels on the GPU)"
timeout 170 python3 -m pytest tests/test_triton_cost_volume.py tests/test_triton_backproject_warp.py \
  tests/test_triton_ssim.py -q -p no:cacheprovider 2>&1 | tee "$out/tests.log" | tail -15
[ "${PIPESTATUS[0]}" -eq 0 ] || status=1

echo "== benchmark"
timeout 200 python3 -m benchmarks.gpu --json "$out/gpu.json" 2> "$out/gpu.err" | tee "$out/gpu.md"
[ "${PIPESTATUS[0]}" -eq 0 ] || { status=1; tail -20 "$out/gpu.err"; }
exit $status
