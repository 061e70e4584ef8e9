"""The ops demo (``python -m mfdgeo.cli.demo``): the cost volume and the warp of
a textured street scene, rendered analytically, against their references."""

from __future__ import annotations

import time

import torch

import mfdgeo.ops as ops
from mfdgeo.data.scenes import CAMERA_HEIGHT, texture
from mfdgeo.geometry import camera_rays


def render(K: torch.Tensor, center_z: float, H: int, W: int):
    """Image [3, H, W] and depth [H, W] seen from a camera at (0, 0, center_z)
    looking along +z (x right, y down), by intersecting each pixel's ray with
    the road (y = +1.65), two facades (x = -6, x = +7) and a far wall (z = 40)."""
    rays = camera_rays(torch.linalg.inv(K), H, W)
    rx, ry, rz = rays  # rz == 1: the ray parameter is the depth
    inf = torch.full_like(rx, float("inf"))
    t_road = torch.where(ry > 1e-9, CAMERA_HEIGHT / ry.clamp(min=1e-9), inf)
    t_left = torch.where(rx < -1e-9, -6.0 / rx.clamp(max=-1e-9), inf)
    t_right = torch.where(rx > 1e-9, 7.0 / rx.clamp(min=1e-9), inf)
    t_wall = (40.0 - center_z) / rz
    hits = torch.stack([t_road, t_left, t_right, t_wall])
    depth, surface = hits.min(dim=0)
    x, y, z = rx * depth, ry * depth, center_z + rz * depth  # world coordinates
    coords = [(x, z), (z, y), (z, y), (x, y)]  # each surface's own 2-D coordinates
    image = torch.zeros(3, H * W, dtype=torch.float64)
    for index, (a, b) in enumerate(coords):
        mask = surface == index
        image[:, mask] = texture(a[mask], b[mask], seed=index).T
    return image.reshape(3, H, W).float(), depth.reshape(H, W).float()


def ops_demo(H: int = 96, W: int = 320, D: int = 96, log=print) -> dict:
    """The ops demo (``python -m mfdgeo.cli.demo``): a cost volume of two
    frames of :func:`render`'s scene over ``D`` bins, both backends timed on
    the same call, its lowest-cost depth against the true depth, and the
    photometric error of a warp with the true depth and with twice it;
    ``log`` gets the lines of the report. Returns the figures."""
    K = torch.tensor(
        [[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], dtype=torch.float64
    )

    log(ops.backend_info())
    start = time.perf_counter()
    target, depth = render(K, center_z=0.0, H=H, W=W)
    source, _ = render(K, center_z=-1.0, H=H, W=W)
    log(f"rendered 2 frames of {W}x{H} in {time.perf_counter() - start:.2f} s")

    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = 1.0  # target -> previous camera: the previous camera is 1 m behind
    bins = torch.linspace(2.0, 40.0, D)
    results = {}
    for backend in ("cpp", "reference") if ops.backend_info().backend == "cpp" else ("reference",):
        inputs = (target[None], source[None], K.float(), T, bins)
        ops.cost_volume(*inputs, backend=backend)  # warm-up: thread pool, allocator
        start = time.perf_counter()
        cost, count = ops.cost_volume(*inputs, backend=backend)
        results[backend] = (time.perf_counter() - start, cost, count)
    elapsed, cost, count = results["cpp" if "cpp" in results else "reference"]
    _, confidence, estimate = ops.postprocess_cost_volume(cost, count, bins)

    # Pixels far from the epipole (the image centre) have parallax to measure.
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    parallax = ((u - W / 2) ** 2 + (v - H / 2) ** 2).sqrt() > 0.15 * W
    scored = confidence[0, 0] & parallax
    rel = ((estimate[0, 0] - depth).abs() / depth)[scored]
    log(
        f"cost volume: D={D} bins in [{bins[0]:.0f}, {bins[-1]:.0f}] m, "
        f"{int(confidence.sum())} confident pixels"
    )
    log(
        f"lowest-cost depth on {int(scored.sum())} confident pixels with parallax: "
        f"median |error|/depth = {rel.median():.3f}, within 10%: {(rel < 0.1).float().mean():.1%}"
    )
    for backend, (seconds, c, _) in results.items():
        same = "" if backend == "cpp" else f", max |cost - cpp| = {(c - cost).abs().max():.2e}"
        log(f"{backend:>9}: forward {seconds * 1e3:8.1f} ms{same}")
    if len(results) == 2:
        log(f"speed-up on this call: {results['reference'][0] / results['cpp'][0]:.1f}x")

    # The photometric half: warp the previous frame into the target with the
    # rendered depth, and with a depth twice too far, and score both.
    errors = {}
    for name, scale in (("true depth", 1.0), ("depth x 2", 2.0)):
        warped, valid = ops.backproject_warp(source[None], scale * depth[None, None], K.float(), T)
        error = ops.photometric_error(target[None], warped)
        errors[name] = float(error[valid].mean())
    log(
        "photometric error of the warped previous frame: "
        + ", ".join(f"{name} {value:.4f}" for name, value in errors.items())
    )
    return {
        "photometric_error_true_depth": errors["true depth"],
        "photometric_error_wrong_depth": errors["depth x 2"],
        "median_rel_error": float(rel.median()),
        "within_10_percent": float((rel < 0.1).float().mean()),
        "scored_pixels": int(scored.sum()),
        "max_backend_difference": max(
            float((c - cost).abs().max()) for _, c, _ in results.values()
        ),
    }
