"""Pixel grids and camera rays, pose parametrisation, intrinsics per pyramid
level, depth bins and ManyDepth's adaptive depth range. Pure torch: importing
it never loads the C++ extension.

Conventions are Monodepth2's: poses are 4x4 matrices mapping points of one
camera frame to another, a pose network outputs an axis-angle rotation and a
translation per frame pair, and disparities come out of a sigmoid.
"""

from __future__ import annotations

import torch


def pixel_grid(H: int, W: int, dtype, device) -> torch.Tensor:
    """[3, H*W] homogeneous pixel coordinates [u, v, 1], row-major: u is the
    column, v the row, pixel centres at integers (align_corners=True)."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device),
        torch.arange(W, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)]).reshape(3, H * W)


def camera_rays(K_inv: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``K^-1 [u, v, 1]`` of every pixel: [B, 3, 3] inverse intrinsics ->
    [B, 3, H*W] rays, the camera-frame points at depth 1 (Monodepth2's
    BackprojectDepth without the depth)."""
    return K_inv @ pixel_grid(H, W, K_inv.dtype, K_inv.device)


def to_grid_sample_coords(x: torch.Tensor, y: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Pixel coordinates -> grid_sample's [-1, 1] (align_corners=True), last dim (x, y)."""
    return torch.stack([2 * x / max(W - 1, 1) - 1, 2 * y / max(H - 1, 1) - 1], dim=-1)


def rotation_from_axis_angle(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: [..., 3] axis-angle vectors -> [..., 3, 3] rotations.

    The angle is the vector's norm; as Monodepth2's ``rot_from_axisangle`` the
    axis is ``v / (|v| + 1e-7)``, so a zero vector gives the identity.
    """
    if axis_angle.shape[-1] != 3:
        raise ValueError(
            f"rotation_from_axis_angle: argument 'axis_angle' must have shape [..., 3], "
            f"got {list(axis_angle.shape)}"
        )
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / (angle + 1e-7)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1)
    skew = skew.reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    sin, cos = angle.sin()[..., None], angle.cos()[..., None]
    return eye + sin * skew + (1 - cos) * (skew @ skew)


def pose_vector_to_matrix(
    axis_angle: torch.Tensor, translation: torch.Tensor, invert: bool = False
) -> torch.Tensor:
    """Monodepth2's ``transformation_from_parameters``: [..., 3] axis-angle and
    [..., 3] translation -> [..., 4, 4].

    ``M = [R | t]``; with ``invert=True`` the inverse transform
    ``[Rᵀ | -Rᵀ t]`` (Monodepth2 composes ``Rᵀ @ translation(-t)``, the same).
    Monodepth2 and ManyDepth call it with ``invert=True`` when the pose network
    saw the frames in temporal order but a transform from the later to the
    earlier frame is needed.
    """
    if translation.shape != axis_angle.shape:
        raise ValueError(
            "pose_vector_to_matrix: argument 'translation' must have the shape of 'axis_angle' "
            f"{list(axis_angle.shape)}, got {list(translation.shape)}"
        )
    R = rotation_from_axis_angle(axis_angle)
    t = translation[..., :, None]
    if invert:
        R = R.transpose(-1, -2)
        t = -R @ t
    top = torch.cat([R, t], dim=-1)
    bottom = torch.zeros(*top.shape[:-2], 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid [..., 4, 4] transforms, ``[Rᵀ | -Rᵀ t]``."""
    R = T[..., :3, :3].transpose(-1, -2)
    t = -R @ T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3:] = t
    out[..., 3, 3] = 1
    return out


def disp_to_depth(disp: torch.Tensor, min_depth: float = 0.1, max_depth: float = 100.0):
    """Monodepth2's mapping of a sigmoid output to depth.

    Returns ``(scaled_disp, depth)`` with ``scaled_disp`` in
    ``[1 / max_depth, 1 / min_depth]`` and ``depth = 1 / scaled_disp``.
    """
    min_disp, max_disp = 1 / max_depth, 1 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1 / scaled_disp


def scale_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float | None = None) -> torch.Tensor:
    """Intrinsics of an image resized by (scale_x, scale_y): rows 0 and 1 of
    the [..., 3, 3] or [..., 4, 4] matrix scaled (fx, cx and fy, cy)."""
    scale_y = scale_x if scale_y is None else scale_y
    K = K.clone()
    K[..., 0, :3] *= scale_x
    K[..., 1, :3] *= scale_y
    return K


