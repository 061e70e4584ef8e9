"""Depth evaluation of a weights folder by ManyDepth's protocol:
`python -m mfdgeo.cli.evaluate --load_weights_folder DIR [--eval_split eigen] ...`.

Reads this project's weights folders and ManyDepth's own, predicts depth for
every line of ``splits/<eval_split>/test_files.txt`` (under ``--data_path``
first, else the repository's, ManyDepth's place) at the checkpoint's
resolution, and prints ManyDepth's table. The ground truth and the protocol
of each split (eigen, eigen_benchmark, cityscapes, synthetic):
:mod:`mfdgeo.tasks.evaluation`'s docstring.

The library behind it is :mod:`mfdgeo.tasks.evaluation`; this module parses
and checks the flags and maps ManyDepth's flag names to the library's modes
(:func:`mfdgeo.engine.networks.evaluation_mode`).

The multi-frame network is evaluated unless ``--eval_teacher``; as in
ManyDepth, ``--eval_mono`` names the monocular protocol (median scaling, the
default) and does not select the teacher. A missing earlier frame is matched
as a black frame, as ManyDepth loads it, and counted. Region metrics come
from ``--dynamic_masks`` or, for KITTI-layout data, the data's own
``dynamic_mask/image_0X`` masks: ``dynamic_`` / ``static_`` with the whole
image's median scale, ``dynamic_region_scaled_`` / ``static_region_scaled_``
with each region's own (see :func:`mfdgeo.metrics.evaluate_dataset`). A test
image without a valid ground-truth pixel is left out of the means and said
so (``skipped``, ``skipped_indices`` in the JSON), or with ``--strict_gt``
is an error before predicting. Errors are one line: bad flags and missing
or unusable inputs exit with code 2, a file that cannot be read during
evaluation with code 1.

``--post_process`` is Monodepth2's post-processing: each test image is
predicted twice, as it is and seen by a mirrored camera (the image flipped
left-right, and for the multi-frame network the frames it matches against
flipped with it, cx mirrored), and the two disparities are blended
(:func:`mfdgeo.engine.inference.batch_post_process_disparity`). ManyDepth
accepts the flag but raises NotImplementedError for its multi-frame network
and ignores it for the teacher. ``--ext_disp_to_eval FILE`` scores the
disparities [N, H, W] of a .npy file (one per test line, 1 / depth, as
``--save_pred_disps`` writes them) instead of a network's, as Monodepth2 does.

``--camera_height METRES`` replaces median scaling by metric scaling from the
camera's height above the road (:mod:`mfdgeo.tasks.metric_scale`): each
prediction is scaled so that the road plane fitted to it lies that far below
the camera. An image without a road plane takes the median of the other
images' scales and is counted; the scale error |s / s_gt - 1| against the
ground truth's median ratio is printed (median, 90th percentile) and written
per image to the JSON. It does not combine with ``--disable_median_scaling``,
``--pred_depth_scale_factor`` or ``--eval_mono``.

Only the standard library is imported before the flags are checked: ``--help``
and a bad flag never import torch.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from mfdgeo.cli.runner import run_command
from mfdgeo.data.kinds import EVAL_SPLITS
from mfdgeo.engine.options import DEFAULT_DATA_PATH, HelpFormatter, OneLineParser

PROG = "python -m mfdgeo.cli.evaluate"


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog=PROG,
        description="Evaluate depth by ManyDepth's protocol.",
        formatter_class=HelpFormatter,
    )
    add = p.add_argument
    add(
        "--load_weights_folder",
        default=None,
        help="this project's or ManyDepth's weights (required unless --ext_disp_to_eval)",
    )
    add(
        "--ext_disp_to_eval",
        default=None,
        help="evaluate the disparities [N, H, W] of this .npy file (1 / depth, one per test "
        "line) instead of a network's (Monodepth2's flag; default: none)",
    )
    add("--data_path", default=DEFAULT_DATA_PATH, help="the test data")
    add("--eval_split", default="eigen", choices=EVAL_SPLITS, help="the test split")
    add("--eval_teacher", action="store_true", help="evaluate the single-frame teacher")
    add(
        "--post_process",
        action="store_true",
        help="Monodepth2's post-processing: also predict each image seen by a mirrored "
        "camera (the lookup frames flipped with it) and blend the two disparities",
    )
    add(
        "--eval_mono",
        action="store_true",
        help="ManyDepth's monocular protocol (median scaling): the default, accepted for "
        "ManyDepth's command lines; it does not select the teacher",
    )
    add("--zero_cost_volume", action="store_true", help="match with zero poses")
    add("--static_camera", action="store_true", help="the earlier frames are the target")
    add(
        "--source_offset",
        type=int,
        default=-1,
        choices=[-1, -2, -3],
        help="the earlier frame the cost volume matches against",
    )
    add(
        "--use_future_frame",
        action="store_true",
        help="the cost volume also matches the next frame, as in training with this flag "
        "(ManyDepth's flag)",
    )
    add("--disable_median_scaling", action="store_true", help="scale by --pred_depth_scale_factor")
    add(
        "--pred_depth_scale_factor",
        type=float,
        default=1.0,
        help="scale of the predictions when median scaling is disabled",
    )
    add(
        "--camera_height",
        type=float,
        default=None,
        metavar="METRES",
        help="metric depth from the camera's height above the road: each prediction scaled so "
        "that the road plane fitted to it lies this far below the camera, instead of median "
        "scaling; prints the scale error |s / s_gt - 1| against the ground truth's median "
        "ratio s_gt (default: median scaling)",
    )
    add(
        "--dynamic_masks",
        default=None,
        help="folder of <index:03d>_mask.png / .npy for dynamic / static metrics",
    )
    add(
        "--save_pred_disps",
        action="store_true",
        help="save the disparities (1 / depth), [N, h, w], in the weights folder",
    )
    add("--json", default=None, help="write the metrics to this file as a flat JSON object")
    add("--png", action="store_true", help="the KITTI images are .png (else .jpg)")
    add(
        "--strict_gt",
        action="store_true",
        help="a test image without a valid ground-truth pixel (empty, all NaN or out of "
        "range in the crop) is an error (exit 2) instead of being left out of the means",
    )
    add("--batch_size", type=int, default=4, help="images per forward pass")
    add("--num_workers", type=int, default=2, help="loader processes")
    add("--device", choices=["cpu", "cuda"], default=None, help="default: cuda when available")
    return p


def problems(args) -> list[str]:
    """What is wrong with the flags, each a line naming the flag or file."""
    from mfdgeo.engine.device import resolve_device
    from mfdgeo.tasks import evaluation

    found = []
    if args.ext_disp_to_eval is None and args.load_weights_folder is None:
        found.append("give --load_weights_folder DIR (or --ext_disp_to_eval FILE)")
    if args.ext_disp_to_eval is not None:
        if not Path(args.ext_disp_to_eval).is_file():
            found.append(f"--ext_disp_to_eval: no such file {args.ext_disp_to_eval}")
        for flag, on in (
            ("--post_process", args.post_process),
            ("--save_pred_disps", args.save_pred_disps),
        ):
            if on:
                found.append(f"{flag} needs a network: it does not apply to --ext_disp_to_eval")
    names = ["data_path"]
    if args.ext_disp_to_eval is None and args.load_weights_folder is not None:
        names.insert(0, "load_weights_folder")
    for name in names:
        if not Path(getattr(args, name)).is_dir():
            found.append(f"--{name}: no such folder {getattr(args, name)}")
    if args.batch_size < 1 or args.num_workers < 0:
        found.append(
            f"--batch_size must be >= 1 and --num_workers >= 0, got {args.batch_size} "
            f"and {args.num_workers}"
        )
    if args.eval_teacher:
        multi_only = {
            "--zero_cost_volume": args.zero_cost_volume,
            "--static_camera": args.static_camera,
            "--source_offset": args.source_offset != -1,
            "--use_future_frame": args.use_future_frame,
        }
        used = [flag for flag, on in multi_only.items() if on]
        if used:
            found.append(f"{used[0]} applies to the multi-frame network, not to --eval_teacher")
    found += camera_height_problems(args)
    if args.eval_split == "cityscapes" and args.source_offset != -1:
        found.append("--source_offset: the Cityscapes test set holds only the previous frame")
    if args.eval_split == "cityscapes" and args.use_future_frame:
        found.append("--use_future_frame: the Cityscapes test set holds no later frame")
    try:
        resolve_device(args.device)
    except ValueError as error:
        found.append(str(error))
    if args.dynamic_masks is not None and not Path(args.dynamic_masks).is_dir():
        found.append(f"--dynamic_masks: no such folder {args.dynamic_masks}")
    if Path(args.data_path).is_dir():
        try:
            folder = evaluation.find_split_folder(args.data_path, args.eval_split)
        except FileNotFoundError as error:
            found.append(str(error))
        else:
            if args.eval_split.startswith("eigen") and not (folder / "gt_depths.npz").is_file():
                found.append(
                    f"missing ground truth {folder / 'gt_depths.npz'} (write it with "
                    "mfdgeo.cli.export_gt)"
                )
    return found


def camera_height_problems(args) -> list[str]:
    """--camera_height: a positive length, and the one scaling asked for."""
    if args.camera_height is None:
        return []
    height = args.camera_height
    if not (math.isfinite(height) and height > 0):
        return [f"--camera_height must be a positive number of metres, got {height}"]
    conflicting = {
        "--disable_median_scaling": args.disable_median_scaling,
        "--pred_depth_scale_factor": args.pred_depth_scale_factor != 1.0,
        "--eval_mono": args.eval_mono,
    }
    used = [flag for flag, on in conflicting.items() if on]
    if used:
        return [
            f"--camera_height sets each image's scale itself: drop {' and '.join(used)} "
            "(median scaling and the fixed scale are the other scalings)"
        ]
    return []


def run(args) -> dict:
    """Evaluates as the parsed flags say, prints ManyDepth's report and
    returns the flat dict of :func:`mfdgeo.tasks.evaluation.evaluate`, its
    ``mode`` in ManyDepth's words ("mono" for the teacher, "external" for
    --ext_disp_to_eval, else "multi")."""
    from mfdgeo.engine.device import resolve_device
    from mfdgeo.engine.networks import evaluation_mode
    from mfdgeo.tasks import evaluation

    median_scaling = not args.disable_median_scaling
    if args.ext_disp_to_eval is not None:
        results = evaluation.evaluate_disparities(
            args.ext_disp_to_eval,
            args.data_path,
            args.eval_split,
            median_scaling=median_scaling,
            scale_factor=args.pred_depth_scale_factor,
            camera_height=args.camera_height,
            dynamic_masks=args.dynamic_masks,
            png=args.png,
            strict_gt=args.strict_gt,
        )
        return _report(args, results, median_scaling)
    results = evaluation.evaluate_folder(
        args.load_weights_folder,
        args.data_path,
        args.eval_split,
        mode=evaluation_mode(args.eval_teacher, args.zero_cost_volume, args.static_camera),
        source_offset=args.source_offset,
        use_future_frame=args.use_future_frame,
        median_scaling=median_scaling,
        scale_factor=args.pred_depth_scale_factor,
        camera_height=args.camera_height,
        dynamic_masks=args.dynamic_masks,
        png=args.png,
        batch_size=args.batch_size,
        num_workers=args.num_workers,
        device=resolve_device(args.device),
        save_pred_disps=args.save_pred_disps,
        strict_gt=args.strict_gt,
        post_process=args.post_process,
    )
    results["mode"] = "mono" if args.eval_teacher else "multi"
    return _report(args, results, median_scaling)


def _report(args, results: dict, median_scaling: bool) -> dict:
    from mfdgeo.io import write_text_atomic
    from mfdgeo.tasks import evaluation

    print(evaluation.report(results, median_scaling))
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2) + "\n")
        print(f"-> Wrote {args.json}")
    return results


def main(argv=None) -> dict:
    from mfdgeo.cli.openmp import passive_waiting_by_default

    passive_waiting_by_default()  # before torch starts its OpenMP runtime
    parser = build_parser()
    args = parser.parse_checked(argv, problems)
    from mfdgeo.tasks import evaluation

    # An input found unusable before predicting: exit 2; any error after: 1.
    return run_command(PROG, lambda: run(args), bad_input=(evaluation.BadInputError,))


if __name__ == "__main__":
    main()
