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
with one line naming it and exit code 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from .checkpoint import load_networks
from .logging import colorize_depth
from .networks import Networks, predict_depth
from .options import OneLineParser

MODES = ("multi", "mono", "teacher")
# Where the intrinsics do not matter (an empty cost volume, the teacher):
# ManyDepth's normalised KITTI intrinsics stand in for the absent file.
PLACEHOLDER_K = ((0.58, 0.0, 0.5), (0.0, 1.92, 0.5), (0.0, 0.0, 1.0))


def image_tensor(image) -> torch.Tensor:
    """An image as float [3, H, W] in [0, 1]: a path or PIL image (converted
    to RGB), a uint8 [H, W, 3] array, or a float [3, H, W] tensor."""
    if isinstance(image, (str, Path)):
        with Image.open(image) as picture:
            image = picture.convert("RGB")
    if isinstance(image, Image.Image):
        image = np.asarray(image.convert("RGB"))
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"image arrays must be uint8 [H, W, 3], got {image.dtype} {image.shape}"
            )
        return torch.from_numpy(image.copy()).permute(2, 0, 1).float() / 255.0
    if isinstance(image, torch.Tensor):
        image = image.squeeze(0) if image.dim() == 4 and image.shape[0] == 1 else image
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"image tensors must be [3, H, W], got {list(image.shape)}")
        return image.float()
    raise TypeError(f"cannot read an image from {type(image).__name__}")


def network_intrinsics(K_normalized, height: int, width: int) -> torch.Tensor:
    """Normalised 3 x 3 intrinsics -> [1, 4, 4] in pixels at height x width
    (the first row times the width, the second times the height)."""
    K = torch.eye(4, dtype=torch.float64)
    K[:3, :3] = torch.as_tensor(np.asarray(K_normalized, dtype=np.float64))
    K[0, :] *= width
    K[1, :] *= height
    return K.float()[None]


