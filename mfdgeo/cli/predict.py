"""Depth of your own frames with trained weights: a drop-in for ManyDepth's
``test_simple.py`` with this project's networks.

    python -m mfdgeo.cli.predict --target_image_path frame_t.png \\
        --source_image_path frame_t-1.png --intrinsics_json_path K.json \\
        --model_path log/model/models/weights_19 [--mode multi|mono|teacher] \\
        [--device cpu|cuda] [--output_dir DIR] [--keep_aspect] [--save_depth]
    python -m mfdgeo.cli.predict --sequence 'frames/*.png' \\
        --intrinsics_json_path K.json --model_path ... [options as above]
    python -m mfdgeo.cli.predict --video clip.mp4 --out depth.mp4 \\
        --intrinsics_json_path K.json --model_path ... [--save_npy]

``--model_path`` is a weights folder of this project (``mfdgeo.engine.checkpoint``)
or of ManyDepth, or a run folder (``<log_dir>/<model_name>``: its last
``models/weights_<epoch>``). As in ManyDepth, both frames are resized to the resolution
the network was trained at (``encoder.pth``'s ``height`` and ``width``),
here bilinearly with antialiasing, and the intrinsics JSON holds ManyDepth's
*normalised* 3 x 3 matrix (``[[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]]``,
as its ``assets/test_sequence_intrinsics.json``), scaled to the network's
resolution. The source is the frame before the target. The device is cuda
when torch sees one, else cpu (``--device`` chooses).

Modes: ``multi`` matches the target against the source in the cost volume;
``mono`` is ManyDepth's ``--mode mono``: the same multi-frame network with
an empty cost volume (zero poses), so the source image is not needed (nor
are the intrinsics); ``teacher`` (this project's addition) is the
single-frame teacher network of the folder.

Written to ``--output_dir`` (default: the target image's folder), named as
ManyDepth names them after the target image ``<stem>``, one path a line on
stdout:

    <stem>_disp_<mode>.npy          float32 [1, 1, h, w]: the network's sigmoid
                                    disparity at its resolution h x w, as ManyDepth
    <stem>_disp_<mode>.jpeg         that disparity at the image's size, magma,
                                    normalised from its minimum to its 95th percentile
    <stem>_costvol_min_<mode>.jpeg  the cost volume's lowest-cost depth at h/4 x w/4,
                                    normalised the same way (not in mode teacher)

and with ``--save_depth`` (what this program wrote before, by itself):

    <stem>_depth_<mode>.npy   float32 [H, W] depth at the image's own size
    <stem>_depth_<mode>.png   that depth coloured as Monodepth2 shows it (magma)

The depth is upsampled as ManyDepth upsamples its disparity (bilinearly, in
inverse depth). Its unit is the one the network learnt: self-supervised
training from video fixes depth only up to an unknown scale, so the values
are metres only up to that factor (KITTI evaluations median-scale each
prediction to the ground truth).

An image whose aspect ratio is not the network's is stretched to fit, as
ManyDepth does, with a warning on stderr; ``--keep_aspect`` instead scales it
by one factor to fit inside the network's frame, centred, and pads the rest
by repeating the edge pixels (padding, not cropping, so that every pixel gets
a depth); the outputs are cropped back to the image and resized to its size
(the ``.npy`` too: [1, 1, H, W], and the cost volume's image, nearest).

``--sequence`` (a folder or a glob, quoted) predicts every frame of it in
sorted order with the model loaded once, each frame with the one before it
as its source; the first frame, which has none, gets a black source, as
ManyDepth's datasets fill a missing neighbour with zeros. Files that this
program writes (``*_disp_*``, ``*_costvol_min_*``, ``*_depth_*``) are not
taken as frames.

``--video`` (a .mp4, .mov, .avi or .mkv file; the extra ``mfdgeo[video]``,
PyAV) predicts every frame with the model loaded once, decoding one frame
at a time, each frame matched against the one before it (the first against
a black frame), and writes the colourised depth beside (below, for wide
frames) each frame into the mp4 ``--out`` at the video's frame rate; with
``--save_npy`` each frame's sigmoid disparity, as ``<stem>_disp_<mode>.npy``
above, into ``<out stem>_disp/<frame:06d>.npy``. A progress bar, then the
frames per second and where the time went (:mod:`mfdgeo.tasks.video_prediction`).

``--camera_height METRES`` (with the intrinsics) makes the depth metric:
the road plane is fitted to each predicted depth (at the network's
resolution) and the depth scaled so that the camera stands that high above
it (:class:`mfdgeo.tasks.prediction.CameraHeightScaler`); a frame of a
sequence or video that shows no road takes the previous frame's plane. It
changes the depth files (``--save_depth``; with ``--video``, ``--save_npy``
adds ``<out stem>_depth/<frame:06d>.npy``, float32 [H, W] metres), not
ManyDepth's sigmoid disparity; one line on stderr gives the scale.

The start-up (imports and loading the model) is reported on stderr in one
line. A bad argument or file ends the program with one line naming it and
exit code 2. The library behind it: :mod:`mfdgeo.tasks.prediction`.
"""

