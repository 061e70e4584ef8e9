"""Depth of your own frames with trained weights, ManyDepth's ``test_simple.py``
with this project's networks: the library behind ``python -m mfdgeo.cli.predict``.

Both frames are resized to the resolution the network was trained at,
bilinearly with antialiasing, and the intrinsics are ManyDepth's *normalised*
3 x 3 matrix (``[[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]]``), scaled to
the network's resolution. The depth comes back at the image's own size,
upsampled as ManyDepth upsamples its disparity (bilinearly, in inverse depth).

An image of another aspect ratio than the network's is stretched to fit, as
ManyDepth does; ``keep_aspect=True`` instead scales it to fit inside the
network's frame and pads the rest (edge pixels repeated, the image centred;
the intrinsics follow), and the outputs are cropped back to the image and
resized to its size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from mfdgeo.data.kitti import as_rgb
from mfdgeo.engine.drawing import colorize_depth
from mfdgeo.engine.networks import Networks, batch_depth

ASPECT_TOLERANCE = 0.01  # relative difference of width / height that goes unremarked

# The modes of predict_frames (mfdgeo.engine.networks' names): the cost volume
# against the source frame, an empty one (zero poses), the teacher.
FRAME_MODES = ("multi_frame", "zero_cost_volume", "teacher")
# Where the intrinsics do not matter (an empty cost volume, the teacher):
# ManyDepth's normalised KITTI intrinsics stand in for the absent file.
PLACEHOLDER_K = ((0.58, 0.0, 0.5), (0.0, 1.92, 0.5), (0.0, 0.0, 1.0))


def open_image(path) -> Image.Image:
    """An image file as 8-bit RGB (:func:`as_rgb`); ValueError saying what is
    wrong with it."""
    if not Path(path).is_file():
        raise ValueError(f"no such file '{path}'")
    try:
        with Image.open(path) as picture:
            return as_rgb(picture)
    except OSError as error:  # PIL's UnidentifiedImageError and truncated files
        raise ValueError(f"cannot read the image '{path}': {error}") from error


def image_tensor(image) -> torch.Tensor:
    """An image as float [3, H, W] in [0, 1]: a path or PIL image (converted
    to RGB), a uint8 [H, W, 3] array, or a float [3, H, W] tensor."""
    if isinstance(image, (str, Path)):
        image = open_image(image)
    if isinstance(image, Image.Image):
        image = np.asarray(as_rgb(image))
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


def _device(nets: Networks) -> torch.device:
    return next(next(iter(nets.modules().values())).parameters()).device


def aspect_mismatch(height: int, width: int, nets: Networks) -> str | None:
    """None when an image of ``height`` x ``width`` has the network's aspect
    ratio (within ASPECT_TOLERANCE), else a line saying how they differ."""
    ratio, network = width / height, nets.width / nets.height
    if abs(ratio / network - 1.0) <= ASPECT_TOLERANCE:
        return None
    return (
        f"the image is {width}x{height} ({ratio:.2f}:1), the network takes "
        f"{nets.width}x{nets.height} ({network:.2f}:1)"
    )


def fit_layout(height: int, width: int, nets: Networks, keep_aspect: bool) -> dict:
    """Where an image of ``height`` x ``width`` lies in the network's frame:
    {"top", "left", "height", "width"} in network pixels. Without
    ``keep_aspect`` it fills the frame (stretched); with it, it is scaled by
    one factor to fit inside and centred (the rest is padding)."""
    if not keep_aspect:
        return {"top": 0, "left": 0, "height": nets.height, "width": nets.width}
    scale = min(nets.height / height, nets.width / width)
    h = min(nets.height, max(1, round(height * scale)))
    w = min(nets.width, max(1, round(width * scale)))
    return {"top": (nets.height - h) // 2, "left": (nets.width - w) // 2, "height": h, "width": w}


def layout_intrinsics(K_normalized, layout: dict) -> torch.Tensor:
    """Normalised 3 x 3 intrinsics -> [1, 4, 4] in the network's pixels for an
    image placed as ``layout`` says (scaled to its size, shifted by its offset)."""
    K = network_intrinsics(K_normalized, layout["height"], layout["width"])
    K[0, 0, 2] += layout["left"]
    K[0, 1, 2] += layout["top"]
    return K


def _crop(x: torch.Tensor, layout: dict) -> torch.Tensor:
    top, left = layout["top"], layout["left"]
    return x[..., top : top + layout["height"], left : left + layout["width"]]


@torch.no_grad()
def predict_outputs(
    nets: Networks,
    target_image,
    source_image,
    K_normalized,
    mode="multi_frame",
    keep_aspect: bool = False,
) -> dict:
    """What ManyDepth's ``test_simple.py`` computes for ``target_image``, as numpy:

    - "depth": float32 [H, W] depth at the image's size;
    - "disp": float32 [1, 1, h, w], the network's sigmoid disparity (Monodepth2's
      ``("disp", 0)``, which ``disp_to_depth`` maps to depth) at the network's
      resolution, what ManyDepth saves as ``<name>_disp_<mode>.npy``; with
      ``keep_aspect``, cropped to the image and resized to [1, 1, H, W];
    - "lowest_cost": float32 [h/4, w/4], the cost volume's lowest-cost depth
      (ManyDepth's ``costvol_min``; with ``keep_aspect`` [H, W], nearest), None
      in mode ``teacher``.

    Arguments as :func:`predict_frames`; ``keep_aspect``: see the module.
    """
    if mode not in FRAME_MODES:
        raise ValueError(
            f"predict_frames: argument 'mode' must be one of {FRAME_MODES}, got {mode!r}"
        )
    device = _device(nets)
    target = image_tensor(target_image)
    size = tuple(target.shape[-2:])
    layout = fit_layout(*size, nets, keep_aspect)

    def network_input(image: torch.Tensor) -> torch.Tensor:
        image = F.interpolate(
            image[None].to(device),
            size=(layout["height"], layout["width"]),
            mode="bilinear",
            align_corners=False,
            antialias=True,
        ).clamp(0.0, 1.0)
        pad_bottom = nets.height - layout["height"] - layout["top"]
        pad_right = nets.width - layout["width"] - layout["left"]
        if layout["top"] or layout["left"] or pad_bottom or pad_right:
            pads = (layout["left"], pad_right, layout["top"], pad_bottom)
            image = F.pad(image, pads, mode="replicate")
        return image

    if K_normalized is None:
        if mode == "multi_frame":
            raise ValueError("predict_frames: mode 'multi_frame' needs the intrinsics")
        K_normalized = PLACEHOLDER_K
    K = layout_intrinsics(K_normalized, layout).to(device)
    current = network_input(target)
    source = current  # the empty cost volume matches the target against itself, as ManyDepth
    if mode == "multi_frame":
        if source_image is None:
            raise ValueError("predict_frames: mode 'multi_frame' needs the source image")
        frame = image_tensor(source_image)
        if frame.shape != target.shape:
            raise ValueError(
                f"predict_frames: the source image is {frame.shape[2]}x{frame.shape[1]}, "
                f"the target {target.shape[2]}x{target.shape[1]}: they must be frames of one camera"
            )
        source = network_input(frame)
    batch = {("color", 0, 0): current, ("color", -1, 0): source, ("K", 0): K}
    result = batch_depth(nets, batch, mode, device=device)
    inverse = _crop(1.0 / result["depth"], layout)  # Monodepth2's scaled disparity
    disp = _crop(result["disp"], layout)  # the sigmoid output, bit for bit
    upsampled = F.interpolate(inverse, size=size, mode="bilinear", align_corners=False)
    if keep_aspect:
        disp = F.interpolate(disp, size=size, mode="bilinear", align_corners=False)
    lowest = result.get("lowest_cost")
    if lowest is not None and keep_aspect:
        lowest = F.interpolate(lowest, size=(nets.height, nets.width), mode="nearest")
        lowest = F.interpolate(_crop(lowest, layout), size=size, mode="nearest")
    return {
        "depth": (1.0 / upsampled)[0, 0].float().cpu().numpy(),
        "disp": disp.float().cpu().numpy(),
        "lowest_cost": None if lowest is None else lowest[0, 0].float().cpu().numpy(),
    }


def predict_frames(
    nets: Networks, target_image, source_image, K_normalized, mode="multi_frame", keep_aspect=False
):
    """Depth of ``target_image`` at its own size, float32 [H, W] numpy.

    Args:
        nets: networks in eval mode (``mfdgeo.engine.checkpoint.load_networks``);
            the images go to their device.
        target_image, source_image: paths, PIL images, uint8 [H, W, 3]
            arrays or float [3, H, W] tensors in [0, 1]; the source is the
            frame before the target, of the same size (None in modes
            ``zero_cost_volume`` and ``teacher``, which do not use it).
        K_normalized: the target's 3 x 3 intrinsics, normalised by the image
            size (ManyDepth's JSON); None in modes ``zero_cost_volume`` and
            ``teacher``.
        mode: one of FRAME_MODES: ``"multi_frame"``, ``"zero_cost_volume"``
            (the multi-frame network with an empty cost volume: ManyDepth's
            ``--mode mono``) or ``"teacher"``.
        keep_aspect: pad to the network's aspect ratio instead of stretching.
    """
    return predict_outputs(nets, target_image, source_image, K_normalized, mode, keep_aspect)[
        "depth"
    ]


def write_outputs(outputs: dict, output_dir, stem: str, name: str, save_depth=False) -> dict:
    """Writes ManyDepth's ``test_simple.py`` files to ``output_dir``, named after
    the image ``stem`` and the mode ``name``; returns {kind: path}:

    - "disp_npy": ``<stem>_disp_<name>.npy``, :func:`predict_outputs`' "disp";
    - "disp_jpeg": ``<stem>_disp_<name>.jpeg``, the disparity at the image's
      size through magma, normalised from its minimum to its 95th percentile;
    - "costvol_min_jpeg": ``<stem>_costvol_min_<name>.jpeg``, the cost volume's
      lowest-cost depth (not its inverse, as ManyDepth shows it) normalised
      the same way, when the mode has a cost volume;
    - with ``save_depth``, "depth_npy" and "depth_png": :func:`write_depth`'s.
    """
    output_dir = Path(output_dir)
    paths = {
        "disp_npy": output_dir / f"{stem}_disp_{name}.npy",
        "disp_jpeg": output_dir / f"{stem}_disp_{name}.jpeg",
    }
    np.save(paths["disp_npy"], outputs["disp"].astype(np.float32))
    # colorize_depth colours 1 / depth from its minimum to its 95th percentile:
    # the scaled disparity, an increasing affine map of the sigmoid one, has
    # the colours of ManyDepth's sigmoid disparity.
    Image.fromarray(colorize_depth(outputs["depth"], cmap="magma")).save(paths["disp_jpeg"])
    if outputs.get("lowest_cost") is not None:
        paths["costvol_min_jpeg"] = output_dir / f"{stem}_costvol_min_{name}.jpeg"
        with np.errstate(divide="ignore"):  # a depth of 0 is black, as no depth
            inverse = 1.0 / outputs["lowest_cost"].astype(np.float64)
        Image.fromarray(colorize_depth(inverse, cmap="magma")).save(paths["costvol_min_jpeg"])
    if save_depth:
        depth_paths = write_depth(outputs["depth"], output_dir, stem, name)
        paths.update({"depth_npy": depth_paths["npy"], "depth_png": depth_paths["png"]})
    return paths


def write_depth(depth: np.ndarray, output_dir, stem: str, name: str) -> dict:
    """Writes ``<stem>_depth_<name>.npy`` (float32 [H, W]) and ``.png`` (the
    depth coloured as Monodepth2 shows it, magma) to ``output_dir``; returns
    {"npy": path, "png": path}."""
    output_dir = Path(output_dir)
    paths = {
        "npy": output_dir / f"{stem}_depth_{name}.npy",
        "png": output_dir / f"{stem}_depth_{name}.png",
    }
    np.save(paths["npy"], depth.astype(np.float32))
    Image.fromarray(colorize_depth(depth, cmap="magma")).save(paths["png"])
    return paths


class CameraHeightScaler:
    """Metric depth for ``mfdgeo-predict --camera_height``: each frame's
    depth scaled so that the road plane fitted to it lies ``camera_height``
    metres below the camera (:func:`mfdgeo.tasks.metric_scale.camera_height_scale`).
    The plane is fitted at no more than the network's resolution (the depth
    resized nearest, the normalised intrinsics scaled to it), which holds
    what the network saw. Through a sequence the previous frame's plane
    stands in where a frame shows no road; before any road is seen the
    depth stays in the network's unit. Call it with :func:`predict_outputs`'
    dict; it returns the factor applied to ``outputs["depth"]`` (in place),
    or None."""

    def __init__(self, camera_height: float, K_normalized, height: int, width: int):
        self.camera_height, self.K_normalized = camera_height, K_normalized
        self.height, self.width = height, width
        self.previous = None
        self.scales: list[float | None] = []
        self.fallbacks = 0  # frames scaled by the previous frame's plane

    def __call__(self, outputs: dict) -> float | None:
        from mfdgeo.tasks.metric_scale import camera_height_scale

        depth = torch.from_numpy(outputs["depth"])[None, None]
        h, w = min(self.height, depth.shape[-2]), min(self.width, depth.shape[-1])
        depth = F.interpolate(depth, size=(h, w), mode="nearest")
        K = network_intrinsics(self.K_normalized, h, w)
        [(scale, plane)] = camera_height_scale(depth, K, self.camera_height, fallback=self.previous)
        self.previous = plane
        self.fallbacks += plane.source == "fallback" and scale is not None
        self.scales.append(scale)
        if scale is not None:
            outputs["depth"] = outputs["depth"] * np.float32(scale)
        return scale

    def summary(self) -> str:
        """One line: the scales' median, and the frames without a road."""
        found = [s for s in self.scales if s is not None]
        unscaled = len(self.scales) - len(found)
        text = f"--camera_height {self.camera_height:g} m: "
        if found:
            text += f"scale x{float(np.median(found)):.4g} (median of {len(found)} frames)"
        else:
            text += "no road plane found: the depth is in the network's unit"
        if self.fallbacks:
            text += f"; {self.fallbacks} frames without a road took the previous frame's plane"
        if unscaled and found:
            text += f"; {unscaled} frames before the first road left unscaled"
        return text
