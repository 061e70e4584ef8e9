"""Refine a relative camera pose by gradient descent through the cost volume.

``mfdgeo.ops.cost_volume`` is differentiable with respect to the pose ``T``
(and the intrinsics and the depth bins) when they require a gradient. This
example uses that to recover the pose of a real stereo pair, Middlebury 2014's
motorcycle (``skimage.data.stereo_motorcycle``), from a perturbed start.

- The objective is the matching cost at the depth each target pixel is known
  to have (from the ground-truth disparity): the cost volume is built over
  depth bins evenly spaced in inverse depth, and each pixel's cost is read at
  its own depth by linear interpolation between the two bins around it,
  ``loss = mean over pixels of sum_d weight[d] * cost[d]``, the L1 error of
  the target against the source warped with the known depth. (With the depth
  left free, e.g. a soft minimum over the bins, a stereo pair's translation and
  yaw are absorbed by the depth along its horizontal epipolar lines; with the
  depth known they are observable.)
- The pose is ``[exp(omega) R_0 | t]``, a rotation vector composed with the
  starting rotation and a translation, with the rotation taken about the
  scene's centre rather than the camera (:class:`PoseAroundScene`), which
  keeps rotation and translation from trading off against each other.
- Adam minimises the loss coarse to fine over an image pyramid (area
  downscaling by 8, 4, 2: the coarse levels widen the basin of convergence),
  with a smaller learning rate, decayed to 0 (cosine), at each finer level.

Run ``python examples/refine_pose.py [--seeds 0 1 2]``: it perturbs the true
left-to-right pose by 2 degrees of rotation about a random axis and 5 % of the
baseline in a random direction, refines it, and prints the errors after each
level: about 0.02 degrees and 0.6 % at the end, in 5-10 s on one core. (At
half scale the objective's own minimum lies about that far from the true
pose: started there, the refinement drifts to 0.02 degrees and 0.6 %.)
"""

from __future__ import annotations

import argparse
import math
import time

import torch
import torch.nn.functional as F

import mfdgeo.ops as ops
from mfdgeo.geometry import camera_rays, depth_bins

# Calibration of skimage's stereo_motorcycle (Middlebury 2014 downscaled by 4,
# as its docstring gives it): focal length and principal point in pixels, the
# right camera's principal point offset (doffs) and the baseline in metres.
FOCAL, CX, CY, DOFFS, BASELINE = 994.978, 311.193, 254.877, 31.086, 0.193001


def load_motorcycle(dtype=torch.float32):
    """The motorcycle pair as tensors.

    Returns ``(target, source, K, K_source, depth, T_true)``: the left and
    right images [1, 3, H, W] in [0, 1], their [3, 3] intrinsics, the left
    image's depth [1, 1, H, W] in metres (0 where the disparity is unknown)
    and the true left-to-right transform [4, 4]: identity rotation,
    ``t = [-baseline, 0, 0]`` (the right camera sits at ``+baseline`` along x).
    """
    from skimage.data import stereo_motorcycle

    left, right, disp = stereo_motorcycle()

    def image(a):
        return torch.from_numpy(a).permute(2, 0, 1)[None].to(dtype) / 255

    disp = torch.from_numpy(disp)[None, None].to(torch.float64)
    known = torch.isfinite(disp) & (disp + DOFFS > 0)
    depth = torch.where(known, BASELINE * FOCAL / (disp.nan_to_num(0, 0, 0) + DOFFS), 0)
    K = torch.tensor([[FOCAL, 0, CX], [0, FOCAL, CY], [0, 0, 1]], dtype=dtype)
    K_source = K.clone()
    K_source[0, 2] += DOFFS
    T_true = torch.eye(4, dtype=dtype)
    T_true[0, 3] = -BASELINE
    return image(left), image(right), K, K_source, depth.to(dtype), T_true


def downscale(image, K, factor: int):
    """Area-downscales [B, C, H, W] by an integer ``factor``, with the
    intrinsics that go with it (pixel centres at integer coordinates)."""
    if factor == 1:
        return image, K
    K = K.clone()
    K[:2, :2] /= factor
    K[:2, 2] = (K[:2, 2] + 0.5) / factor - 0.5
    return F.avg_pool2d(image, factor), K


def downscale_depth(depth, factor: int):
    """Downscales a depth map (0 = unknown) by averaging inverse depth, in
    which a match moves linearly; a coarse pixel is known only where all of
    its fine pixels are."""
    known = (depth > 0).to(depth.dtype)
    inverse = torch.where(depth > 0, 1 / depth.clamp_min(1e-12), 0)
    if factor > 1:
        known, inverse = F.avg_pool2d(known, factor), F.avg_pool2d(inverse, factor)
    return torch.where(known == 1, 1 / inverse.clamp_min(1e-12), 0)


