"""Depth of a whole video (``mfdgeo-predict --video IN --out OUT.mp4``): the
model loaded once, the frames decoded one at a time, each matched against
the one before it (the first against a black frame, as ManyDepth fills a
missing neighbour), and the colourised depth written beside the frame into
an H.264 mp4; optionally each frame's raw disparity as ``.npy``.

Wide frames (at least twice as wide as high, KITTI's 3.3 : 1 among them)
are stacked above their depth, others put side by side, so that the video
stays near the frame's aspect. The depth is coloured as Monodepth2 colours
it (:func:`mfdgeo.engine.drawing.colorize_depth`, each frame normalised on
its own).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mfdgeo.data.video import Mp4Writer, iter_frames, remove_partial, video_rate
from mfdgeo.engine.drawing import colorize_depth
from mfdgeo.engine.networks import Networks
from mfdgeo.tasks.prediction import predict_outputs

# The parts of a frame's time that predict_video reports.
PARTS = ("decode", "predict", "draw", "encode")


def depth_panel(frame: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] frame and its [H, W] depth -> the frame with the
    coloured depth below it (wide frames) or beside it."""
    coloured = colorize_depth(depth, cmap="magma")
    axis = 0 if frame.shape[1] >= 2 * frame.shape[0] else 1
    return np.concatenate([frame, coloured], axis=axis)


def predict_video(
    nets: Networks,
    video,
    out,
    K_normalized,
    mode: str = "multi_frame",
    *,
    keep_aspect: bool = False,
    npy_dir=None,
    depth_dir=None,
    depth_scale=None,
    progress: bool = True,
) -> dict:
    """Writes the depth video of ``video`` into ``out`` (an .mp4 at the
    video's frame rate) and, with ``npy_dir``, each frame's disparity as
    ``<npy_dir>/<index:06d>.npy`` (:func:`predict_outputs`' "disp", float32
    [1, 1, h, w]) and, with ``depth_dir``, its depth (float32 [H, W] at the
    frame's size). ``depth_scale(outputs)``, when given, scales
    ``outputs["depth"]`` (the metric scale from the camera's height,
    :class:`mfdgeo.tasks.prediction.CameraHeightScaler`) and returns the
    factor, or None where it left it as it was.

    Returns {"frames": n, "seconds": wall time, "fps": n / seconds,
    "seconds_by_part": {decode, predict, draw, encode}, "out": path,
    "npy_dir": path or None, "scales": [factor or None per frame] when
    ``depth_scale`` is given}. A partly written ``out`` is removed when it fails."""
    out = Path(out)
    rate = video_rate(video)
    for folder in (npy_dir, depth_dir):
        if folder is not None:
            Path(folder).mkdir(parents=True, exist_ok=True)
    seconds = dict.fromkeys(PARTS, 0.0)
    scales, count, previous = [], 0, None
    start = time.perf_counter()
    frames = iter_frames(video)
    bar = tqdm(desc="predict", unit="frame", disable=not progress)
    try:
        with Mp4Writer(out, rate) as writer:
            while True:
                tick = time.perf_counter()
                frame = next(frames, None)
                seconds["decode"] += time.perf_counter() - tick
                if frame is None:
                    break
                tick = time.perf_counter()
                source = np.zeros_like(frame) if previous is None else previous
                outputs = predict_outputs(nets, frame, source, K_normalized, mode, keep_aspect)
                if npy_dir is not None:
                    np.save(Path(npy_dir) / f"{count:06d}.npy", outputs["disp"])
                if depth_scale is not None:
                    scales.append(depth_scale(outputs))
                if depth_dir is not None:
                    np.save(Path(depth_dir) / f"{count:06d}.npy", outputs["depth"])
                seconds["predict"] += time.perf_counter() - tick
                tick = time.perf_counter()
                panel = depth_panel(frame, outputs["depth"])
                seconds["draw"] += time.perf_counter() - tick
                tick = time.perf_counter()
                writer.write(panel)
                seconds["encode"] += time.perf_counter() - tick
                previous, count = frame, count + 1
                bar.update()
            tick = time.perf_counter()
        seconds["encode"] += time.perf_counter() - tick  # the encoder's flush on close
        if not count:
            raise ValueError(f"the video '{video}' has no frames the decoder can read")
    except BaseException:
        remove_partial(out)
        raise
    finally:
        bar.close()
    wall = time.perf_counter() - start
    result = {
        "frames": count,
        "seconds": wall,
        "fps": count / wall if wall > 0 else 0.0,
        "seconds_by_part": seconds,
        "out": str(out),
        "npy_dir": None if npy_dir is None else str(npy_dir),
        "depth_dir": None if depth_dir is None else str(depth_dir),
    }
    if depth_scale is not None:
        result["scales"] = scales
    return result
