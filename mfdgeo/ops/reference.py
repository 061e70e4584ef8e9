"""Pure-torch references of every op: written for clarity, differentiable by
autograd, same signatures and semantics as the C++ kernels (csrc/<op>.h).
They also serve every device and dtype the kernels do not.

Each public function checks its arguments (mfdgeo.ops._checks) and calls its
``*_validated`` twin, which the op modules call directly when they fall back
to the reference, so that arguments are checked once. This module depends on
leaves only: the checks, the projection helpers and mfdgeo.geometry.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import camera_rays, to_grid_sample_coords
from . import _checks
from ._projection import inverse_intrinsics


def cost_volume(target, sources, K, T, depth_bins, *, K_source=None, border=2, rules="mfdgeo"):
    """Reference of :func:`mfdgeo.ops.cost_volume` (same arguments and results)."""
    return cost_volume_validated(
        *_checks.cost_volume_args(target, sources, K, T, depth_bins, K_source, border, rules)
    )


def cost_volume_validated(target, sources, K, K_source, T, depth_bins, border, rules):
    """:func:`cost_volume` on the full-form arguments of ``_checks.cost_volume_args``."""
    manydepth = rules == "manydepth"
    B, S, C, H, W = sources.shape
    D = depth_bins.shape[1]
    if H == 0 or W == 0:  # no pixel: an empty volume, as the kernel returns
        empty = target.new_zeros(B, D, H, W) + 0 * (target.sum() + sources.sum())
        return empty, torch.zeros(B, D, H, W, dtype=torch.int32, device=target.device)
    # Half-precision features are matched in float32: coordinates of a few
    # hundred pixels need more than 8 or 11 bits of mantissa.
    out_dtype, device = target.dtype, target.device
    dtype = torch.promote_types(out_dtype, torch.float32)
    target, sources = target.to(dtype), sources.to(dtype)
    # Differentiable in the geometry too (K, T, the bins): autograd tracks them
    # only when one of them requires a gradient.
    K, K_source, T, depth_bins = (x.to(dtype) for x in (K, K_source, T, depth_bins))

    rays = camera_rays(inverse_intrinsics("cost_volume", K), H, W)  # [B, 3, HW]
    u = torch.arange(W, device=device).repeat(H)
    v = torch.arange(H, device=device).repeat_interleave(W)
    target_inside = (u >= border) & (u <= W - 1 - border) & (v >= border) & (v <= H - 1 - border)
    # ManyDepth's window reaches one pixel further and has no behind-camera test.
    x_hi = min(W - border, W - 1) if manydepth else W - 1 - border
    y_hi = min(H - border, H - 1) if manydepth else H - 1 - border
    points = depth_bins[:, :, None, None] * rays[:, None]  # [B, D, 3, HW] in the target camera

    cost_sum = target.new_zeros(B, D, H, W)
    count = torch.zeros(B, D, H, W, dtype=torch.int32, device=device)
    for s in range(S):
        rotation, translation = T[:, s, :3, :3], T[:, s, :3, 3]
        camera = rotation[:, None] @ points + translation[:, None, :, None]  # source camera
        image = K_source[:, s, None] @ camera
        x = image[:, :, 0] / (image[:, :, 2] + 1e-7)
        y = image[:, :, 1] / (image[:, :, 2] + 1e-7)
        in_front = camera[:, :, 2] > 0
        if manydepth:  # every point counts; a view with an all-zero T is skipped
            in_front = (T[:, s] != 0).flatten(1).any(dim=1)[:, None, None]
        valid = in_front & (x >= border) & (x <= x_hi) & (y >= border) & (y <= y_hi) & target_inside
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
        if manydepth:  # a view counts only where its error is non-zero
            valid = valid & (error > 0)
        cost_sum = cost_sum + torch.where(valid, error, torch.zeros_like(error))
        count = count + valid.to(torch.int32)
    divisor = count.to(dtype) + 1e-7 if manydepth else count.clamp(min=1).to(dtype)
    return (cost_sum / divisor).to(out_dtype), count


def _clamp_like_grid_sample(x: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """Clamp into [low, high]; like grid_sample, the bounds themselves count as
    clamped and get no gradient."""
    inside = (x > low) & (x < high)
    return torch.where(inside, x, x.detach().clamp(low, high))


def bilinear_sample(image: torch.Tensor, x: torch.Tensor, y: torch.Tensor, padding: str):
    """Samples image [B, C, H, W] at pixel coordinates x, y [B, N] -> [B, C, N].

    ``padding="zeros"``: taps outside the image read 0; ``"border"``: x, y are
    clamped into the image first (grid_sample's rules, align_corners=True).
    NaN coordinates read 0.
    """
    B, C, H, W = image.shape
    undefined = torch.isnan(x) | torch.isnan(y)
    x = torch.where(undefined, torch.full_like(x, -2.0), x)
    y = torch.where(undefined, torch.full_like(y, -2.0), y)
    if padding == "border":
        x = _clamp_like_grid_sample(x, 0.0, W - 1.0)
        y = _clamp_like_grid_sample(y, 0.0, H - 1.0)
    else:  # far-off points read 0 anyway; bounding them keeps the index conversion exact
        x = _clamp_like_grid_sample(x, -2.0, W + 1.0)
        y = _clamp_like_grid_sample(y, -2.0, H + 1.0)
    x0, y0 = x.detach().floor(), y.detach().floor()
    wx1, wy1 = x - x0, y - y0
    flat = image.reshape(B, C, H * W)
    out = 0
    for dx, wx in ((0, 1 - wx1), (1, wx1)):
        for dy, wy in ((0, 1 - wy1), (1, wy1)):
            xi, yi = (x0 + dx).long(), (y0 + dy).long()
            inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            index = (yi * W + xi).clamp(0, H * W - 1)
            tap = torch.gather(flat, 2, index[:, None].expand(B, C, -1))
            out = (
                out + torch.where(inside[:, None], tap, torch.zeros_like(tap)) * (wx * wy)[:, None]
            )
    return torch.where(undefined[:, None], torch.zeros_like(out), out)


def backproject_warp(source, depth, K, T, *, K_source=None, padding="border"):
    """Reference of :func:`mfdgeo.ops.backproject_warp` (same arguments and results)."""
    return backproject_warp_validated(
        *_checks.backproject_warp_args(source, depth, K, T, K_source, padding)
    )


def backproject_warp_validated(source, depth, K, K_source, T, padding):
    """:func:`backproject_warp` on the full-form arguments of
    ``_checks.backproject_warp_args``."""
    B, C, H, W = source.shape
    out_dtype = source.dtype
    dtype = torch.promote_types(out_dtype, torch.float32)
    source, depth = source.to(dtype), depth.to(dtype)
    K, K_source, T = K.to(dtype), K_source.to(dtype), T.to(dtype)

    depth = depth.reshape(B, 1, H * W)
    # A pixel of non-finite depth has no position (it reads nothing and is
    # invalid); projecting a stand-in depth keeps 0 * inf out of the gradients.
    finite = torch.isfinite(depth[:, 0])
    depth = torch.where(finite[:, None], depth, torch.ones_like(depth))
    rays = camera_rays(inverse_intrinsics("backproject_warp", K), H, W)  # [B, 3, HW]
    camera = T[:, :3, :3] @ (depth * rays) + T[:, :3, 3:]  # source camera
    image = K_source @ camera
    nan = torch.full_like(image[:, 0], float("nan"))
    x = torch.where(finite, image[:, 0] / (image[:, 2] + 1e-7), nan)
    y = torch.where(finite, image[:, 1] / (image[:, 2] + 1e-7), nan)
    valid = (camera[:, 2] > 0) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    warped = bilinear_sample(source, x, y, padding).reshape(B, C, H, W)
    return warped.to(out_dtype), valid.reshape(B, 1, H, W)


SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def ssim(x, y):
    """Reference of :func:`mfdgeo.ops.ssim`: Monodepth2's SSIM module."""
    return ssim_validated(*_checks.image_pair("ssim", "x", x, "y", y))


def ssim_validated(x, y):
    """:func:`ssim` on images checked by ``_checks.image_pair``."""
    if x.numel() == 0:  # no plane to pad (C = 0 or B = 0): an empty map, as the kernel
        return 0 * (x + y)
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x**2, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y**2, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(target, reconstructed, alpha=0.85):
    """Reference of :func:`mfdgeo.ops.photometric_error`: the composition of
    SSIM, L1 and the channel mean, as Monodepth2's compute_reprojection_loss."""
    return photometric_error_validated(
        *_checks.photometric_error_args(target, reconstructed, alpha)
    )


def photometric_error_validated(target, reconstructed, alpha):
    """:func:`photometric_error` on the arguments of ``_checks.photometric_error_args``."""
    l1 = (target - reconstructed).abs().mean(1, keepdim=True)
    ssim_map = ssim_validated(reconstructed, target)
    return alpha * ssim_map.mean(1, keepdim=True) + (1 - alpha) * l1