from __future__ import annotations

import time

_STARTED = time.perf_counter()  # before the imports: the start-up line counts them

import glob  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from mfdgeo.cli.runner import joined_lines, run_command  # noqa: E402
from mfdgeo.engine.options import OneLineParser  # noqa: E402

# --mode: ManyDepth's names (and the teacher), networks.PREDICT_MODES' keys
# (a test checks): torch and the networks are imported after the arguments
# are parsed, so that --help and a bad flag answer at once.
MODES = ("multi", "mono", "teacher")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# What this program writes: not frames of a --sequence.
SOURCE_AND_K = ("source_image_path", "intrinsics_json_path")
OUTPUT_STEM = re.compile(r"_(disp|costvol_min|depth)_(" + "|".join(MODES) + r")$")


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="python -m mfdgeo.cli.predict",
        description="Depth of your own frames with trained weights (ManyDepth's test_simple).",
    )
    add = parser.add_argument
    frames = parser.add_mutually_exclusive_group(required=True)
    frames.add_argument("--target_image_path", help="the frame to predict depth for")
    frames.add_argument(
        "--sequence",
        help="a folder or a (quoted) glob of frames, predicted in sorted order, each with "
        "the one before it as its source",
    )
    frames.add_argument(
        "--video",
        help="a video file (.mp4, .mov, .avi, .mkv; the video extra): every frame, each with "
        "the one before it as its source, into one depth video (--out)",
    )
    add("--source_image_path", help="the frame before it (mode multi)")
    add(
        "--intrinsics_json_path",
        help="normalised 3x3 intrinsics as JSON: [[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]]",
    )
    add(
        "--model_path",
        required=True,
        help="a weights folder (this project's or ManyDepth's), or a run folder: its last "
        "models/weights_N",
    )
    add(
        "--mode",
        choices=MODES,
        default="multi",
        help="multi: match the source frame; mono: ManyDepth's, an empty cost volume; "
        "teacher: the single-frame teacher",
    )
    add("--device", choices=("cpu", "cuda"), default=None, help="default: cuda when available")
    add(
        "--precision",
        choices=("float32", "bfloat16"),
        default="float32",
        help="bfloat16: the convolutions under bfloat16 autocast, the heads and the cost "
        "volume in float32 (as the trainer's --precision; faster only on CPUs with bfloat16 "
        "instructions)",
    )
    add(
        "--camera_height",
        type=float,
        default=None,
        help="metres from the camera to the road: the depth files (--save_depth; with --video, "
        "--save_npy's depth) become metric, scaled by the road plane fitted to the prediction",
    )
    add("--output_dir", help="where to write (default: the target image's folder)")
    add(
        "--keep_aspect",
        action="store_true",
        help="pad the image to the network's aspect ratio instead of stretching it",
    )
    add(
        "--out",
        help="--video: the depth video to write, an .mp4 (default: <video stem>_depth_<mode>.mp4 "
        "in --output_dir, else beside the video)",
    )
    add(
        "--save_npy",
        action="store_true",
        help="--video: also each frame's disparity as <out stem>_disp/<frame:06d>.npy (and with "
        "--camera_height its metric depth at the frame's size in <out stem>_depth/)",
    )
    add(
        "--save_depth",
        action="store_true",
        help="also write <name>_depth_<mode>.npy / .png (depth at the image's size)",
    )
    return parser


