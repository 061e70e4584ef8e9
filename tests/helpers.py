"""Test helpers shared by the test modules (imported as ``helpers``; pytest
advises against importing conftest): geometry builders, the ``requires_cpp``
marker and the backend parameter list."""

import math

import pytest
import torch

# Skipped (with its reason shown) where the C++ extension is not available;
# conftest.py checks it once, so that collection does not load the extension.
requires_cpp = pytest.mark.requires_cpp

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
