"""Depth evaluation of a weights folder by ManyDepth's protocol:
`python -m mfdgeo.train.evaluate --load_weights_folder DIR [--eval_split eigen] ...`.

Reads this project's weights folders and ManyDepth's own, predicts depth for
every line of ``splits/<eval_split>/test_files.txt`` (under ``--data_path``
first, else the repository's, ManyDepth's place) at the checkpoint's
resolution, and prints ManyDepth's table. Ground truth and protocol per split:

- eigen: ``gt_depths.npz`` beside the split file (``mfdgeo.train.export_gt``), the
  Garg / Eigen crop, depths in (1e-3, 80), ManyDepth's fixed intrinsics.
- eigen_benchmark: the same with the improved (dense) ground truth and no
  crop, as ManyDepth (which keeps ground truth beyond 80 m; here it is left
  out, as on every split).
- cityscapes: ``gt_depths/<index:03d>_depth.npy`` beside the split file (or
  in ``--data_path``), bottom quarter removed, ManyDepth's crop.
- synthetic: the dense ground truth of ``mfdgeo.train.synthetic`` per line, its
  calibration, no crop.

The multi-frame network is evaluated unless ``--eval_teacher``; as in
ManyDepth, ``--eval_mono`` names the monocular protocol (median scaling, the
default) and does not select the teacher. A missing earlier frame is matched
as a black frame, as ManyDepth loads it, and counted. Region metrics come
from ``--dynamic_masks`` or, for KITTI-layout data, the data's own
``dynamic_mask/image_0X`` masks: ``dynamic_`` / ``static_`` with the whole
image's median scale, ``dynamic_region_scaled_`` / ``static_region_scaled_``
with each region's own (see :func:`score`). Errors are
one line: bad flags and missing inputs exit with code 2, a file that cannot
be read during evaluation with code 1.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from mfdgeo.io import write_text_atomic
from mfdgeo.metrics import METRIC_NAMES, evaluate_depth

from .checkpoint import load_networks
from .datasets.cityscapes import CityscapesEvalDataset, load_cityscapes_gt, load_dynamic_mask
from .datasets.kitti import SIDE_TO_CAMERA, KITTIRawDataset, load_dense_depth
from .kitti_format import frame_name
from .networks import Networks, predict_depth
from .options import DEFAULT_DATA_PATH, SPLITS_ROOT, OneLineParser, one_line

SPLITS = ("eigen", "eigen_benchmark", "cityscapes", "synthetic")
CROPS = {"eigen": "eigen", "eigen_benchmark": None, "cityscapes": "cityscapes", "synthetic": None}
MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0
PROG = "python -m mfdgeo.train.evaluate"


class Lazy(Sequence):
    """``n`` items, item ``i`` loaded by ``load(i)`` on access (ground truth
    too large to hold at once); the last two are cached, so that a mask
    loader may read the ground truth's shape without a second load."""

    def __init__(self, n: int, load):
        self.n, self.load = n, functools.lru_cache(maxsize=2)(load)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int):
        if not 0 <= index < self.n:
            raise IndexError(index)
        return self.load(index)


@dataclass
class EvalSet:
    """A test split ready to evaluate: ``dataset`` items hold ManyDepth's keys
    ("color", i, 0) [3, h, w], ("K", 0) [4, 4] and ("missing", i);
    ``gt_depths[i]`` [H, W] metres (0 where none); ``dynamic_masks[i]``
    [H, W] bool or None; ``crop`` as :func:`mfdgeo.metrics.evaluate_depth`."""

    name: str
    dataset: torch.utils.data.Dataset
    gt_depths: Sequence
    dynamic_masks: Sequence | None
    crop: str | None