def sequence_frames(pattern: str) -> list[Path]:
    """The frames of ``--sequence``: a folder's images or a glob's matches,
    sorted, without this program's outputs."""
    folder = Path(pattern)
    if folder.is_dir():
        paths = [path for path in folder.iterdir() if path.suffix.lower() in IMAGE_SUFFIXES]
    else:
        paths = [Path(path) for path in glob.glob(pattern)]
    return sorted(path for path in paths if path.is_file() and not OUTPUT_STEM.search(path.stem))


def problems(args) -> list[str]:
    """What is wrong with the flags before any file is read, each a line
    naming the flag or file."""
    found = []
    if args.mode == "multi":
        one_input = args.sequence is not None or args.video is not None
        needed = ("intrinsics_json_path",) if one_input else SOURCE_AND_K
        for option in needed:
            if getattr(args, option) is None:
                found.append(f"--{option} is required with --mode multi")
    found += _video_problems(args)
    if args.camera_height is not None:
        import math

        if not (math.isfinite(args.camera_height) and args.camera_height > 0):
            found.append(f"--camera_height must be positive and finite, got {args.camera_height}")
        if args.intrinsics_json_path is None:
            found.append(
                "--camera_height needs --intrinsics_json_path (the scale is proportional to the "
                "focal length)"
            )
    if args.sequence is not None:
        if args.source_image_path is not None:
            found.append(
                "--source_image_path: not with --sequence "
                "(each frame's source is the one before it)"
            )
        elif not sequence_frames(args.sequence):
            found.append(f"--sequence: no frames (.png, .jpg, .jpeg) in '{args.sequence}'")
    from mfdgeo.engine.device import resolve_device

    try:
        resolve_device(args.device)
    except ValueError as error:
        found.append(str(error))
    if not Path(args.model_path).is_dir():
        found.append(f"--model_path: no such weights folder '{args.model_path}'")
    return found


def _video_problems(args) -> list[str]:
    """--video's flags, and the extra it needs (looked up, not imported)."""
    import importlib.util

    from mfdgeo.data.video import INSTALL_HINT, VIDEO_SUFFIXES

    if args.video is None:
        return [f"--{flag}: only with --video" for flag in ("out", "save_npy")
                if getattr(args, flag) not in (None, False)]  # fmt: skip
    found = []
    if importlib.util.find_spec("av") is None:
        found.append(f"--video needs PyAV: {INSTALL_HINT}")
    if Path(args.video).suffix.lower() not in VIDEO_SUFFIXES:
        found.append(f"--video: '{args.video}' is not one of {', '.join(VIDEO_SUFFIXES)}")
    elif not Path(args.video).is_file():
        found.append(f"--video: no such file '{args.video}'")
    if args.source_image_path is not None:
        found.append("--source_image_path: not with --video (each frame's source is the one "
                     "before it)")  # fmt: skip
    if args.save_depth:
        found.append("--save_depth: not with --video (--save_npy writes each frame's disparity)")
    if args.out is not None and Path(args.out).suffix.lower() != ".mp4":
        found.append(f"--out must name an .mp4 file, got '{args.out}'")
    return found


def main(argv=None):
    """Runs the command line; returns {kind: path} of what it wrote
    (:func:`mfdgeo.tasks.prediction.write_outputs`), with ``--sequence`` a
    list of them, one per frame."""
    from mfdgeo.cli.openmp import passive_waiting_by_default

    passive_waiting_by_default()  # before torch starts its OpenMP runtime
    parser = build_parser()
    args = parser.parse_checked(argv, problems)
    return run_command(parser.prog, lambda: run(parser, args))


