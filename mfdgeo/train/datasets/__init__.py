"""Datasets in their real on-disk layouts."""

from .cityscapes import CityscapesEvalDataset, CityscapesTripletDataset, load_cityscapes_gt
from .kitti import KITTIRawDataset, read_split

__all__ = [
    "CityscapesEvalDataset",
    "CityscapesTripletDataset",
    "KITTIRawDataset",
    "load_cityscapes_gt",
    "read_split",
]