def find_split_folder(data_path, split: str) -> Path:
    """``<data_path>/splits/<split>`` if it has test_files.txt, else the
    repository's ``splits/<split>`` (ManyDepth's place)."""
    candidates = [Path(data_path) / "splits" / split, SPLITS_ROOT / split]
    for folder in candidates:
        if (folder / "test_files.txt").is_file():
            return folder
    raise FileNotFoundError(
        f"--eval_split {split}: no test_files.txt in {candidates[0]} or {candidates[1]}"
    )


def matching_frames(mode: str, source_offset: int) -> list[int]:
    """The frames a prediction reads: 0, and in multi mode every earlier
    frame down to ``source_offset`` (the poses are composed frame to frame)."""
    return [0] if mode == "mono" else list(range(0, source_offset - 1, -1))


def _read_gt_npz(path: Path, count: int) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"missing ground truth {path} (write it with mfdgeo.train.export_gt)")
    try:
        # KITTI's images differ in size: ManyDepth's file holds an object array.
        data = np.load(path, fix_imports=True, encoding="latin1", allow_pickle=True)["data"]
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"cannot read ground truth {path}: {error}") from error
    if len(data) != count:
        raise ValueError(f"{path} holds {len(data)} depth maps for {count} test lines")
    return data


def _read_mask_png(path: str) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("L")) > 127  # 0 / 255, as the training loader reads them


def _cityscapes(data_path, folder: Path, height: int, width: int, frames):
    if any(f < -1 for f in frames):
        raise ValueError("the Cityscapes test set holds one earlier frame: use --source_offset -1")
    dataset = CityscapesEvalDataset(data_path, folder / "test_files.txt", height, width)
    # ManyDepth keeps them beside the split file (splits/cityscapes/gt_depths).
    candidates = (folder / "gt_depths", Path(data_path) / "gt_depths")
    gt_dir = next((d for d in candidates if d.is_dir()), None)
    if gt_dir is None:
        raise FileNotFoundError(
            f"missing Cityscapes ground truth folder {candidates[0]} (or {candidates[1]})"
        )
    return dataset, Lazy(len(dataset), functools.partial(load_cityscapes_gt, gt_dir))


def _kitti(data_path, split: str, folder: Path, height: int, width: int, frames, png: bool):
    lines = folder / "test_files.txt"
    dataset = KITTIRawDataset(
        data_path, lines, height, width, frame_idxs=frames, num_scales=1, is_train=False,
        img_ext=".png" if png or split == "synthetic" else ".jpg",
        intrinsics="calibration" if split == "synthetic" else "manydepth",
    )  # fmt: skip
    for entry in dataset.entries:  # fail before predicting, not in a loader worker
        if not os.path.isfile(dataset.image_path(*entry)):
            raise FileNotFoundError(f"missing image {dataset.image_path(*entry)} of {lines}")
    if split != "synthetic":
        return dataset, _read_gt_npz(folder / "gt_depths.npz", len(dataset))
    paths = [kitti_file(data_path, "proj_depth/groundtruth", e) for e in dataset.entries]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        raise FileNotFoundError(f"missing dense ground truth {missing[0]}")
    return dataset, Lazy(len(paths), lambda i: load_dense_depth(paths[i]))


def kitti_file(data_path, kind: str, entry) -> str:
    """``<data_path>/<folder>/<kind>/image_0X/<frame>.png`` of a split line."""
    folder, frame, side = entry
    camera = f"image_0{SIDE_TO_CAMERA[side]}"
    return os.path.join(data_path, folder, *kind.split("/"), camera, frame_name(frame))


def data_motion_masks(data_path, entries) -> Lazy | None:
    """The data's motion masks (``dynamic_mask/image_0X``), when it has them."""
    paths = [kitti_file(data_path, "dynamic_mask", e) for e in entries]
    present = [os.path.isfile(p) for p in paths]
    if not any(present):
        return None
    if not all(present):
        raise FileNotFoundError(f"missing dynamic mask {paths[present.index(False)]}")
    return Lazy(len(paths), lambda i: _read_mask_png(paths[i]))