def run(parser, args):
    """:func:`main` once the flags are checked: a file that does not fit
    ends the program with ``parser.error`` naming it."""
    import mfdgeo.engine.checkpoint  # noqa: F401  (imported here: the start-up line times it)
    from mfdgeo.data.intrinsics_json import read_intrinsics
    from mfdgeo.engine.device import resolve_device

    imported = time.perf_counter()
    frames, images, sources = ([], [], []) if args.video else read_frames(parser, args)
    K = None
    if args.intrinsics_json_path is not None:
        K = _read(parser, "intrinsics_json_path", read_intrinsics, args.intrinsics_json_path)
    output_dirs = output_folders(parser, args, frames or [Path(args.video)])
    device = resolve_device(args.device)
    loading = time.perf_counter()
    nets = load_model(parser, args, device)
    done = time.perf_counter()
    imports = imported - _STARTED  # this module's and the library's, torch's among them
    print(
        f"predict: start-up {imports + done - loading:.1f} s (imports {imports:.1f} s, "
        f"the model on {device} {done - loading:.1f} s)",
        file=sys.stderr,
    )
    if args.video is not None:
        return predict_video_file(parser, args, nets, K, output_dirs[0])
    warn_about_inputs(args, nets, images)
    steps = list(zip(frames, images, sources, output_dirs, strict=True))
    written = predict_frames(parser, args, nets, steps, K)
    return written if args.sequence is not None else written[0]


def predict_video_file(parser, args, nets, K, output_dir: Path) -> dict:
    """--video: the depth video (and with --save_npy the disparities),
    the frames per second at the end; returns {"video": path, "npy_dir":
    folder or None, "frames": n, "fps": frames per second}."""
    from mfdgeo.engine.networks import PREDICT_MODES
    from mfdgeo.tasks.video_prediction import predict_video

    out = (
        Path(args.out)
        if args.out
        else output_dir / f"{Path(args.video).stem}_depth_{args.mode}.mp4"
    )
    if args.out:
        _make_folder(parser, "out", out.parent)
    npy_dir = out.parent / f"{out.stem}_disp" if args.save_npy else None
    metric = args.save_npy and args.camera_height is not None
    depth_dir = out.parent / f"{out.stem}_depth" if metric else None
    scaler = camera_height_scaler(args, nets, K)
    try:
        result = predict_video(
            nets, args.video, out, K, PREDICT_MODES[args.mode], keep_aspect=args.keep_aspect,
            npy_dir=npy_dir, depth_dir=depth_dir, depth_scale=scaler,
        )  # fmt: skip
    except ValueError as error:
        parser.error(f"--video: {joined_lines(error)}")
    for path in (out, npy_dir, depth_dir):
        if path is not None:
            print(path)
    if scaler is not None:
        print(f"predict: {scaler.summary()}", file=sys.stderr)
    parts = ", ".join(f"{k} {v:.2f} s" for k, v in result["seconds_by_part"].items())
    print(f"predict: {result['frames']} frames in {result['seconds']:.2f} s, "
          f"{result['fps']:.2f} frames/s ({parts})", file=sys.stderr)  # fmt: skip
    return {"video": out, "npy_dir": npy_dir, "frames": result["frames"], "fps": result["fps"]}


