"""KITTI raw (and the synthetic data, written in its layout) for training."""

from __future__ import annotations

import os

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from mfdgeo.data.base import FrameDataset, read_split_lines
from mfdgeo.data.kitti_format import camera_calibration, frame_name, generate_depth_map
from mfdgeo.data.true_poses import mirrored_pose, read_poses, relative_pose

SIDE_TO_CAMERA = {"l": 2, "r": 3}
# ManyDepth's / Monodepth2's fixed intrinsics, normalised by the image size.
MANYDEPTH_K = np.array([[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]], dtype=np.float32)


def read_split(path) -> list[tuple[str, int, str]]:
    """Lines "folder frame side" of a ManyDepth split file."""
    lines = read_split_lines(
        path, 3, "folder frame l|r", lambda p: p[1].lstrip("-").isdigit() and p[2] in SIDE_TO_CAMERA
    )
    return [(folder, int(frame), side) for folder, frame, side in lines]


# The relative difference of aspect (width / height) between an image and its
# calibration that is taken for a resize of the calibrated frame.
ASPECT_TOLERANCE = 0.01


def velodyne_path(data_path, folder: str, frame: int) -> str:
    """A frame's velodyne scan, ``<folder>/velodyne_points/data/<frame>.bin``."""
    return os.path.join(data_path, folder, "velodyne_points", "data", frame_name(frame, ".bin"))


# PIL's modes of one 16-bit channel (a 16-bit grey PNG opens as one of them).
SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")


def as_rgb(picture: Image.Image) -> Image.Image:
    """An 8-bit RGB image; 16-bit grey at its depth (0..65535 to 0..255),
    which ``convert("RGB")`` would clip to white above 255."""
    if picture.mode in SIXTEEN_BIT_MODES:
        values = np.asarray(picture, dtype=np.float64)
        grey = np.clip(np.rint(values / 65535.0 * 255.0), 0, 255).astype(np.uint8)
        return Image.fromarray(np.repeat(grey[..., None], 3, axis=2), "RGB")
    return picture.convert("RGB")