def load_test_set(
    data_path, split: str, height: int, width: int, frames=(0, -1), png: bool = False,
    dynamic_masks=None,
) -> EvalSet:  # fmt: skip
    """The test lines of ``split`` with their ground truth, images resized to
    ``height`` x ``width`` (the networks' size), ``frames`` loaded (0 and
    the earlier frames matched against; a missing earlier frame is black, as
    ManyDepth loads it). ``dynamic_masks``: a folder of
    ``<index:03d>_mask.png`` / ``.npy``, else the data's own masks when
    every test frame has one. Raises FileNotFoundError / ValueError naming
    the file."""
    if split not in SPLITS:
        raise ValueError(f"--eval_split must be one of {', '.join(SPLITS)}, got {split!r}")
    folder = find_split_folder(data_path, split)
    if split == "cityscapes":
        dataset, gts = _cityscapes(data_path, folder, height, width, frames)
    else:
        dataset, gts = _kitti(data_path, split, folder, height, width, frames, png)
    if dynamic_masks is not None:
        if not Path(dynamic_masks).is_dir():
            raise FileNotFoundError(f"--dynamic_masks: no such folder {dynamic_masks}")
        masks = Lazy(len(gts), lambda i: load_dynamic_mask(dynamic_masks, i, gts[i].shape))
    else:
        masks = None if split == "cityscapes" else data_motion_masks(data_path, dataset.entries)
    return EvalSet(split, dataset, gts, masks, CROPS[split])


@torch.no_grad()
def predict(
    nets: Networks, dataset, *, mode: str = "multi", source_offset: int = -1,
    zero_cost_volume: bool = False, static_camera: bool = False, batch_size: int = 4,
    num_workers: int = 0, device="cpu", progress: bool = True,
) -> tuple[np.ndarray, int]:  # fmt: skip
    """Depth of every item of ``dataset`` (frames of :func:`matching_frames`).

    ``static_camera`` is ManyDepth's evaluation flag: every earlier frame
    becomes the target *before* the poses are predicted. Returns
    (depths [N, h, w] float32 at the networks' resolution, the number of
    items whose matching frames were missing and matched as black frames)."""
    earlier = matching_frames(mode, source_offset)[1:]
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers
    )
    depths, incomplete = [], 0
    for batch in tqdm(loader, desc="predicting", unit="batch", disable=not progress):
        target = batch[("color", 0, 0)].to(device)
        previous = {f: batch[("color", f, 0)].to(device) for f in earlier}
        if static_camera:
            previous = {f: target for f in earlier}
        elif earlier:
            incomplete += int(torch.stack([batch[("missing", f)] for f in earlier]).any(0).sum())
        out = predict_depth(
            nets, target, batch[("K", 0)].to(device), previous, mode=mode,
            zero_cost_volume=zero_cost_volume, static_camera=static_camera,
            offsets=[source_offset],
        )  # fmt: skip
        depths.append(out["depth"][:, 0].float().cpu().numpy())
    return np.concatenate(depths), incomplete


# Score prefixes: the full image, its regions with the image's scale, and
# each region scaled on its own (see score()).
REGIONS = ("", "dynamic_", "static_", "dynamic_region_scaled_", "static_region_scaled_")


