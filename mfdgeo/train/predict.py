"""Depth of your own frames with trained weights: ManyDepth's ``test_simple.py``
with this project's networks.

    python -m mfdgeo.train.predict --target_image_path frame_t.png \\
        --source_image_path frame_t-1.png --intrinsics_json_path K.json \\
        --model_path log/model/models/weights_19 [--mode multi|mono|teacher] \\
        [--device cpu|cuda] [--output_dir DIR]

``--model_path`` is a weights folder of this project (``mfdgeo.train.checkpoint``)
or of ManyDepth. As in ManyDepth, both frames are resized to the resolution
the network was trained at (``encoder.pth``'s ``height`` and ``width``),
here bilinearly with antialiasing, and the intrinsics JSON holds ManyDepth's
*normalised* 3 x 3 matrix (``[[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]]``,
as its ``assets/test_sequence_intrinsics.json``), scaled to the network's
resolution. The source is the frame before the target.

Modes: ``multi`` matches the target against the source in the cost volume;
``mono`` is ManyDepth's ``--mode mono``: the same multi-frame network with
an empty cost volume (zero poses), so the source image is not needed (nor
are the intrinsics); ``teacher`` (this project's addition) is the
single-frame teacher network of the folder.

Written to ``--output_dir`` (default: the target image's folder), named
after the target image ``<stem>``:

    <stem>_depth_<mode>.npy   float32 [H, W] depth at the image's own size
    <stem>_depth_<mode>.png   that depth coloured as Monodepth2 shows it (magma)

The depth is upsampled as ManyDepth upsamples its disparity (bilinearly, in
inverse depth). Its unit is the one the network learnt: self-supervised
training from video fixes depth only up to an unknown scale, so the values
are metres only up to that factor (KITTI evaluations median-scale each
prediction to the ground truth). A bad argument or file ends the program
with one line naming it and exit code 2. The library behind it:
:mod:`mfdgeo.train.prediction`.
"""

from __future__ import annotations

from pathlib import Path

from .checkpoint import load_networks
from .networks import PREDICT_MODES, resolve_device
from .options import OneLineParser
from .prediction import open_image, predict_frames, read_intrinsics, write_depth

MODES = tuple(PREDICT_MODES)  # --mode: ManyDepth's names (and the teacher)


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="python -m mfdgeo.train.predict",
        description="Depth of your own frames with trained weights (ManyDepth's test_simple).",
    )
    add = parser.add_argument
    add("--target_image_path", required=True, help="the frame to predict depth for")
    add("--source_image_path", help="the frame before it (mode multi)")
    add(
        "--intrinsics_json_path",
        help="normalised 3x3 intrinsics as JSON: [[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]]",
    )
    add("--model_path", required=True, help="a weights folder (this project's or ManyDepth's)")
    add(
        "--mode",
        choices=MODES,
        default="multi",
        help="multi: match the source frame; mono: ManyDepth's, an empty cost volume; "
        "teacher: the single-frame teacher",
    )
    add("--device", choices=("cpu", "cuda"), default="cpu")
    add("--output_dir", help="where to write (default: the target image's folder)")
    return parser


def joined_lines(error: Exception) -> str:
    """An error's message on one line: torch's load_state_dict report, for
    one, puts each mismatch on a line of its own."""
    return " ".join(line.strip() for line in str(error).splitlines() if line.strip())


def problems(args) -> list[str]:
    """What is wrong with the flags before any file is read, each a line
    naming the flag or file."""
    found = []
    if args.mode == "multi":
        for option in ("source_image_path", "intrinsics_json_path"):
            if getattr(args, option) is None:
                found.append(f"--{option} is required with --mode multi")
    try:
        resolve_device(args.device)
    except ValueError as error:
        found.append(str(error))
    if not Path(args.model_path).is_dir():
        found.append(f"--model_path: no such weights folder '{args.model_path}'")
    return found


def main(argv=None) -> dict:
    """Runs the command line; returns {"npy": path, "png": path}."""
    parser = build_parser()
    args = parser.parse_checked(argv, problems)

    def read(option: str, reader, path):
        try:
            return reader(path)
        except ValueError as error:
            parser.error(f"--{option}: {joined_lines(error)}")

    target = read("target_image_path", open_image, args.target_image_path)
    source = None
    if args.mode == "multi":
        source = read("source_image_path", open_image, args.source_image_path)
        if source.size != target.size:
            parser.error(
                f"--source_image_path: '{args.source_image_path}' is {source.size[0]}x"
                f"{source.size[1]}, the target {target.size[0]}x{target.size[1]}: "
                "give two frames of one camera"
            )
    K = None
    if args.intrinsics_json_path is not None:
        K = read("intrinsics_json_path", read_intrinsics, args.intrinsics_json_path)
    output_dir = Path(args.output_dir or Path(args.target_image_path).parent)
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--output_dir: cannot create '{output_dir}': {error}")
    try:
        nets = load_networks(args.model_path, resolve_device(args.device))
    except (FileNotFoundError, ValueError) as error:
        parser.error(f"--model_path: {joined_lines(error)}")
    except (AttributeError, KeyError, TypeError) as error:  # an opt.json another program wrote
        parser.error(
            f"--model_path: cannot build the networks that '{args.model_path}' describes "
            f"(is its opt.json this project's?): {type(error).__name__}: {joined_lines(error)}"
        )
    if args.mode in ("multi", "mono") and (nets.depth is None or nets.pose is None):
        parser.error(
            f"--model_path: '{args.model_path}' has no multi-frame network for --mode "
            f"{args.mode}; try --mode teacher"
        )
    if args.mode == "teacher" and nets.teacher is None:
        parser.error(f"--model_path: '{args.model_path}' has no teacher for --mode teacher")

    depth = predict_frames(nets, target, source, K, PREDICT_MODES[args.mode])
    try:
        paths = write_depth(depth, output_dir, Path(args.target_image_path).stem, args.mode)
    except OSError as error:
        parser.error(f"--output_dir: cannot write into '{output_dir}': {joined_lines(error)}")
    for path in paths.values():
        print(path)
    return paths


if __name__ == "__main__":
    main()
