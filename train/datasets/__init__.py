"""Datasets in their real on-disk layouts."""

from .kitti import KITTIRawDataset, read_split

__all__ = ["KITTIRawDataset", "read_split"]
