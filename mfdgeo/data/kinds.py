"""The kinds of data, one table: what each dataset kind is on disk and what
it has (:data:`KIND_TABLE`, :func:`kind_of`), the kinds ``python -m
mfdgeo.cli.train --dataset`` takes (:data:`TRAIN_KINDS`) and the test splits
of ``python -m mfdgeo.cli.evaluate`` (:data:`EVAL_SPLITS`). The loaders
(:mod:`mfdgeo.data.loading`), the options and the trainer ask the table
instead of comparing the kind's name.

Light on purpose (the standard library only): the options and ``--help``
read it.
"""

from __future__ import annotations

from dataclasses import dataclass

from mfdgeo.data.choices import Choice

# A split folder's files (``<data_path>/splits/<split>/`` or ``splits/<split>/``).
TRAIN_FILES, VAL_FILES = "train_files.txt", "val_files.txt"


class DatasetKind(Choice):
    """A dataset's layout (``--dataset``, ``build_dataset``'s ``kind``)."""

    KITTI = "kitti"
    CITYSCAPES_PREPROCESSED = "cityscapes_preprocessed"
    SYNTHETIC = "synthetic"
    CITYSCAPES = "cityscapes"
    FOLDER = "folder"

    @property
    def spec(self) -> KindSpec:
        """The kind's row of :data:`KIND_TABLE`."""
        return KIND_TABLE[self]

    @property
    def has_ground_truth(self) -> bool:
        return self.spec.has_ground_truth

    @property
    def crop(self) -> str | None:
        return self.spec.crop

    @property
    def has_motion_masks(self) -> bool:
        return self.spec.has_motion_masks

    @property
    def kitti_layout(self) -> bool:
        return self.spec.kitti_layout


@dataclass(frozen=True)
class KindSpec:
    """One kind of data.

    ``kitti_layout``: KITTI raw's folders (drives, ``image_0X/``, split lines
    (folder, frame, side)), read by ``KITTIRawDataset``, which also loads
    stage 3's masks M_i; else one of the Cityscapes layouts, without a mask
    loader. ``trains``: a ``--dataset`` of ``mfdgeo.cli.train``.
    ``has_ground_truth``: its val (or test) lines have depth to score (the
    velodyne points, the synthetic data's dense depth, Cityscapes' test
    disparities; ManyDepth's preprocessed Cityscapes triplets have none).
    ``crop``: the metrics' crop of its validation (``evaluate_dataset``'s
    ``crop``: KITTI's Eigen crop, else none; the Cityscapes test set's own).
    ``has_motion_masks``: it may hold the data's motion masks
    (``dynamic_mask/image_0X``, read where present). ``has_true_poses``: its
    drives may hold their true poses (``poses.txt``, ``--matching_poses
    truth``). ``triplets``: each sample holds frames -1, 0, 1 and no more.
    ``image_ext``: its images' extension (KITTI's ``--png`` makes it .png).
    ``intrinsics``: ``KITTIRawDataset``'s ``intrinsics`` (ManyDepth's fixed
    ones for KITTI, parity with its numbers; the calibration files of the
    synthetic data, "json" for a folder of your own sequences,
    :mod:`mfdgeo.data.folder`); None for the Cityscapes layouts, which read
    their own."""

    kind: DatasetKind
    kitti_layout: bool
    trains: bool
    has_ground_truth: bool
    crop: str | None
    has_motion_masks: bool
    has_true_poses: bool
    triplets: bool
    image_ext: str
    intrinsics: str | None

    @property
    def name(self) -> str:
        return self.kind.value

    def image_format(self, png: bool = False) -> tuple[str, str | None]:
        """(image extension, ``intrinsics``): .png when ``png``."""
        return (".png" if png else self.image_ext), self.intrinsics


# One row per kind, KindSpec's columns in order: kind, KITTI layout, trains,
# ground truth, crop, motion masks, true poses, triplets, image extension, intrinsics.
_ROWS = (
    (DatasetKind.KITTI, True, True, True, "eigen", True, False, False, ".jpg", "manydepth"),
    (DatasetKind.CITYSCAPES_PREPROCESSED,
        False, True, False, None, False, False, True, ".jpg", None),
    (DatasetKind.SYNTHETIC, True, True, True, None, True, True, False, ".png", "calibration"),
    (DatasetKind.CITYSCAPES, False, False, True, "cityscapes", False, False, False, ".png", None),
    (DatasetKind.FOLDER, True, True, False, None, False, False, False, "", "json"),
)  # fmt: skip
KIND_TABLE = {row[0]: KindSpec(*row) for row in _ROWS}

# The KITTI-layout kinds (KITTI raw, the synthetic data, a folder of your own
# sequences: ManyDepth's split lines), then ManyDepth's preprocessed Cityscapes
# training triplets and the Cityscapes test set.
KITTI_KINDS = tuple(kind.value for kind in DatasetKind if kind.kitti_layout)
KINDS = (*KITTI_KINDS, *(kind.value for kind in DatasetKind if not kind.kitti_layout))
# python -m mfdgeo.cli.train --dataset.
TRAIN_KINDS = tuple(kind.value for kind in DatasetKind if kind.spec.trains)


def kind_of(name) -> KindSpec:
    """The row of the kind ``name`` (a :class:`DatasetKind` or its value);
    ValueError naming the kinds."""
    try:
        return KIND_TABLE[DatasetKind(name)]
    except ValueError:
        raise ValueError(f"'kind' must be one of {KINDS}, got {name!r}") from None


class EvalSplit(Choice):
    """The test splits of ``python -m mfdgeo.cli.evaluate --eval_split``
    (``mfdgeo.tasks.evaluation.SPLITS``)."""

    EIGEN = "eigen"
    EIGEN_BENCHMARK = "eigen_benchmark"
    CITYSCAPES = "cityscapes"
    SYNTHETIC = "synthetic"


EVAL_SPLITS = EvalSplit.choices()