def score(
    gt_depths, pred_depths, dynamic_masks=None, *, crop: str | None = "eigen",
    min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH, median_scaling: bool = True,
    scale_factor: float = 1.0,
) -> dict:  # fmt: skip
    """Mean metrics over images (each weighs the same, as ManyDepth), each
    image by :func:`mfdgeo.metrics.evaluate_depth`: the seven metric names,
    ``images``, ``ratio_median``, ``ratio_std`` (of ratios / median) and, with
    ``dynamic_masks`` ([H, W] bool per image), the same metrics and
    ``images`` for its regions:

    - ``dynamic_`` (inside the masks) and ``static_`` (outside), with the
      *image's* scale: the prediction is median-scaled over the whole
      evaluated image, as the Eigen protocol scales it, then scored inside
      the region. A network that puts a moving car at the wrong depth
      relative to the road around it is penalised there (Table 4's metric).
    - ``dynamic_region_scaled_`` and ``static_region_scaled_``: each region
      median-scaled on its own. That cancels a per-object scale error, the
      very error M_i exists for: a constant depth map scores well there.

    Without median scaling every region uses ``scale_factor``. Images without
    a pixel in a region are left out of that region's mean; a region no image
    has gets None metrics."""
    if len(gt_depths) != len(pred_depths):
        raise ValueError(f"{len(gt_depths)} ground-truth maps for {len(pred_depths)} predictions")
    regions = REGIONS if dynamic_masks is not None else ("",)
    found = {prefix: ([], []) for prefix in regions}
    for i in range(len(gt_depths)):
        gt, mask = gt_depths[i], None
        if dynamic_masks is not None:
            mask = np.asarray(dynamic_masks[i], dtype=bool)
            if mask.shape != gt.shape:
                raise ValueError(
                    f"dynamic mask {i} is {mask.shape[0]}x{mask.shape[1]}, its ground truth "
                    f"{gt.shape[0]}x{gt.shape[1]}"
                )
        image_ratio = None
        for prefix in regions:
            region = None if prefix == "" else mask if prefix.startswith("dynamic") else ~mask
            image_scaled = median_scaling and prefix in ("dynamic_", "static_")
            if image_scaled and image_ratio is None:
                break  # no pixel in the image: none in its regions
            errors, ratio = evaluate_depth(
                gt, pred_depths[i], min_depth=min_depth, max_depth=max_depth, crop=crop,
                median_scaling=median_scaling and not image_scaled,
                fixed_scale=image_ratio if image_scaled else scale_factor, region_mask=region,
            )  # fmt: skip
            if prefix == "":
                image_ratio = ratio
            if errors is not None:
                found[prefix][0].append(errors)
                found[prefix][1].append(ratio)
    if not found[""][0]:
        raise ValueError("no test image has a ground-truth pixel to evaluate")
    results = {}
    for prefix, (errors, ratios) in found.items():
        for name in METRIC_NAMES:
            results[prefix + name] = float(np.mean([e[name] for e in errors])) if errors else None
        results[prefix + "images"] = len(errors)
        if prefix == "":
            results["ratio_median"] = float(np.median(ratios))
            results["ratio_std"] = float(np.std(np.asarray(ratios) / np.median(ratios)))
    return results


def evaluate(
    nets: Networks, test_set: EvalSet, *, mode: str = "multi", source_offset: int = -1,
    zero_cost_volume: bool = False, static_camera: bool = False, median_scaling: bool = True,
    scale_factor: float = 1.0, batch_size: int = 4, num_workers: int = 0, device="cpu",
    progress: bool = False,
) -> dict:  # fmt: skip
    """:func:`predict` then :func:`score` with the split's protocol: the flat
    dict of :func:`score` plus ``mode`` and ``missing_source_frames``. The
    test set's frames must include :func:`matching_frames` of the mode."""
    depths, incomplete = predict(
        nets, test_set.dataset, mode=mode, source_offset=source_offset,
        zero_cost_volume=zero_cost_volume, static_camera=static_camera, batch_size=batch_size,
        num_workers=num_workers, device=device, progress=progress,
    )  # fmt: skip
    results = score(
        test_set.gt_depths, depths, test_set.dynamic_masks, crop=test_set.crop,
        median_scaling=median_scaling, scale_factor=scale_factor,
    )  # fmt: skip
    return {**results, "mode": mode, "missing_source_frames": incomplete}


def metrics_row(results: dict, prefix: str = "") -> str:
    """ManyDepth's LaTeX-ready row of the seven metrics."""
    return "".join(f"&{results[prefix + name]: 8.3f}  " for name in METRIC_NAMES) + "\\\\"


