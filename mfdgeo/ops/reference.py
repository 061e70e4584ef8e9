"""Pure-torch references of every op: written for clarity, differentiable by
autograd, same signatures and semantics as the C++ kernels (csrc/<op>.h).
They also serve every device and dtype the kernels do not."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from . import _cost_volume
from ._geometry import inverse_intrinsics


def pixel_grid(H: int, W: int, dtype, device) -> torch.Tensor:
    """[3, H*W] homogeneous pixel coordinates [u, v, 1], row-major."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device),
        torch.arange(W, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)]).reshape(3, H * W)


def to_grid_sample_coords(x: torch.Tensor, y: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Pixel coordinates -> grid_sample's [-1, 1] (align_corners=True), last dim (x, y)."""
    return torch.stack([2 * x / max(W - 1, 1) - 1, 2 * y / max(H - 1, 1) - 1], dim=-1)


def cost_volume(target, sources, K, T, depth_bins, *, K_source=None, border=2):
    """Reference of :func:`mfdgeo.ops.cost_volume` (same arguments and results)."""
    target, sources, K, K_source, T, depth_bins, border = _cost_volume.normalize_args(
        target, sources, K, T, depth_bins, K_source, border
    )
    B, S, C, H, W = sources.shape
    D = depth_bins.shape[1]
    # Half-precision features are matched in float32: coordinates of a few
    # hundred pixels need more than 8 or 11 bits of mantissa.
    out_dtype, device = target.dtype, target.device
    dtype = torch.promote_types(out_dtype, torch.float32)
    target, sources = target.to(dtype), sources.to(dtype)
    K, K_source, T, depth_bins = (x.detach().to(dtype) for x in (K, K_source, T, depth_bins))

    pixels = pixel_grid(H, W, dtype, device)
    u, v = pixels[0], pixels[1]
    target_inside = (u >= border) & (u <= W - 1 - border) & (v >= border) & (v <= H - 1 - border)
    rays = inverse_intrinsics("cost_volume", K) @ pixels  # [B, 3, HW]
    points = depth_bins[:, :, None, None] * rays[:, None]  # [B, D, 3, HW] in the target camera

    cost_sum = target.new_zeros(B, D, H, W)
    count = torch.zeros(B, D, H, W, dtype=torch.int32, device=device)
    for s in range(S):
        rotation, translation = T[:, s, :3, :3], T[:, s, :3, 3]
        camera = rotation[:, None] @ points + translation[:, None, :, None]  # source camera
        image = K_source[:, s, None] @ camera
        x = image[:, :, 0] / (image[:, :, 2] + 1e-7)
        y = image[:, :, 1] / (image[:, :, 2] + 1e-7)
        valid = (
            (camera[:, :, 2] > 0)
            & (x >= border)
            & (x <= W - 1 - border)
            & (y >= border)
            & (y <= H - 1 - border)
            & target_inside
        )
        # Invalid points (behind the camera: inf or NaN coordinates) are moved
        # off the image so that sampling them reads zeros and passes no NaN.
        x = torch.where(valid, x, torch.full_like(x, -2.0))
        y = torch.where(valid, y, torch.full_like(y, -2.0))
        grid = to_grid_sample_coords(x, y, H, W).reshape(B, D * H, W, 2)
        warped = F.grid_sample(
            sources[:, s], grid, mode="bilinear", padding_mode="zeros", align_corners=True
        ).reshape(B, C, D, H, W)
        error = (target[:, :, None] - warped).abs().mean(dim=1)  # [B, D, H, W]
        valid = valid.reshape(B, D, H, W)
        cost_sum = cost_sum + torch.where(valid, error, torch.zeros_like(error))
        count = count + valid.to(torch.int32)
    return (cost_sum / count.clamp(min=1).to(dtype)).to(out_dtype), count
