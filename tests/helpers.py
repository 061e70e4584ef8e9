"""Test helpers shared by the test modules (imported as ``helpers``; pytest
advises against importing conftest): geometry builders, the ``requires_cpp``
marker and the backend parameter list, the small networks' architecture
options, and the benchmark scripts run from the tests."""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

# Skipped (with its reason shown) where the C++ extension is not available;
# conftest.py checks it once, so that collection does not load the extension.
requires_cpp = pytest.mark.requires_cpp

# Where tests/test_triton_*.py run the Triton kernels: CPU tensors in Triton's
# interpreter (the suite), or a GPU (benchmarks/gpu_check.sh sets "cuda").
TRITON_DEVICE = os.environ.get("MFDGEO_TRITON_DEVICE", "cpu")


def on_triton_device(value):
    """``value`` (a tensor, or a list, tuple or dict of them) moved to
    TRITON_DEVICE, differentiably; anything else as it is."""
    if isinstance(value, torch.Tensor):
        return value.to(TRITON_DEVICE)
    if isinstance(value, (list, tuple)):
        return type(value)(on_triton_device(v) for v in value)
    if isinstance(value, dict):
        return {k: on_triton_device(v) for k, v in value.items()}
    return value


# Parametrise a test over both backends; the cpp case needs the extension.
BACKENDS = [pytest.param("cpp", marks=requires_cpp), "reference"]


