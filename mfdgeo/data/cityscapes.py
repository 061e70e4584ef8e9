"""Cityscapes in the layouts ManyDepth uses: preprocessed training triplets,
and the evaluation set with its ground-truth depth."""

from __future__ import annotations

import json
import os

import numpy as np
import torch
from PIL import Image

from mfdgeo.data.base import FrameDataset, read_split_lines
from mfdgeo.data.kitti import load_image

TRIPLET_FRAME_SIZE = (1024, 384)  # width, height of each preprocessed frame
RAW_SIZE = (2048, 1024)  # leftImg8bit
KEEP_ROWS = 0.75  # the bottom quarter (the ego car) is cropped away


def read_city_split(path) -> list[tuple[str, str]]:
    """Lines "city frame_name" of a Cityscapes split file."""
    return [(city, name) for city, name in read_split_lines(path, 2, "city frame_name")]


class CityscapesTripletDataset(FrameDataset):
    """Training triplets of ManyDepth's preprocessed Cityscapes:
    ``<data_path>/<city>/<name>.jpg`` holds frames -1, 0, 1 side by side (each
    1024 x 384) and ``<name>_cam.txt`` the 9 comma-separated entries of their
    3 x 3 intrinsics. Trained at 512 x 192; keys as :class:`KITTIRawDataset`."""

    def __init__(
        self,
        data_path,
        split,
        height=192,
        width=512,
        num_scales=4,
        is_train=False,
        img_ext=".jpg",
        seed=0,
    ):
        super().__init__(height, width, num_scales, is_train, seed)
        self.data_path = str(data_path)
        self.entries = (
            read_city_split(split) if isinstance(split, (str, os.PathLike)) else list(split)
        )
        self.img_ext = img_ext

    def __len__(self) -> int:
        return len(self.entries)

    def intrinsics(self, city: str, name: str) -> np.ndarray:
        path = os.path.join(self.data_path, city, f"{name}_cam.txt")
        try:
            camera = np.loadtxt(path, delimiter=",").reshape(-1)
        except (OSError, ValueError) as error:
            raise ValueError(f"cannot read camera file {path}: {error}") from error
        if camera.size != 9:
            raise ValueError(f"camera file {path}: expected 9 values, got {camera.size}")
        K = camera.reshape(3, 3).astype(np.float32)
        K[0] /= TRIPLET_FRAME_SIZE[0]
        K[1] /= TRIPLET_FRAME_SIZE[1]
        return K

    def normalized_intrinsics_at(self, index: int) -> np.ndarray:
        return self.intrinsics(*self.entries[index])

    def __getitem__(self, index: int) -> dict:
        city, name = self.entries[index]
        triplet = load_image(os.path.join(self.data_path, city, f"{name}{self.img_ext}"))
        w = triplet.shape[-1] // 3
        frames = {-1: triplet[..., :w], 0: triplet[..., w : 2 * w], 1: triplet[..., 2 * w : 3 * w]}
        flip, params = self.augmentation(index)
        return self.assemble(frames, self.intrinsics(city, name), flip, params)


class CityscapesEvalDataset(FrameDataset):
    """The Cityscapes test set as ManyDepth evaluates it: frame
    ``leftImg8bit/test/<city>/<name>_leftImg8bit.png`` and the previous frame
    from ``leftImg8bit_sequence``, the bottom quarter cropped away, intrinsics
    from ``camera_trainvaltest/camera/test/<city>/<name>_camera.json``.
    Keys ("color", 0 and -1, s), ("K", s), ("inv_K", s)."""

    def __init__(self, data_path, split, height=192, width=512, num_scales=1):
        super().__init__(height, width, num_scales, is_train=False, seed=0)
        self.data_path = str(data_path)
        self.entries = (
            read_city_split(split) if isinstance(split, (str, os.PathLike)) else list(split)
        )

    def __len__(self) -> int:
        return len(self.entries)

    def image(self, city: str, name: str, sequence: bool) -> torch.Tensor:
        folder = "leftImg8bit_sequence" if sequence else "leftImg8bit"
        image = load_image(
            os.path.join(self.data_path, folder, "test", city, f"{name}_leftImg8bit.png")
        )
        return image[:, : image.shape[1] * 3 // 4]

    def intrinsics(self, city: str, name: str) -> np.ndarray:
        path = os.path.join(
            self.data_path, "camera_trainvaltest", "camera", "test", city, f"{name}_camera.json"
        )
        try:
            with open(path) as handle:
                intrinsic = json.load(handle)["intrinsic"]
            fx, fy, u0, v0 = (float(intrinsic[k]) for k in ("fx", "fy", "u0", "v0"))
        except (OSError, KeyError, ValueError, TypeError) as error:
            raise ValueError(
                f"camera file {path} lacks intrinsic fx, fy, u0, v0: {error}"
            ) from error
        K = np.array([[fx, 0, u0], [0, fy, v0], [0, 0, 1]], dtype=np.float32)
        K[0] /= RAW_SIZE[0]
        K[1] /= RAW_SIZE[1] * KEEP_ROWS
        return K

    def normalized_intrinsics_at(self, index: int) -> np.ndarray:
        return self.intrinsics(*self.entries[index])

    @staticmethod
    def previous_frame(name: str) -> str:
        city, sequence, frame = name.split("_")
        return f"{city}_{sequence}_{int(frame) - 1:06d}"

    def __getitem__(self, index: int) -> dict:
        city, name = self.entries[index]
        frames = {
            0: self.image(city, name, False),
            -1: self.image(city, self.previous_frame(name), True),
        }
        return self.assemble(frames, self.intrinsics(city, name), flip=False, params=None)


def load_cityscapes_gt(gt_dir, index: int) -> np.ndarray:
    """Ground-truth depth ``<gt_dir>/<index:03d>_depth.npy`` with the bottom
    quarter cropped away, as ManyDepth evaluates it."""
    path = os.path.join(gt_dir, f"{index:03d}_depth.npy")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"missing Cityscapes ground truth {path}")
    depth = np.load(path)
    return depth[: int(round(depth.shape[0] * KEEP_ROWS))]


def load_dynamic_mask(mask_dir, index: int, shape) -> np.ndarray:
    """A dynamic-object mask for the dynamic-region evaluation (paper's
    Table 4): ``<mask_dir>/<index:03d>_mask.png`` (non-zero = dynamic) or
    ``.npy``, cropped like the ground truth of ``shape``."""
    png = os.path.join(mask_dir, f"{index:03d}_mask.png")
    npy = os.path.join(mask_dir, f"{index:03d}_mask.npy")
    if os.path.isfile(png):
        mask = np.asarray(Image.open(png).convert("L")) > 0
    elif os.path.isfile(npy):
        mask = np.load(npy).astype(bool)
    else:
        raise FileNotFoundError(f"missing dynamic mask {png} (or .npy)")
    return mask[: shape[0], : shape[1]]