def report(results: dict, median_scaling: bool = True) -> str:
    """ManyDepth's printout: scaling ratios, header, the row; then the
    dynamic and static rows when they exist."""
    lines = []
    if median_scaling:
        lines.append(
            f" Scaling ratios | med: {results['ratio_median']:0.3f} | "
            f"std: {results['ratio_std']:0.3f}"
        )
    lines += ["", "  " + "".join(f"{name:>8} | " for name in METRIC_NAMES), metrics_row(results)]
    for prefix, label in (
        ("dynamic_", "dynamic regions, image-scaled"),
        ("static_", "static regions, image-scaled"),
        ("dynamic_region_scaled_", "dynamic regions, each scaled on its own"),
        ("static_region_scaled_", "static regions, each scaled on its own"),
    ):
        if prefix + "images" not in results:
            continue
        images = results[prefix + "images"]
        lines.append(f"   {label} ({images} images):")
        lines.append(metrics_row(results, prefix) if images else "   (no pixel to evaluate)")
    return "\n".join(lines)


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description="Evaluate depth by ManyDepth's protocol.")
    add = p.add_argument
    add("--load_weights_folder", required=True, help="this project's or ManyDepth's weights")
    add("--data_path", default=DEFAULT_DATA_PATH, help="the test data")
    add("--eval_split", default="eigen", choices=SPLITS)
    add("--eval_teacher", action="store_true", help="evaluate the single-frame teacher")
    add("--eval_mono", action="store_true",
        help="ManyDepth's monocular protocol (median scaling): the default, accepted for "
        "ManyDepth's command lines; it does not select the teacher")  # fmt: skip
    add("--zero_cost_volume", action="store_true", help="match with zero poses")
    add("--static_camera", action="store_true", help="the earlier frames are the target")
    add("--source_offset", type=int, default=-1, choices=[-1, -2, -3],
        help="the earlier frame the cost volume matches against")  # fmt: skip
    add("--disable_median_scaling", action="store_true")
    add("--pred_depth_scale_factor", type=float, default=1.0,
        help="scale of the predictions when median scaling is disabled")  # fmt: skip
    add("--dynamic_masks", default=None,
        help="folder of <index:03d>_mask.png / .npy for dynamic / static metrics")  # fmt: skip
    add("--save_pred_disps", action="store_true",
        help="save the disparities (1 / depth), [N, h, w], in the weights folder")  # fmt: skip
    add("--json", default=None, help="write the metrics to this file as a flat JSON object")
    add("--png", action="store_true", help="the KITTI images are .png (else .jpg)")
    add("--batch_size", type=int, default=4)
    add("--num_workers", type=int, default=2)
    add("--device", choices=["cpu", "cuda"], default=None, help="default: cuda when available")
    return p


def problems(args) -> list[str]:
    """What is wrong with the flags, each a line naming the flag or file."""
    found = []
    for name in ("load_weights_folder", "data_path"):
        if not Path(getattr(args, name)).is_dir():
            found.append(f"--{name}: no such folder {getattr(args, name)}")
    if args.batch_size < 1 or args.num_workers < 0:
        found.append(
            f"--batch_size must be >= 1 and --num_workers >= 0, got {args.batch_size} "
            f"and {args.num_workers}"
        )
    if args.eval_teacher:
        multi_only = {"--zero_cost_volume": args.zero_cost_volume,
                      "--static_camera": args.static_camera,
                      "--source_offset": args.source_offset != -1}  # fmt: skip
        used = [flag for flag, on in multi_only.items() if on]
        if used:
            found.append(f"{used[0]} applies to the multi-frame network, not to --eval_teacher")
    if args.eval_split == "cityscapes" and args.source_offset != -1:
        found.append("--source_offset: the Cityscapes test set holds only the previous frame")
    if args.device == "cuda" and not torch.cuda.is_available():
        found.append("--device cuda was requested but torch sees no CUDA device")
    if args.dynamic_masks is not None and not Path(args.dynamic_masks).is_dir():
        found.append(f"--dynamic_masks: no such folder {args.dynamic_masks}")
    if Path(args.data_path).is_dir():
        try:
            folder = find_split_folder(args.data_path, args.eval_split)
        except FileNotFoundError as error:
            found.append(str(error))
        else:
            if args.eval_split.startswith("eigen") and not (folder / "gt_depths.npz").is_file():
                found.append(
                    f"missing ground truth {folder / 'gt_depths.npz'} (write it with "
                    "mfdgeo.train.export_gt)"
                )
    return found