def bin_weights(depth, bins):
    """[1, D, H, W] weights that read a [1, D, H, W] cost volume at each
    pixel's depth ([1, 1, H, W]): linear interpolation in inverse depth
    between the two bins around it (``bins`` [D] ascending, D >= 2). All zero
    where the depth is unknown (0) or outside the bins."""
    inverse_bins = 1 / bins.flip(0)  # ascending
    inverse = torch.where(depth > 0, 1 / depth.clamp_min(1e-12), -1).contiguous()
    upper = torch.searchsorted(inverse_bins, inverse).clamp(1, len(bins) - 1)
    below, above = inverse_bins[upper - 1], inverse_bins[upper]
    frac = (inverse - below) / (above - below)
    inside = (depth > 0) & (frac >= 0) & (frac <= 1)
    weights = torch.zeros(1, len(bins), *depth.shape[-2:], dtype=depth.dtype)
    weights.scatter_(1, upper - 1, torch.where(inside, 1 - frac, 0))
    weights.scatter_add_(1, upper, torch.where(inside, frac, 0))
    return weights.flip(1)  # back to the order of ``bins``


def matching_loss(target, source, K, K_source, T, bins, weights):
    """The cost at each pixel's own depth, averaged over the pixels with a
    valid match at both of their bins: a scalar, differentiable in ``T``
    ([4, 4]) through the cost volume."""
    cost, count = ops.cost_volume(
        target, source, K, T[None, None], bins, K_source=K_source, border=2, backend="cpp"
    )
    used = ((weights > 0) <= (count > 0)).all(1) & (weights.sum(1) > 0)
    return (weights * cost).sum(1)[used].mean()


def rotation(omega):
    """``exp([omega]_x)``: the rotation of a rotation vector ``omega`` [3], by
    the matrix exponential, whose gradient is right at ``omega = 0`` too
    (Rodrigues' formula written with ``omega / |omega|`` has none there)."""
    x, y, z = omega.unbind()
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero]).reshape(3, 3)
    return torch.linalg.matrix_exp(skew)


class PoseAroundScene(torch.nn.Module):
    """A pose near ``T_init`` [4, 4], parametrised for gradient descent.

    ``X' = exp(omega) R_0 (X - c) + R_0 c + t_0 + scale * tau``, so that
    ``omega = tau = 0`` is ``T_init = [R_0 | t_0]``. The rotation vector
    ``omega`` turns the view about the scene's centre ``c`` rather than about
    the camera: a rotation about the camera moves the whole image, as a
    translation does, and the two would form long narrow valleys of the loss
    (yaw with sideways translation, pitch with vertical translation). ``tau``
    is the translation's change in units of ``scale = |c|``, so that both
    parameters move the image by about ``focal * parameter`` pixels and one
    learning rate suits both.
    """

    def __init__(self, T_init, centre):
        super().__init__()
        self.register_buffer("R_0", T_init[:3, :3].detach().clone())
        self.register_buffer("t_0", T_init[:3, 3].detach().clone())
        self.register_buffer("centre", centre.detach().to(T_init.dtype).clone())
        self.scale = centre.norm().item()
        self.omega = torch.nn.Parameter(torch.zeros(3, dtype=T_init.dtype))
        self.tau = torch.nn.Parameter(torch.zeros(3, dtype=T_init.dtype))

    def forward(self):
        """The [4, 4] target-to-source transform."""
        R = rotation(self.omega) @ self.R_0
        t = self.R_0 @ self.centre - R @ self.centre + self.t_0 + self.scale * self.tau
        top = torch.cat([R, t[:, None]], dim=1)
        return torch.cat([top, torch.eye(4, dtype=top.dtype)[3:]])


def scene_centre(depth, K):
    """[3]: the mean of the target's 3D points ``depth * K^-1 [u, v, 1]``
    where the depth is known."""
    H, W = depth.shape[-2:]
    rays = camera_rays(torch.linalg.inv(K.double())[None], H, W)[0]  # [3, H*W]
    d = depth.double().reshape(-1)
    return (rays[:, d > 0] * d[d > 0]).mean(1)


