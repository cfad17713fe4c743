"""Input validation shared by the trackers: clear errors for bad videos, frames and queries."""

from __future__ import annotations

import numpy as np
from visaflow_core.contracts import check_queries, check_video


def check_track_inputs(video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate video uint8 (T, H, W, 3) with T >= 2 and queries (N, 3) inside it; returns both."""
    video = check_video(video)
    if video.shape[0] < 2:
        raise ValueError(
            f"tracking needs a video of at least 2 frames, got {video.shape[0]}; "
            "for a single image use the query positions themselves"
        )
    return video, check_frame_queries(queries, video.shape[1], video.shape[2], video.shape[0])


def check_frame(frame: np.ndarray, shape: tuple[int, int] | None = None, name: str = "frame") -> np.ndarray:
    """Validate one uint8 (H, W, 3) RGB frame, optionally of a given (H, W)."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        raise TypeError(f"{name} must be uint8 RGB, got dtype {frame.dtype}")
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"{name} must be (H, W, 3) RGB, got shape {frame.shape}")
    if shape is not None and frame.shape[:2] != tuple(shape):
        raise ValueError(f"{name} is {frame.shape[0]}x{frame.shape[1]} but the session started at {shape[0]}x{shape[1]}")
    return frame


def check_frame_queries(queries: np.ndarray, height: int, width: int, num_frames: int | None = None) -> np.ndarray:
    """Validate queries float32 (N, 3) of (t, x, y): N >= 1, integral t, x in [0, W-1], y in [0, H-1]."""
    queries = check_queries(queries, num_frames)
    if len(queries) == 0:
        raise ValueError("queries are empty: pass at least one (t, x, y) row (see visaflow_track.sample_points)")
    t = queries[:, 0]
    if np.any(t != np.round(t)) or np.any(t < 0):
        raise ValueError("query frame indices t must be non-negative integers")
    x, y = queries[:, 1], queries[:, 2]
    outside = (x < 0) | (x > width - 1) | (y < 0) | (y > height - 1)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ValueError(
            f"{int(outside.sum())} of {len(queries)} query points lie outside the {width}x{height} frame "
            f"(x must be in [0, {width - 1}], y in [0, {height - 1}]); first: index {i} = {queries[i].tolist()}"
        )
    return queries