def load_image(path) -> torch.Tensor:
    """[3, H, W] float32 in [0, 1]; errors name the file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"missing image {path}")
    try:
        with Image.open(path) as image:
            array = np.asarray(as_rgb(image), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"cannot read image {path}: {error}") from error
    return torch.from_numpy(array).permute(2, 0, 1).contiguous()


def load_dense_depth(path) -> np.ndarray:
    """KITTI depth-completion ground truth: uint16 PNG of depth * 256, 0 where
    none -> float32 metres."""
    try:
        with Image.open(path) as image:
            return np.asarray(image, dtype=np.float32) / 256.0
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"cannot read depth {path}: {error}") from error


def resize_mask(mask: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """bool [h, w] -> bool [1, height, width], nearest (a mask stays a mask)."""
    resized = torch.nn.functional.interpolate(
        mask[None, None].float(), size=(height, width), mode="nearest"
    )
    return resized[0] > 0.5


class KITTIRawDataset(FrameDataset):
    """Frames of a ManyDepth split in KITTI raw's layout.

    Each item has ManyDepth's keys: ``("color", i, s)`` and
    ``("color_aug", i, s)`` [3, H / 2**s, W / 2**s] for frame offsets ``i``
    (default 0, -1, 1) and scales ``s`` < ``num_scales``, ``("K", s)`` and
    ``("inv_K", s)`` 4 x 4, optionally ``"depth_gt"`` [1, H_raw, W_raw] from
    the velodyne points (Monodepth2's projection) and ``"dynamic_mask"``
    [1, H, W] bool, and ``"inconsistency_mask"`` [1, H, W] bool (stage 3's
    M_i, from ``inconsistency_masks``), both flipped with the image and
    resized nearest. Also ``("missing", i)``: a neighbour that does not exist
    is replaced by zeros, as ManyDepth does, and flagged; ``"flip"`` and
    ``"color_aug_params"`` record the augmentation.

    Training augmentation: horizontal flip (probability 0.5, with K's
    principal point mirrored) and colour jitter (probability 0.5;
    brightness, contrast, saturation 0.8-1.2, hue +-0.1) with one parameter
    draw per sample, shared by all its frames. Draws come from a generator
    seeded by (seed, epoch, index): reproducible, different across samples;
    call :meth:`set_epoch` each epoch.

    ``intrinsics="calibration"`` reads P_rect_02/03 of calib_cam_to_cam.txt
    (1-based there, as KITTI's; shifted to 0-based); ``"manydepth"`` uses
    ManyDepth's fixed normalised K, for parity with its numbers.
    """

    INTRINSICS_SOURCES = ("calibration", "manydepth")  # a subclass reads its own

    def __init__(
        self,
        data_path,
        split,
        height: int = 192,
        width: int = 640,
        frame_idxs=(0, -1, 1),
        num_scales: int = 4,
        is_train: bool = False,
        img_ext: str = ".png",
        intrinsics: str = "calibration",
        load_depth: bool = False,
        load_dynamic_mask: bool = False,
        seed: int = 0,
        inconsistency_masks=None,
        load_true_poses: bool = False,
    ):
        if intrinsics not in self.INTRINSICS_SOURCES:
            raise ValueError(
                f"{type(self).__name__}: 'intrinsics' must be one of {self.INTRINSICS_SOURCES}, "
                f"got {intrinsics!r}"
            )
        super().__init__(height, width, num_scales, is_train, seed)
        self.data_path = str(data_path)
        self.entries = read_split(split) if isinstance(split, (str, os.PathLike)) else list(split)
        self.frame_idxs = tuple(frame_idxs)
        self.img_ext = img_ext
        self.intrinsics = intrinsics
        self.load_depth = load_depth
        self.load_dynamic_mask = load_dynamic_mask
        # Stage 3's M_i: a mapping (folder, side, frame) -> bool [h, w] (mask_store.MaskStore).
        self.inconsistency_masks = inconsistency_masks
        # Synthetic data: ("true_pose", i) [4, 4] target -> frame i from poses.txt.
        self.load_true_poses = load_true_poses
        self._calibration = {}
        self._calibration_size = {}  # (drive, side) -> the calibrated image's (H, W)
        self._true_poses = {}

    def __len__(self) -> int:
        return len(self.entries)

    def image_path(self, folder: str, frame: int, side: str) -> str:
        camera = SIDE_TO_CAMERA[side]
        return os.path.join(
            self.data_path, folder, f"image_0{camera}", "data", frame_name(frame, self.img_ext)
        )

    def velodyne_path(self, folder: str, frame: int) -> str:
        return velodyne_path(self.data_path, folder, frame)

    def normalized_intrinsics(self, folder: str, side: str) -> np.ndarray:
        """3 x 3 K divided by the raw image size (fx / W, cx / W, fy / H, cy / H)."""
        if self.intrinsics == "manydepth":
            return MANYDEPTH_K
        key = (folder.split("/")[0], side)
        if key not in self._calibration:
            P, _, (H, W) = camera_calibration(
                os.path.join(self.data_path, key[0]), SIDE_TO_CAMERA[side]
            )
            K = P[:, :3].copy()
            K[0, 2] -= 1  # KITTI's 1-based principal point
            K[1, 2] -= 1
            K[0] /= W
            K[1] /= H
            self._calibration[key] = K.astype(np.float32)
            self._calibration_size[key] = (int(H), int(W))
        return self._calibration[key]

    def normalized_intrinsics_at(self, index: int) -> np.ndarray:
        folder, _, side = self.entries[index]
        return self.normalized_intrinsics(folder, side)

    def check_image_size(
        self, folder: str, side: str, size: tuple[int, int], path
    ) -> tuple[int, int] | None:
        """An image of ``size`` (H, W) against its calibration's: None when it
        is that size (or with ManyDepth's fixed intrinsics), the calibrated
        (H, W) for another size of the same aspect (the normalised intrinsics
        fit it: a resized frame), ValueError naming the file for another
        aspect, which resizing to --width x --height would stretch against
        its intrinsics."""
        if self.intrinsics == "manydepth":
            return None
        self.normalized_intrinsics(folder, side)
        H, W = self._calibration_size[(folder.split("/")[0], side)]
        if tuple(size) == (H, W):
            return None
        if abs(size[1] / size[0] - W / H) > ASPECT_TOLERANCE * W / H:
            calibration = os.path.join(self.data_path, folder.split("/")[0], "calib_cam_to_cam.txt")
            raise ValueError(
                f"{path} is {size[1]} x {size[0]} but its calibration ({calibration}) is for "
                f"{W} x {H}, another aspect: its intrinsics do not fit the image (crop or "
                "resize the images to the calibrated frame's aspect)"
            )
        return H, W

    def true_poses(self, folder: str, frame: int, flip: bool) -> dict:
        """{("true_pose", i): [4, 4] float32 T target -> frame i} for every
        frame i != 0 of ``frame_idxs``, from the drive's poses.txt (the
        identity for a frame outside the drive: it is missing), mirrored
        with the images when ``flip``."""
        if folder not in self._true_poses:
            self._true_poses[folder] = read_poses(self.data_path, folder)
        poses, out = self._true_poses[folder], {}
        for i in self.frame_idxs:
            if i == 0:
                continue
            T = np.eye(4)
            if 0 <= frame + i < len(poses) and 0 <= frame < len(poses):
                T = relative_pose(poses, frame, frame + i)
            out[("true_pose", i)] = torch.from_numpy(
                (mirrored_pose(T) if flip else T).astype(np.float32)
            )
        return out

    def __getitem__(self, index: int) -> dict:
        folder, frame, side = self.entries[index]
        flip, params = self.augmentation(index)
        frames = {}
        for i in self.frame_idxs:
            path = self.image_path(folder, frame + i, side)
            # A missing neighbour becomes zeros (ManyDepth); frame 0 must exist.
            frames[i] = None if i != 0 and not os.path.isfile(path) else load_image(path)
        target = self.image_path(folder, frame, side)
        self.check_image_size(folder, side, tuple(frames[0].shape[1:]), target)
        inputs = self.assemble(frames, self.normalized_intrinsics(folder, side), flip, params)
        if self.load_depth:
            calib_dir = os.path.join(self.data_path, folder.split("/")[0])
            velo = self.velodyne_path(folder, frame)
            if not os.path.isfile(velo):
                raise FileNotFoundError(f"missing velodyne points {velo}")
            depth = torch.from_numpy(
                generate_depth_map(calib_dir, velo, SIDE_TO_CAMERA[side]).astype(np.float32)
            )
            inputs["depth_gt"] = (depth.flip(-1) if flip else depth)[None]
        if self.inconsistency_masks is not None:
            mask = self.inconsistency_masks[(folder, side, frame)]
            inputs["inconsistency_mask"] = resize_mask(
                mask.flip(-1) if flip else mask, self.height, self.width
            )
        if self.load_true_poses:
            inputs.update(self.true_poses(folder, frame, flip))
        if self.load_dynamic_mask:
            path = os.path.join(
                self.data_path,
                folder,
                "dynamic_mask",
                f"image_0{SIDE_TO_CAMERA[side]}",
                frame_name(frame),
            )
            mask = torch.from_numpy(np.asarray(Image.open(path).convert("L")) > 127)
            mask = mask.flip(-1) if flip else mask
            inputs["dynamic_mask"] = resize_mask(mask, self.height, self.width)
        return inputs
