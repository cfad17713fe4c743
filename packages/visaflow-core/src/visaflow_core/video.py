"""Video read/write through PyAV (mp4 and webm), streaming frame by frame.

Frames are uint8 (H, W, 3) RGB; a clip is uint8 (T, H, W, 3).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Self

import numpy as np

from visaflow_core.contracts import check_video

#: container suffix -> (codec, pixel format)
CODECS = {".mp4": ("libx264", "yuv420p"), ".webm": ("libvpx-vp9", "yuv420p")}


class VideoError(IOError):
    """A video is missing, unreadable or corrupt."""


def iter_frames(path: str | os.PathLike, stride: int = 1, max_frames: int | None = None) -> Iterator[np.ndarray]:
    """Yield every `stride`-th decoded frame of `path` as uint8 (H, W, 3) RGB, at most `max_frames`."""
    import av

    path = Path(path)
    if not path.is_file():
        raise VideoError(f"video not found: {path}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    try:
        container = av.open(str(path))
    except Exception as exc:
        raise VideoError(f"cannot open video {path}: {exc}") from exc
    with container:
        if not container.streams.video:
            raise VideoError(f"{path} has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        yielded = 0
        try:
            for index, frame in enumerate(container.decode(stream)):
                if index % stride:
                    continue
                yield frame.to_ndarray(format="rgb24")
                yielded += 1
                if max_frames is not None and yielded >= max_frames:
                    return
        except av.error.FFmpegError as exc:
            raise VideoError(f"corrupt video {path}: {exc}") from exc


def read_video(path: str | os.PathLike, stride: int = 1, max_frames: int | None = None) -> np.ndarray:
    """Decode `path` into uint8 (T, H, W, 3) RGB; raises VideoError when nothing decodes."""
    frames = list(iter_frames(path, stride=stride, max_frames=max_frames))
    if not frames:
        raise VideoError(f"no frames decoded from {path}")
    return np.stack(frames)


def video_info(path: str | os.PathLike) -> dict:
    """Container metadata: frames (may be 0 when unknown), fps, width, height, codec."""
    import av

    path = Path(path)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            return {
                "frames": int(stream.frames or 0),
                "fps": float(stream.average_rate or 0),
                "width": stream.codec_context.width,
                "height": stream.codec_context.height,
                "codec": stream.codec_context.name,
            }
    except Exception as exc:
        raise VideoError(f"cannot read video metadata of {path}: {exc}") from exc


class VideoWriter:
    """Streaming writer: `with VideoWriter(path, fps) as w: w.write(frame)`.

    Codec by suffix (.mp4 H.264, .webm VP9); odd sizes are padded to even by one black pixel.
    The file is written to `path.partial` and renamed on close, so a crash never leaves a torn video.
    """

    def __init__(self, path: str | os.PathLike, fps: float = 30.0, quality: int = 23):
        self.path = Path(path)
        if self.path.suffix not in CODECS:
            raise ValueError(f"unsupported video suffix {self.path.suffix!r}; use one of {sorted(CODECS)}")
        self.fps = fps
        self.quality = quality
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._container = None
        self._stream = None

    def _open(self, height: int, width: int) -> None:
        from fractions import Fraction

        import av

        self.path.parent.mkdir(parents=True, exist_ok=True)
        codec, pix_fmt = CODECS[self.path.suffix]
        self._container = av.open(str(self._tmp), mode="w", format=self.path.suffix[1:])
        stream = self._container.add_stream(codec, rate=Fraction(self.fps).limit_denominator(1000))
        stream.width, stream.height = width + width % 2, height + height % 2
        stream.pix_fmt = pix_fmt
        stream.options = {"crf": str(self.quality)} if codec == "libx264" else {"crf": "32", "b": "0", "deadline": "realtime", "cpu-used": "8"}
        self._stream = stream

    def write(self, frame: np.ndarray) -> None:
        """Append one uint8 (H, W, 3) RGB frame."""
        import av

        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"frames must be uint8 (H, W, 3), got {frame.dtype} {frame.shape}")
        if self._container is None:
            self._open(*frame.shape[:2])
        h, w = self._stream.height, self._stream.width
        if frame.shape[:2] != (h, w):
            padded = np.zeros((h, w, 3), np.uint8)
            padded[: frame.shape[0], : frame.shape[1]] = frame[:h, :w]
            frame = padded
        for packet in self._stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
            self._container.mux(packet)

    def close(self) -> None:
        if self._container is None:
            return
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        self._container = None
        os.replace(self._tmp, self.path)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._container is not None:
            self._container.close()
            self._container = None
            self._tmp.unlink(missing_ok=True)


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float = 30.0) -> Path:
    """Write uint8 (T, H, W, 3) RGB frames to an .mp4 or .webm file; returns the path."""
    frames = check_video(frames, "frames")
    with VideoWriter(path, fps=fps) as writer:
        for frame in frames:
            writer.write(frame)
    return Path(path)