def refine_pose(
    target,
    source,
    K,
    K_source,
    depth,
    T_init,
    *,
    levels=(8, 4, 2),
    steps=(60, 40, 40),
    lrs=(3e-3, 1e-3, 3e-4),
    bin_spacing=0.5,
    progress=None,
):
    """Refines the target-to-source pose ``T_init`` by Adam on
    :func:`matching_loss`, coarse to fine.

    Args:
        target, source: [1, C, H, W] images (or features) of the two views.
        K, K_source: their [3, 3] intrinsics.
        depth: [1, 1, H, W] depth of the target's pixels, 0 where unknown.
        T_init: [4, 4] starting target-to-source pose.
        levels: downscaling factors, coarse to fine; ``steps`` Adam steps at
            each, with learning rates ``lrs`` (radians for the rotation, the
            scene's distance for the translation) decayed to 0 (cosine).
        bin_spacing: the depth bins are evenly spaced in inverse depth, about
            this many pixels of image motion apart.
        progress: called as ``progress(level, loss, T)`` at the end of each
            level, with the last step's loss and the pose it reached.

    Returns:
        ``(T, history)``: the refined [4, 4] pose and the ``(level, step,
        loss)`` of every step.
    """
    T = PoseAroundScene(T_init.to(target.dtype), scene_centre(depth, K))
    known = depth[depth > 0]
    near, far = known.min().item() / 1.05, known.max().item() * 1.05
    history = []
    for factor, n_steps, lr in zip(levels, steps, lrs, strict=True):
        level_target, level_K = downscale(target, K, factor)
        level_source, level_K_source = downscale(source, K_source, factor)
        # A match moves by about focal * |t| / depth pixels.
        motion = level_K[0, 0].item() * T_init[:3, 3].norm().item() * (1 / near - 1 / far)
        n_bins = max(2, math.ceil(motion / bin_spacing) + 1)
        bins = depth_bins(near, far, n_bins, "inverse", like=level_target)
        weights = bin_weights(downscale_depth(depth, factor), bins)
        optimiser = torch.optim.Adam(T.parameters(), lr=lr)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, n_steps)
        for step in range(n_steps):
            optimiser.zero_grad()
            loss = matching_loss(
                level_target, level_source, level_K, level_K_source, T(), bins, weights
            )
            loss.backward()
            optimiser.step()
            schedule.step()
            history.append((factor, step, loss.item()))
        if progress is not None:
            progress(factor, history[-1][2], T().detach())
    return T().detach(), history


def perturb_pose(T, angle_deg: float, translation_fraction: float, seed: int):
    """``T`` [4, 4] with its rotation turned by exactly ``angle_deg`` about a
    random axis and ``translation_fraction * |t|`` added to its translation
    in a random 3D direction (both drawn from ``seed``)."""
    g = torch.Generator().manual_seed(seed)
    axis, direction = torch.randn(2, 3, generator=g, dtype=torch.float64)
    turn = rotation(axis / axis.norm() * math.radians(angle_deg))
    out = T.double().clone()
    out[:3, :3] = turn @ out[:3, :3]
    out[:3, 3] += translation_fraction * out[:3, 3].norm() * direction / direction.norm()
    return out.to(T.dtype)


def pose_errors(T, T_true):
    """``(rotation error in degrees, ||t - t_true|| / ||t_true||)``."""
    R = T[:3, :3].double() @ T_true[:3, :3].double().T
    cos = ((R.trace() - 1) / 2).clamp(-1, 1)
    t, t_true = T[:3, 3].double(), T_true[:3, 3].double()
    return math.degrees(math.acos(cos.item())), ((t - t_true).norm() / t_true.norm()).item()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--angle", type=float, default=2.0, help="rotation error, degrees")
    parser.add_argument("--translation", type=float, default=0.05, help="fraction of |t|")
    args = parser.parse_args(argv)
    target, source, K, K_source, depth, T_true = load_motorcycle()
    for seed in args.seeds:
        T_init = perturb_pose(T_true, args.angle, args.translation, seed)
        rotation_error, translation_error = pose_errors(T_init, T_true)
        print(
            f"seed {seed}: start  rotation {rotation_error:.3f} deg, "
            f"translation {100 * translation_error:.2f} %"
        )
        start = time.perf_counter()

        def progress(level, loss, T, start=start):
            rotation_error, translation_error = pose_errors(T, T_true)
            print(
                f"  1/{level} scale: rotation {rotation_error:.3f} deg, translation "
                f"{100 * translation_error:.2f} %, loss {loss:.5f}, "
                f"{time.perf_counter() - start:.1f} s"
            )

        refine_pose(target, source, K, K_source, depth, T_init, progress=progress)


if __name__ == "__main__":
    main()