def run(args) -> dict:
    """Evaluates as the parsed flags say, prints ManyDepth's report and
    returns the flat dict of :func:`evaluate`."""
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    folder = Path(args.load_weights_folder)
    print(f"-> Loading weights from {folder}")
    nets = load_networks(folder, device)
    mode = "mono" if args.eval_teacher else "multi"
    if mode == "multi" and (nets.depth is None or nets.pose is None):
        raise ValueError(f"{folder} holds no multi-frame network: evaluate it with --eval_teacher")
    if mode == "mono" and nets.teacher is None:
        raise ValueError(f"{folder} holds no teacher (mono_encoder.pth, mono_depth.pth)")
    test_set = load_test_set(
        args.data_path, args.eval_split, nets.height, nets.width,
        matching_frames(mode, args.source_offset), args.png, args.dynamic_masks,
    )  # fmt: skip
    if mode == "mono":
        what = "the teacher (single frame)"
    else:
        flags = {"zero cost volume": args.zero_cost_volume, "static camera": args.static_camera}
        what = f"the multi-frame network, matching frame {args.source_offset}"
        what += "".join(f", {name}" for name, on in flags.items() if on)
    print(f"-> Evaluating {what} on {args.eval_split} ({len(test_set.dataset)} images) "
          f"at {nets.height}x{nets.width}")  # fmt: skip
    median_scaling = not args.disable_median_scaling
    if median_scaling:
        print("   Mono evaluation - using median scaling")
    else:
        print(f"   Median scaling disabled - scaling by {args.pred_depth_scale_factor}")
    depths, incomplete = predict(
        nets, test_set.dataset, mode=mode, source_offset=args.source_offset,
        zero_cost_volume=args.zero_cost_volume, static_camera=args.static_camera,
        batch_size=args.batch_size, num_workers=args.num_workers, device=device,
    )  # fmt: skip
    if incomplete:
        print(f"   {incomplete} test images lack an earlier frame down to {args.source_offset}: "
              "matched against black frames, as ManyDepth does")  # fmt: skip
    if args.save_pred_disps:
        # ManyDepth's names ({tag}_{split}_split.npy); a non-default source frame is added.
        tag = ("teacher" if mode == "mono" else "zero_cv" if args.zero_cost_volume
               else "static_camera" if args.static_camera else "multi")  # fmt: skip
        if mode == "multi" and args.source_offset != -1:
            tag += f"_source{args.source_offset}"
        path = folder / f"{tag}_{args.eval_split}_split.npy"
        print(f"-> Saving predicted disparities to {path}")
        np.save(path, 1.0 / depths)
    results = score(
        test_set.gt_depths, depths, test_set.dynamic_masks, crop=test_set.crop,
        median_scaling=median_scaling, scale_factor=args.pred_depth_scale_factor,
    )  # fmt: skip
    results = {**results, "mode": mode, "missing_source_frames": incomplete}
    print(report(results, median_scaling))
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2) + "\n")
        print(f"-> Wrote {args.json}")
    return results


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_checked(argv, problems)
    try:
        return run(args)
    except (FileNotFoundError, ValueError, OSError) as error:
        parser.exit(1, f"{PROG}: error: {one_line(error)}\n")


if __name__ == "__main__":
    main()