def rotation(axis, angle, dtype=torch.float64):
    """Rodrigues rotation about `axis` by `angle` radians (test helper)."""
    axis = torch.as_tensor(axis, dtype=dtype)
    axis = axis / axis.norm()
    x, y, z = axis.tolist()
    skew = torch.tensor([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=dtype)
    return torch.eye(3, dtype=dtype) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def random_pose(generator, max_angle=0.15, max_translation=0.4, dtype=torch.float64):
    axis = torch.randn(3, generator=generator, dtype=dtype)
    angle = float(torch.rand(1, generator=generator)) * max_angle
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = rotation(axis, angle, dtype)
    T[:3, 3] = (torch.rand(3, generator=generator, dtype=dtype) * 2 - 1) * max_translation
    return T


def random_poses(B, S, generator, dtype=torch.float64, **kwargs):
    """[B, S, 4, 4] random rigid transforms."""
    poses = [random_pose(generator, dtype=dtype, **kwargs) for _ in range(B * S)]
    if not poses:
        return torch.empty(B, S, 4, 4, dtype=dtype)
    return torch.stack(poses).reshape(B, S, 4, 4)


def intrinsics(H, W, dtype=torch.float64, scale=1.0):
    """A KITTI-like pinhole K for an H x W image, [3, 3]."""
    return torch.tensor(
        [[0.58 * W * scale, 0, 0.5 * (W - 1)], [0, 1.92 * H * scale, 0.5 * (H - 1)], [0, 0, 1]],
        dtype=dtype,
    )


# --- seeded random cases of the ops (float64 unless asked otherwise) --------


def cost_volume_case(
    B=2,
    S=1,
    C=5,
    H=11,
    W=14,
    D=8,
    border=2,
    dtype=torch.float64,
    per_batch_bins=False,
    k_source=False,
    noncontiguous=False,
    seed=0,
    max_angle=0.15,
    max_translation=0.4,
    bins_range=(0.5, 10.0),
):
    """Arguments of ``cost_volume``: (target [B, C, H, W], sources [B, S, C, H, W],
    K [B, 3, 3], T [B, S, 4, 4], depth_bins [D] (or [B, D] with
    ``per_batch_bins``), kwargs with ``border`` and, with ``k_source``, a
    [B, S, 3, 3] ``K_source``)."""
    g = torch.Generator().manual_seed(seed)
    if noncontiguous:
        target = torch.randn(B, H, W, C, generator=g, dtype=dtype).permute(0, 3, 1, 2)
        sources = torch.randn(B, S, 2 * C, H, W, generator=g, dtype=dtype)[:, :, ::2]
    else:
        target = torch.randn(B, C, H, W, generator=g, dtype=dtype)
        sources = torch.randn(B, S, C, H, W, generator=g, dtype=dtype)
    K = intrinsics(H, W, dtype).expand(B, 3, 3).clone()
    T = random_poses(B, S, g, max_angle=max_angle, max_translation=max_translation).to(dtype)
    if per_batch_bins:
        lo = 0.5 + torch.rand(B, 1, generator=g, dtype=torch.float64)
        bins = (lo + torch.linspace(0, 8, D, dtype=torch.float64) * (1 + lo)).to(dtype)
    else:
        bins = torch.linspace(*bins_range, D, dtype=dtype)
    kwargs = {"border": border}
    if k_source:
        K_source = intrinsics(H, W, dtype, scale=1.1).expand(B, S, 3, 3).clone()
        K_source[..., 0, 2] += 0.7
        kwargs["K_source"] = K_source
    return target, sources, K, T, bins, kwargs


def warp_case(
    B=2,
    C=3,
    H=9,
    W=13,
    dtype=torch.float64,
    seed=0,
    k_source=False,
    noncontiguous=False,
    max_angle=0.1,
    max_translation=0.5,
    depth_range=(1.0, 20.0),
):
    """Arguments of ``backproject_warp``: (source [B, C, H, W], depth
    [B, 1, H, W], K [B, 3, 3], T [B, 4, 4], kwargs with, with ``k_source``, a
    [B, 3, 3] ``K_source``)."""
    g = torch.Generator().manual_seed(seed)
    if noncontiguous:
        source = torch.randn(B, H, W, 2 * C, generator=g, dtype=dtype)[..., ::2].permute(0, 3, 1, 2)
    else:
        source = torch.randn(B, C, H, W, generator=g, dtype=dtype)
    lo, hi = depth_range
    depth = lo + (hi - lo) * torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    K = intrinsics(H, W, dtype).expand(B, 3, 3).clone()
    T = random_poses(B, 1, g, max_angle=max_angle, max_translation=max_translation)[:, 0].to(dtype)
    kwargs = {}
    if k_source:
        K_source = intrinsics(H, W, dtype, scale=0.9).expand(B, 3, 3).clone()
        K_source[:, 1, 2] -= 0.6
        kwargs["K_source"] = K_source
    return source, depth, K, T, kwargs


# [B, C, H, W] of the image ops' reference comparisons: H, W >= 2 (the reflection padding).
IMAGE_SHAPES = {
    "basic": (2, 3, 9, 13),
    "two_by_two": (1, 2, 2, 2),
    "two_rows": (2, 1, 2, 7),
    "two_columns": (1, 3, 6, 2),
    "odd": (3, 5, 7, 11),
    "one_channel": (2, 1, 12, 5),
    "empty_batch": (0, 3, 6, 8),
}


def images(shape, dtype=torch.float64, seed=0, noncontiguous=False):
    """Two random images in [0, 1) of `shape` ([B, C, H, W]), optionally channel-strided."""
    g = torch.Generator().manual_seed(seed)
    B, C, H, W = shape

    def make():
        if noncontiguous:
            wide = torch.rand(B, H, W, 2 * C, generator=g, dtype=dtype)
            return wide[..., ::2].permute(0, 3, 1, 2)
        return torch.rand(B, C, H, W, generator=g, dtype=dtype)

    return make(), make()


def assert_close_to_scale(actual, expected, rel, msg=""):
    """max |actual - expected| <= rel * max(|expected|), elementwise shapes equal:
    a tolerance relative to the tensor's scale, for results summed in another
    order (small elements are not held to a tighter absolute bound than large)."""
    assert actual.shape == expected.shape, msg
    assert actual.dtype == expected.dtype, msg
    if expected.numel() == 0:
        return
    scale = expected.abs().max().item()
    error = (actual - expected).abs().max().item()
    assert error <= rel * scale, f"{msg}: max error {error:.3g} > {rel:g} * {scale:.3g}"


def assert_backends_agree_in_gradient(loss, inputs, rtol, atol, backends=("cpp", "reference")):
    """The gradients of ``loss(*leaves, backend=...)`` with respect to fresh
    copies of ``inputs`` are non-zero and close in the two backends."""
    grads = {}
    for backend in backends:
        leaves = [x.clone().requires_grad_() for x in inputs]
        grads[backend] = torch.autograd.grad(loss(*leaves, backend=backend), leaves)
    for cpp, ref in zip(*(grads[b] for b in backends), strict=True):
        assert cpp.abs().sum() > 0
        torch.testing.assert_close(cpp, ref, rtol=rtol, atol=atol)


# --- the training side ----------------------------------------------------------


def architecture_options(**changes) -> dict:
    """The architecture options (mfdgeo.engine.networks.ARCHITECTURE) of the
    tests' small networks: stage 2 (fusion, HRNet-18 teacher) at 96 x 64 with
    16 bins, ``changes`` applied. A new dict on every call: callers may
    change theirs."""
    return {
        "recipe": "inconsistent",
        "teacher": "hrnet18",
        "no_fusion": False,
        "num_depth_bins": 16,
        "height": 64,
        "width": 96,
        "min_depth": 0.1,
        "max_depth": 100.0,
        "scales": [0, 1, 2, 3],
        "matching": "mfdgeo",
        "cost_volume_grad": True,
        **changes,
    }


def run_benchmark(name, *args):
    """Runs ``python -m benchmarks.<name>`` with `args` from the repository
    root; returns its standard output."""
    cmd = [sys.executable, "-m", f"benchmarks.{name}", *args]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    return result.stdout


# --- tiny training runs ---------------------------------------------------------------

# The trainer tests' data: the sparse layout (few moving pixels, so that a few
# steps of every recipe visibly lower the loss); 6 training lines, 3 batches
# of 2 per epoch at TINY_RUN's batch size.
SPARSE_DATA = {"sequences": 3, "frames": 8, "width": 128, "height": 64, "layout": "sparse"}
TINY_RUN = [
    "--dataset", "synthetic", "--split", "synthetic", "--height", "64", "--width", "96",
    "--batch_size", "2", "--num_workers", "0", "--num_depth_bins", "16", "--threads", "1",
    "--log_frequency", "1", "--num_val_images", "2",
]  # fmt: skip


def tiny_run(data, log_dir, name, *extra) -> list[str]:
    """The command line of a tiny run of ``python -m mfdgeo.cli.train``."""
    return [
        *TINY_RUN,
        *("--data_path", str(data), "--log_dir", str(log_dir), "--model_name", name),
        *extra,
    ]


def losses(run) -> list[float]:
    """The logged training losses of a run folder, step by step."""
    from mfdgeo.engine.run_log import read_metrics

    return [line["loss"] for line in read_metrics(Path(run) / "metrics.jsonl") if "loss" in line]


def mean(values):
    return sum(values) / len(values)


def error_lines(capsys) -> list[str]:
    """What a run wrote to standard error, without its progress bars."""
    return [
        line
        for line in capsys.readouterr().err.splitlines()
        if line.strip() and not line.startswith(("epoch ", "checking images"))
    ]
