"""The demo's synthetic scene: the cost volume's lowest-cost depth recovers
the depth that the ray caster rendered, which checks the pose, intrinsics and
projection conventions end to end against an independent renderer."""

import torch

from mfdgeo.cli import demo
from mfdgeo.tasks import ops_demo


def test_demo_recovers_rendered_depth():
    result = demo.main([])  # 320 x 96, 96 bins: median error 0.029 when measured
    assert result["scored_pixels"] > 15000
    assert result["median_rel_error"] < 0.05
    assert result["within_10_percent"] > 0.65
    assert result["max_backend_difference"] < 1e-4
    # Warping with the rendered depth reconstructs the target far better.
    assert result["photometric_error_true_depth"] < 0.5 * result["photometric_error_wrong_depth"]


def test_renderer_depth_is_the_ray_parameter():
    # Straight down the optical axis of a camera at z = 0 the wall is 40 m away.
    K = torch.tensor([[50.0, 0, 32], [0, 50, 0], [0, 0, 1]], dtype=torch.float64)
    _, depth = ops_demo.render(K, center_z=0.0, H=1, W=65)
    assert abs(depth[0, 32].item() - 40.0) < 1e-4
    _, depth = ops_demo.render(K, center_z=-1.0, H=1, W=65)
    assert abs(depth[0, 32].item() - 41.0) < 1e-4
