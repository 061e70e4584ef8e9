"""Image transforms in torch: antialiased resizing, flips with consistent
intrinsics, and colour jitter with one parameter draw per sample."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def resize(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """[C, H, W] float image -> [C, height, width], bilinear with antialiasing."""
    if image.shape[-2:] == (height, width):
        return image
    return F.interpolate(
        image[None], size=(height, width), mode="bilinear", antialias=True, align_corners=False
    )[0]


def flip_intrinsics(K: torch.Tensor, width: int) -> torch.Tensor:
    """K of the horizontally flipped image: pixel u becomes W - 1 - u, so the
    principal point does too (and fx changes sign, folded back by the flip of
    the x axis: fx stays). [.., 3, 3] or [.., 4, 4]."""
    K = K.clone()
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    r, g, b = rgb.unbind(-3)
    maxc, _ = rgb.max(dim=-3)
    minc, _ = rgb.min(dim=-3)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    h = torch.where(
        maxc == r,
        ((g - b) / safe) % 6,
        torch.where(maxc == g, (b - r) / safe + 2, (r - g) / safe + 4),
    )
    h = torch.where(delta > 0, h / 6, torch.zeros_like(h))
    s = torch.where(
        maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc)
    )
    return torch.stack([h, s, maxc], dim=-3)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    h, s, v = hsv.unbind(-3)
    k = lambda n: (n + h * 6) % 6  # noqa: E731
    f = lambda n: v - v * s * torch.clamp(torch.minimum(k(n), 4 - k(n)), 0, 1)  # noqa: E731
    return torch.stack([f(5), f(3), f(1)], dim=-3)


def jitter_parameters(generator: torch.Generator) -> torch.Tensor:
    """One draw of (brightness, contrast, saturation, hue): factors in
    [0.8, 1.2] and a hue shift in [-0.1, 0.1] (Monodepth2's ranges)."""
    u = torch.rand(4, generator=generator, dtype=torch.float64)
    return torch.stack([0.8 + 0.4 * u[0], 0.8 + 0.4 * u[1], 0.8 + 0.4 * u[2], -0.1 + 0.2 * u[3]])


def color_jitter(image: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
    """Applies brightness, contrast, saturation and hue, in that order, to a
    [3, H, W] image in [0, 1] (the result is clamped to [0, 1])."""
    brightness, contrast, saturation, hue = (float(p) for p in params)
    image = (image * brightness).clamp(0, 1)
    gray = 0.299 * image[0] + 0.587 * image[1] + 0.114 * image[2]
    image = ((image - gray.mean()) * contrast + gray.mean()).clamp(0, 1)
    gray = 0.299 * image[0] + 0.587 * image[1] + 0.114 * image[2]
    image = ((image - gray) * saturation + gray).clamp(0, 1)
    hsv = rgb_to_hsv(image)
    hsv = torch.stack([(hsv[0] + hue) % 1.0, hsv[1], hsv[2]])
    return hsv_to_rgb(hsv).clamp(0, 1)