def read_intrinsics(path) -> np.ndarray:
    """The normalised 3 x 3 intrinsics of a JSON file (a list of 3 lists of
    3 numbers); ValueError saying what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no such file '{path}'")
    try:
        K = np.array(json.loads(path.read_text(encoding="utf-8")), dtype=np.float64)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"'{path}' is not JSON: {error}") from error
    except (TypeError, ValueError) as error:
        raise ValueError(f"'{path}' must hold a 3x3 list of lists of numbers") from error
    if K.shape != (3, 3):
        raise ValueError(f"'{path}' must hold a 3x3 list of lists, got shape {list(K.shape)}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"'{path}': fx and fy must be positive and every entry finite, got {K}")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise ValueError(f"'{path}': the last row must be [0, 0, 1], got {K[2].tolist()}")
    if abs(K[0, 2]) > 2 or abs(K[1, 2]) > 2:
        raise ValueError(
            f"'{path}' looks like intrinsics in pixels (cx = {K[0, 2]:g}, cy = {K[1, 2]:g}): "
            "give them normalised, fx and cx divided by the width, fy and cy by the height"
        )
    return K


def _device(nets: Networks) -> torch.device:
    return next(next(iter(nets.modules().values())).parameters()).device


@torch.no_grad()
def predict_frames(nets: Networks, target_image, source_image, K_normalized, mode="multi"):
    """Depth of ``target_image`` at its own size, float32 [H, W] numpy.

    Args:
        nets: networks in eval mode (``mfdgeo.train.checkpoint.load_networks``);
            the images go to their device.
        target_image, source_image: paths, PIL images, uint8 [H, W, 3]
            arrays or float [3, H, W] tensors in [0, 1]; the source is the
            frame before the target, of the same size (None in modes
            ``mono`` and ``teacher``, which do not use it).
        K_normalized: the target's 3 x 3 intrinsics, normalised by the image
            size (ManyDepth's JSON); None in modes ``mono`` and ``teacher``.
        mode: ``"multi"``, ``"mono"`` (the multi-frame network with an empty
            cost volume, ManyDepth's) or ``"teacher"``.
    """
    if mode not in MODES:
        raise ValueError(f"predict_frames: argument 'mode' must be one of {MODES}, got {mode!r}")
    device = _device(nets)
    target = image_tensor(target_image)
    size = target.shape[-2:]

    def network_input(image: torch.Tensor) -> torch.Tensor:
        return F.interpolate(
            image[None].to(device), size=(nets.height, nets.width), mode="bilinear",
            align_corners=False, antialias=True,
        ).clamp(0.0, 1.0)  # fmt: skip

    if K_normalized is None:
        if mode == "multi":
            raise ValueError("predict_frames: mode 'multi' needs the intrinsics")
        K_normalized = PLACEHOLDER_K
    K = network_intrinsics(K_normalized, nets.height, nets.width).to(device)
    current = network_input(target)
    if mode == "multi":  # the source matched against the target
        if source_image is None:
            raise ValueError("predict_frames: mode 'multi' needs the source image")
        source = image_tensor(source_image)
        if source.shape != target.shape:
            raise ValueError(
                f"predict_frames: the source image is {source.shape[2]}x{source.shape[1]}, "
                f"the target {target.shape[2]}x{target.shape[1]}: they must be frames of one camera"
            )
        outputs = predict_depth(nets, current, K, {-1: network_input(source)}, mode="multi")
    elif mode == "mono":  # ManyDepth's: zero poses, an empty cost volume
        outputs = predict_depth(nets, current, K, {-1: current}, zero_cost_volume=True)
    else:  # the teacher, predict_depth's "mono"
        outputs = predict_depth(nets, current, K, mode="mono")
    depth = outputs["depth"]
    disp = F.interpolate(1.0 / depth, size=tuple(size), mode="bilinear", align_corners=False)
    return (1.0 / disp)[0, 0].float().cpu().numpy()


def build_parser() -> argparse.ArgumentParser:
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
    add("--mode", choices=MODES, default="multi",
        help="multi: match the source frame; mono: ManyDepth's, an empty cost volume; "
        "teacher: the single-frame teacher")  # fmt: skip
    add("--device", choices=("cpu", "cuda"), default="cpu")
    add("--output_dir", help="where to write (default: the target image's folder)")
    return parser


def _open_image(parser, option: str, path: str) -> Image.Image:
    if not Path(path).is_file():
        parser.error(f"--{option}: no such file '{path}'")
    try:
        with Image.open(path) as picture:
            return picture.convert("RGB")
    except OSError as error:  # PIL's UnidentifiedImageError and truncated files
        parser.error(f"--{option}: cannot read the image '{path}': {error}")


def main(argv=None) -> dict:
    """Runs the command line; returns {"npy": path, "png": path}."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.mode == "multi":
        for option in ("source_image_path", "intrinsics_json_path"):
            if getattr(args, option) is None:
                parser.error(f"--{option} is required with --mode multi")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda was requested but torch sees no CUDA device")
    if not Path(args.model_path).is_dir():
        parser.error(f"--model_path: no such weights folder '{args.model_path}'")
    target = _open_image(parser, "target_image_path", args.target_image_path)
    source = None
    if args.mode == "multi":
        source = _open_image(parser, "source_image_path", args.source_image_path)
        if source.size != target.size:
            parser.error(
                f"--source_image_path: '{args.source_image_path}' is {source.size[0]}x"
                f"{source.size[1]}, the target {target.size[0]}x{target.size[1]}: "
                "give two frames of one camera"
            )
    K = None
    if args.intrinsics_json_path is not None:
        try:
            K = read_intrinsics(args.intrinsics_json_path)
        except ValueError as error:
            parser.error(f"--intrinsics_json_path: {error}")
    output_dir = Path(args.output_dir or Path(args.target_image_path).parent)
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--output_dir: cannot create '{output_dir}': {error}")
    try:
        nets = load_networks(args.model_path, args.device)
    except (FileNotFoundError, ValueError) as error:
        parser.error(f"--model_path: {error}")
    if args.mode in ("multi", "mono") and (nets.depth is None or nets.pose is None):
        parser.error(
            f"--model_path: '{args.model_path}' has no multi-frame network for --mode "
            f"{args.mode}; try --mode teacher"
        )
    if args.mode == "teacher" and nets.teacher is None:
        parser.error(f"--model_path: '{args.model_path}' has no teacher for --mode teacher")

    depth = predict_frames(nets, target, source, K, args.mode)
    stem = Path(args.target_image_path).stem
    paths = {
        "npy": output_dir / f"{stem}_depth_{args.mode}.npy",
        "png": output_dir / f"{stem}_depth_{args.mode}.png",
    }
    np.save(paths["npy"], depth.astype(np.float32))
    Image.fromarray(colorize_depth(depth, cmap="magma")).save(paths["png"])
    for path in paths.values():
        print(path)
    return paths


if __name__ == "__main__":
    main()
