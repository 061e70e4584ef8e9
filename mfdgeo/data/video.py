"""Video files through PyAV (the optional extra ``mfdgeo[video]``, which brings
its own FFmpeg): frames decoded one at a time (a long video is never held in
memory), the frames a training run needs cached once as PNG files, and an
mp4 writer for ``mfdgeo-predict --video``.

Without PyAV every entry point raises one ``ValueError`` saying which extra
to install, so that a command line ends with that line.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv")
INSTALL_HINT = "install the video extra: pip install 'mfdgeo[video]' (PyAV)"
# The cache's record of a finished decode: the video's size and time stamp
# (a replaced video is decoded again), the stride and the frame count.
CACHE_RECORD = "frames.json"


def require_av():
    """PyAV's module; ValueError naming the extra when it is not installed."""
    try:
        import av
    except ImportError as error:
        raise ValueError(f"reading video files needs PyAV: {INSTALL_HINT} ({error})") from None
    return av


def is_video(path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def _open(path):
    """(container, its first video stream); ValueError naming the file when
    it is missing, is no video, or has no video stream."""
    av = require_av()
    if not Path(path).is_file():
        raise ValueError(f"no such video '{path}'")
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError) as error:
        raise ValueError(f"the decoder cannot open the video '{path}': {error}") from error
    if not container.streams.video:
        container.close()
        raise ValueError(f"the video '{path}' has no video stream")
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"  # FFmpeg's frame threads: decoding is not the bottleneck
    return container, stream


def video_rate(path) -> Fraction:
    """The frames per second of a video (its stream's average rate; 30 when
    the container does not say)."""
    container, stream = _open(path)
    with container:
        rate = stream.average_rate or stream.guessed_rate
    return Fraction(rate) if rate else Fraction(30)


def iter_frames(path, stride: int = 1) -> Iterator[np.ndarray]:
    """Every ``stride``-th frame of a video, from the first, as uint8
    [H, W, 3] RGB, decoded one at a time; ValueError naming the file when a
    frame cannot be decoded."""
    if stride < 1:
        raise ValueError(f"iter_frames: 'stride' must be >= 1, got {stride}")
    av = require_av()
    container, stream = _open(path)
    with container:
        try:
            for index, frame in enumerate(container.decode(stream)):
                if index % stride == 0:
                    yield frame.to_ndarray(format="rgb24")
        except av.FFmpegError as error:
            raise ValueError(f"cannot decode the video '{path}': {error}") from error


def _source_record(path, stride: int) -> dict:
    stat = Path(path).stat()
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "stride": stride}


def cached_frames(path, cache_dir, stride: int = 1, progress: bool = True) -> list[Path]:
    """The PNG files of every ``stride``-th frame of the video ``path``,
    decoded once into ``cache_dir`` (its record names the video's size and
    time stamp: a changed video is decoded again; an interrupted decode
    starts over). The first decode says on stderr where the cache is and
    shows a progress bar. Frames of different sizes: ValueError naming the
    video and the frame."""
    cache_dir = Path(cache_dir)
    record_path = cache_dir / CACHE_RECORD
    wanted = _source_record(path, stride)
    if record_path.is_file():
        try:
            record = json.loads(record_path.read_text())
        except (OSError, json.JSONDecodeError):
            record = {}
        if {key: record.get(key) for key in wanted} == wanted:
            return [cache_dir / name for name in record["files"]]
    if cache_dir.exists():
        shutil.rmtree(cache_dir)
    cache_dir.mkdir(parents=True)
    print(f"decoding '{path}' (every frame)" if stride == 1 else
          f"decoding '{path}' (every {stride}th frame)", f"into the cache {cache_dir}",
          file=sys.stderr)  # fmt: skip
    files, size = [], None
    frames = tqdm(iter_frames(path, stride), desc=f"decoding {Path(path).name}", unit="frame",
                  disable=not progress, file=sys.stderr)  # fmt: skip
    for index, frame in enumerate(frames):
        if size is None:
            size = frame.shape[:2]
        elif frame.shape[:2] != size:
            raise ValueError(
                f"the video '{path}' changes its frame size at frame {index * stride}: "
                f"{frame.shape[1]} x {frame.shape[0]}, was {size[1]} x {size[0]}"
            )
        name = f"{index:06d}.png"
        # compress_level 1: the cache is written once and read often; a
        # higher level saves a little disk for several times the time.
        Image.fromarray(frame).save(cache_dir / name, compress_level=1)
        files.append(name)
    if not files:
        raise ValueError(f"the video '{path}' has no frames the decoder can read")
    record_path.write_text(json.dumps({**wanted, "files": files}))
    return [cache_dir / name for name in files]


class Mp4Writer:
    """Writes uint8 [H, W, 3] RGB frames into an H.264 mp4 (yuv420p: odd
    sizes are padded by one edge pixel) at ``rate`` frames per second.
    A context manager; the file is complete once it is closed."""

    def __init__(self, path, rate=30, crf: int = 20):
        av = require_av()
        self.path = Path(path)
        try:
            self.container = av.open(str(path), mode="w")
        except (av.FFmpegError, OSError) as error:
            raise ValueError(f"cannot write the video '{path}': {error}") from error
        self.stream = self.container.add_stream(
            "libx264", rate=Fraction(rate).limit_denominator(1001)
        )
        self.stream.pix_fmt = "yuv420p"
        self.stream.options = {"crf": str(crf), "preset": "veryfast"}
        self.av, self.size = av, None

    def write(self, frame: np.ndarray) -> None:
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"Mp4Writer.write: expected uint8 [H, W, 3], got {frame.dtype} "
                             f"{list(frame.shape)}")  # fmt: skip
        pad = ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0))
        frame = np.pad(frame, pad, mode="edge") if any(p[1] for p in pad[:2]) else frame
        if self.size is None:
            self.size = frame.shape[:2]
            self.stream.height, self.stream.width = self.size
        elif frame.shape[:2] != self.size:
            raise ValueError(f"Mp4Writer.write: frames must keep one size, {list(self.size)}, "
                             f"got {list(frame.shape[:2])}")  # fmt: skip
        video_frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        for packet in self.stream.encode(video_frame):
            self.container.mux(packet)

    def close(self) -> None:
        if self.container is None:
            return
        if self.size is not None:
            for packet in self.stream.encode():  # flush the encoder's delayed frames
                self.container.mux(packet)
        self.container.close()
        self.container = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def remove_partial(path) -> None:
    """Removes a file that a failed write left behind."""
    try:
        os.remove(path)
    except FileNotFoundError:
        pass