def _make_folder(parser, option: str, folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--{option}: cannot create '{folder}': {error}")


def _read(parser, option: str, reader, path):
    """``reader(path)``; its ValueError ends the program naming ``--option``."""
    try:
        return reader(path)
    except ValueError as error:
        parser.error(f"--{option}: {joined_lines(error)}")


def read_frames(parser, args) -> tuple[list, list, list]:
    """(frames, their images, each one's source image or None): the target
    and its source, or the frames of ``--sequence`` and, with ``--mode multi``,
    each one's previous frame (black before the first)."""
    from mfdgeo.tasks.prediction import open_image

    if args.sequence is not None:
        frames = sequence_frames(args.sequence)
        images = [_read(parser, "sequence", open_image, frame) for frame in frames]
    else:
        frames = [Path(args.target_image_path)]
        images = [_read(parser, "target_image_path", open_image, args.target_image_path)]
    sources = [None] * len(images)
    if args.mode != "multi":
        return frames, images, sources
    if args.sequence is None:
        sources = [_read(parser, "source_image_path", open_image, args.source_image_path)]
        names = [args.source_image_path]
    else:  # the first frame has no source: black, as ManyDepth's missing neighbours
        from PIL import Image

        sources = [Image.new("RGB", images[0].size)] + images[:-1]
        names = [frames[0]] + frames[:-1]
    for frame, image, source, name in zip(frames, images, sources, names, strict=True):
        if source.size != image.size:
            which = "--source_image_path" if args.sequence is None else "--sequence"
            parser.error(
                f"{which}: '{name}' is {source.size[0]}x{source.size[1]}, "
                f"'{frame}' {image.size[0]}x{image.size[1]}: give frames of one camera"
            )
    return frames, images, sources


def output_folders(parser, args, frames) -> list[Path]:
    """Each frame's output folder, created: beside the frame, as ManyDepth,
    unless ``--output_dir`` says where."""
    output_dirs = [Path(args.output_dir) if args.output_dir else frame.parent for frame in frames]
    for output_dir in sorted(set(output_dirs)):
        _make_folder(parser, "output_dir", output_dir)
    return output_dirs


def load_model(parser, args, device):
    """The networks of ``--model_path`` on ``device``, checked for
    ``--mode``, under bfloat16 autocast with ``--precision bfloat16``."""
    from mfdgeo.engine.checkpoint import last_weights_folder, load_networks

    if (Path(args.model_path) / "models").is_dir():  # a run folder: its last weights
        args.model_path = str(last_weights_folder(args.model_path))
        print(f"predict: the run's last weights, {args.model_path}", file=sys.stderr)
    try:
        nets = load_networks(args.model_path, device)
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
    if args.precision == "bfloat16":
        from mfdgeo.models import BFLOAT16_WARNING, cpu_has_bfloat16, use_bfloat16

        if device == "cpu" and not cpu_has_bfloat16():
            print(f"predict: warning: --precision bfloat16: {BFLOAT16_WARNING}", file=sys.stderr)

        for net in nets.modules().values():
            use_bfloat16(net)
    return nets


def warn_about_inputs(args, nets, images) -> None:
    """On stderr: a model trained with the next frame too, and each image
    size whose aspect ratio is not the network's."""
    from mfdgeo.tasks.prediction import aspect_mismatch

    if args.mode == "multi" and nets.options.get("use_future_frame"):
        print(
            "predict: note: the model was trained with --use_future_frame; predict matches "
            "the previous frame only, as ManyDepth's test_simple",
            file=sys.stderr,
        )
    for width, height in sorted({image.size for image in images}):
        mismatch = aspect_mismatch(height, width, nets)
        if mismatch is not None:
            fit = "padded to fit (--keep_aspect)" if args.keep_aspect else "stretched to fit"
            advice = "" if args.keep_aspect else "; --keep_aspect pads it instead"
            print(f"predict: warning: {mismatch}: {fit}{advice}", file=sys.stderr)


def predict_frames(parser, args, nets, steps: list, K) -> list[dict]:
    """Predicts and writes each (frame, image, source, output folder) of
    ``steps``, printing the paths; returns each frame's {kind: path}."""
    from mfdgeo.engine.networks import PREDICT_MODES
    from mfdgeo.tasks.prediction import predict_outputs, write_outputs

    if args.sequence is not None:
        from tqdm import tqdm

        steps = tqdm(steps, desc="predict", unit="frame")
    scaler = camera_height_scaler(args, nets, K)
    written = []
    for frame, image, source, output_dir in steps:
        outputs = predict_outputs(
            nets, image, source, K, PREDICT_MODES[args.mode], keep_aspect=args.keep_aspect
        )
        if scaler is not None:
            scaler(outputs)
        try:
            paths = write_outputs(outputs, output_dir, frame.stem, args.mode, args.save_depth)
        except OSError as error:
            parser.error(f"--output_dir: cannot write into '{output_dir}': {joined_lines(error)}")
        for path in paths.values():
            print(path)
        written.append(paths)
    if scaler is not None:
        print(f"predict: {scaler.summary()}", file=sys.stderr)
    return written


def camera_height_scaler(args, nets, K):
    """--camera_height's scaler (:class:`mfdgeo.tasks.prediction.CameraHeightScaler`), or None."""
    if args.camera_height is None:
        return None
    from mfdgeo.tasks.prediction import CameraHeightScaler

    return CameraHeightScaler(args.camera_height, K, nets.height, nets.width)


if __name__ == "__main__":
    main()
