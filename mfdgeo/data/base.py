"""What every training dataset shares: one augmentation draw per sample, and
the ManyDepth-style dict of a sample's frames, pyramid and intrinsics."""

from __future__ import annotations

import numpy as np
import torch

from mfdgeo.data.transforms import color_jitter, flip_intrinsics, jitter_parameters, resize

NO_JITTER = (1.0, 1.0, 1.0, 0.0)


def read_split_lines(path, fields: int, expected: str, valid=lambda parts: True) -> list[list[str]]:
    """The whitespace-separated fields of each non-empty line of a split
    file; a line with another number of fields, or failing ``valid``, raises
    ValueError naming the file, the line and the ``expected`` form."""
    entries = []
    with open(path) as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            parts = line.split()
            if len(parts) != fields or not valid(parts):
                raise ValueError(
                    f"{path}, line {number}: expected {expected!r}, got {line.strip()!r}"
                )
            entries.append(parts)
    return entries


class FrameDataset(torch.utils.data.Dataset):
    """Base of the loaders: subclasses read a sample's raw frames and its
    normalised intrinsics; this class augments and assembles them.

    Draws come from a generator seeded by (seed, epoch, index): reproducible,
    different across samples; call :meth:`set_epoch` each epoch.
    """

    def __init__(self, height: int, width: int, num_scales: int, is_train: bool, seed: int):
        self.height, self.width = height, width
        self.num_scales = num_scales
        self.is_train = is_train
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def augmentation(self, index: int):
        """(flip, jitter parameters or None): flip and jitter each with probability 0.5."""
        g = torch.Generator().manual_seed(hash((self.seed, self.epoch, index)) % 2**62)
        flip = self.is_train and float(torch.rand(1, generator=g)) > 0.5
        jitter = self.is_train and float(torch.rand(1, generator=g)) > 0.5
        return flip, (jitter_parameters(g) if jitter else None)

    def assemble(self, frames: dict, K_normalized: np.ndarray, flip: bool, params) -> dict:
        """frames {offset: [3, H, W] image or None (missing)} -> ManyDepth's keys:
        ("color" / "color_aug", i, s), ("missing", i), ("K" / "inv_K", s),
        "flip", "color_aug_params"."""
        inputs = {"flip": torch.tensor(flip)}
        for i, image in frames.items():
            inputs[("missing", i)] = torch.tensor(image is None)
            if image is None:
                image = torch.zeros(3, self.height, self.width)
            if flip:
                image = image.flip(-1)
            for s in range(self.num_scales):
                scaled = resize(image, self.height // 2**s, self.width // 2**s).clamp(0, 1)
                inputs[("color", i, s)] = scaled
                inputs[("color_aug", i, s)] = (
                    scaled if params is None else color_jitter(scaled, params)
                )
        default = torch.tensor(NO_JITTER, dtype=torch.float64)
        inputs["color_aug_params"] = default if params is None else params
        for s in range(self.num_scales):
            K = self.pixel_intrinsics(K_normalized, s, flip)
            inputs[("K", s)] = K
            inputs[("inv_K", s)] = torch.linalg.inv(K)
        return inputs

    def pixel_intrinsics(self, K_normalized, scale: int = 0, flip: bool = False) -> torch.Tensor:
        """The 4 x 4 K of an item at ``scale`` (its ("K", scale)): the normalised
        3 x 3 times the scale's width and height, mirrored with a flipped image."""
        w, h = self.width // 2**scale, self.height // 2**scale
        K = torch.eye(4)
        K[:3, :3] = torch.from_numpy(np.asarray(K_normalized, dtype=np.float32).copy())
        K[0, :3] *= w
        K[1, :3] *= h
        return flip_intrinsics(K, w) if flip else K

    def normalized_intrinsics_at(self, index: int) -> np.ndarray:
        """Item ``index``'s normalised 3 x 3 intrinsics, without loading its
        images (each loader says where they are)."""
        raise NotImplementedError(type(self).__name__)