def intrinsics_pyramid(K_normalized: torch.Tensor, width: int, height: int, num_scales: int = 4):
    """Monodepth2 / ManyDepth: from intrinsics normalised by the image size
    (fx / W, cx / W, fy / H, cy / H) to those of each pyramid level.

    Returns ``{scale: (K, inv_K)}`` for scales 0 .. num_scales-1, level ``s``
    being ``(width // 2**s) x (height // 2**s)``.
    """
    out = {}
    for scale in range(num_scales):
        K = scale_intrinsics(K_normalized, width // 2**scale, height // 2**scale)
        out[scale] = (K, torch.linalg.inv(K))
    return out


BINNINGS = ("linear", "inverse")


def depth_bins(min_depth, max_depth, num_bins: int = 96, mode: str = "linear", *, like=None):
    """Depth hypotheses from ``min_depth`` to ``max_depth``, ascending.

    ``"linear"`` (the paper's Eq. 6, ``d_i = d_min + i (d_max - d_min) / (D - 1)``;
    ManyDepth's default) spaces depths evenly; ``"inverse"`` spaces inverse
    depths evenly from 1 / d_max to 1 / d_min (ManyDepth's
    ``--depth_binning inverse``), denser near the camera: a plane sweep's
    image motion is linear in 1 / depth, so a far maximum costs few bins.

    ``min_depth`` and ``max_depth`` are numbers or tensors (0-d, or [B]: one
    range per image); numbers are checked (0 < min < max), tensors are not
    (a check would synchronise with the GPU). Computed in ``like``'s dtype
    and on its device (default: torch's default dtype, CPU). Returns
    [num_bins], or [B, num_bins] when a range is [B].
    """
    if not torch.is_tensor(min_depth) and not torch.is_tensor(max_depth):
        if not 0 < min_depth < max_depth:
            raise ValueError(
                f"depth_bins: need 0 < min_depth < max_depth, got {min_depth!r} and {max_depth!r}"
            )
    if num_bins < 1:
        raise ValueError(f"depth_bins: argument 'num_bins' must be >= 1, got {num_bins!r}")
    if mode not in BINNINGS:
        raise ValueError(f"depth_bins: argument 'mode' must be one of {BINNINGS}, got {mode!r}")
    dtype = torch.get_default_dtype() if like is None else like.dtype
    device = None if like is None else like.device
    lo, hi = (torch.as_tensor(d, dtype=dtype, device=device) for d in (min_depth, max_depth))
    if lo.dim() or hi.dim():  # per image: [B, 1] against the [D] steps
        lo, hi = lo.reshape(-1, 1), hi.reshape(-1, 1)
    steps = torch.linspace(0, 1, num_bins, dtype=dtype, device=device)
    if mode == "linear":
        return lo + (hi - lo) * steps
    return 1 / (1 / hi + (1 / lo - 1 / hi) * steps.flip(0))


def _default_all_reduce(stats: torch.Tensor):
    """Sums ``stats`` over the default process group when there is one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(stats, op=dist.ReduceOp.SUM)
    return stats


class AdaptiveDepthRange:
    """ManyDepth's adaptive depth range of the cost volume.

    Each training step, the teacher's depths update the range: each image's
    minimum and maximum, averaged over the batch, widened to
    ``min = max(floor, 0.9 * min)`` and ``max = 1.1 * max``, then tracked
    with ``range = momentum * range + (1 - momentum) * new`` (momentum 0.99),
    starting at (0.1, 10). Frozen, it no longer moves (ManyDepth freezes it
    with the teacher, after ``freeze_teacher_epoch``); :meth:`unfreeze`
    resumes the updates from the frozen range. The paper (Sec. 4.2.1) keeps
    the range fixed while the teacher and pose net are frozen; on Cityscapes
    they are frozen after 14000 steps and unfrozen for the last 5 epochs.

    In distributed training the batch is the union of every rank's batch:
    the per-image minima and maxima are averaged over all ranks' images
    before the widening and the EMA, so every rank tracks the same range
    (see :meth:`update`). Every rank must then call :meth:`update` at the
    same steps, as it calls the backward pass.
    """

    def __init__(
        self,
        min_depth_bin: float = 0.1,
        max_depth_bin: float = 10.0,
        floor: float = 0.1,
        momentum: float = 0.99,
    ):
        self.min_depth_bin = float(min_depth_bin)
        self.max_depth_bin = float(max_depth_bin)
        self.floor = float(floor)
        self.momentum = float(momentum)
        self.frozen = False

    @torch.no_grad()
    def update(self, depth: torch.Tensor, all_reduce="auto") -> tuple[float, float]:
        """Moves the range towards that of ``depth`` [B, 1, H, W] (unless
        frozen); returns the current (min, max).

        Args:
            depth: [B, ...] the teacher's depths; B may be 0 on a rank when
                other ranks have images.
            all_reduce: how the batch statistics are combined across
                processes before the EMA. ``"auto"``: summed over the default
                process group with ``torch.distributed.all_reduce`` when
                ``torch.distributed`` is available and initialised, this
                process's batch otherwise. ``None``: this process's batch
                only. A callable: called with a float64 tensor [3] on
                ``depth``'s device, ``(sum of per-image minima, sum of
                per-image maxima, number of images)``, it returns the sum over
                processes or sums in place and returns None (so
                ``functools.partial(torch.distributed.all_reduce, group=g)``
                works). Summing counts, not averaging means, keeps the result
                the mean over all images when ranks have different batch sizes.
        """
        if self.frozen:
            return self.min_depth_bin, self.max_depth_bin
        if depth.dim() < 2:
            raise ValueError(
                "AdaptiveDepthRange.update: argument 'depth' must have shape [B, ...], "
                f"got {list(depth.shape)}"
            )
        flat = depth.detach().flatten(1).to(torch.float64)
        if flat.numel():
            count = flat.new_tensor(float(flat.shape[0]))
            stats = torch.stack([flat.amin(dim=1).sum(), flat.amax(dim=1).sum(), count])
        else:
            stats = flat.new_zeros(3)  # no image here; other ranks may have some
        if all_reduce == "auto":
            all_reduce = _default_all_reduce
        elif all_reduce is not None and not callable(all_reduce):
            raise ValueError(
                "AdaptiveDepthRange.update: argument 'all_reduce' must be 'auto', None or a "
                f"callable, got {all_reduce!r}"
            )
        if all_reduce is not None:
            reduced = all_reduce(stats)
            stats = stats if reduced is None else reduced
        sum_min, sum_max, count = stats.tolist()
        if count == 0:
            # After the reduction, so that every rank raises together.
            raise ValueError(
                "AdaptiveDepthRange.update: argument 'depth' must hold at least one image "
                f"(over all processes), got {list(depth.shape)}"
            )
        new_min = max(self.floor, 0.9 * sum_min / count)
        new_max = 1.1 * sum_max / count
        self.min_depth_bin = self.momentum * self.min_depth_bin + (1 - self.momentum) * new_min
        self.max_depth_bin = self.momentum * self.max_depth_bin + (1 - self.momentum) * new_max
        return self.min_depth_bin, self.max_depth_bin

    def freeze(self) -> None:
        """Stops the updates (the teacher is frozen)."""
        self.frozen = True

    def unfreeze(self) -> None:
        """Resumes the updates from the current range (the teacher trains again)."""
        self.frozen = False

    def bins(self, num_bins: int = 96, mode: str = "linear") -> torch.Tensor:
        """[num_bins] depth bins over the current range (:func:`depth_bins`)."""
        return depth_bins(self.min_depth_bin, self.max_depth_bin, num_bins, mode)

    def state_dict(self) -> dict:
        return {
            "min_depth_bin": self.min_depth_bin,
            "max_depth_bin": self.max_depth_bin,
            "floor": self.floor,
            "momentum": self.momentum,
            "frozen": self.frozen,
        }

    def load_state_dict(self, state: dict) -> None:
        # Resume files of earlier versions named the range min_depth / max_depth.
        legacy = {"min_depth": "min_depth_bin", "max_depth": "max_depth_bin"}
        state = {legacy.get(key, key): value for key, value in state.items()}
        keys = ("min_depth_bin", "max_depth_bin", "floor", "momentum", "frozen")
        missing = [key for key in keys if key not in state]
        if missing:
            raise ValueError(
                f"AdaptiveDepthRange.load_state_dict: argument 'state' lacks keys {missing}, "
                f"expected {list(keys)}"
            )
        for key in keys[:4]:
            setattr(self, key, float(state[key]))
        self.frozen = bool(state["frozen"])
