"""A minimal tracker: every point moves with the frame's global translation (OpenCV phase correlation).

Good for camera pans, useless for independently moving objects: it exists to show the plugin contract.
"""

from __future__ import annotations

import cv2
import numpy as np
from visaflow_core import Tracks
from visaflow_core.contracts import check_queries, check_video


class PhaseCorrelationSession:
    """Streaming state: the previous grey frame and the current points; memory independent of length."""

    def __init__(self, frame: np.ndarray, queries: np.ndarray, min_response: float):
        queries = check_queries(queries)
        if len(queries) == 0 or np.any(queries[:, 0] != 0):
            raise ValueError("phasecorr needs at least one query, all at frame 0 (t == 0)")
        self.prev = self._gray(frame)
        self.window = cv2.createHanningWindow(self.prev.shape[::-1], cv2.CV_32F)  # tapers the borders
        self.points = queries[:, 1:].astype(np.float32)
        self.visible = np.ones(len(queries), bool)
        self.min_response = min_response

    @staticmethod
    def _gray(frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"frames must be uint8 (H, W, 3) RGB, got {frame.dtype} {frame.shape}")
        return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32)

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame uint8 (H, W, 3) -> (points float32 (N, 2), visible bool (N,))."""
        gray = self._gray(frame)
        if gray.shape != self.prev.shape:
            raise ValueError(f"frame size changed from {self.prev.shape} to {gray.shape}")
        (dx, dy), response = cv2.phaseCorrelate(self.prev, gray, self.window)
        if response >= self.min_response:  # a confident shift; otherwise hold the points
            self.points = self.points + np.array([dx, dy], np.float32)
        h, w = gray.shape
        x, y = self.points[:, 0], self.points[:, 1]
        self.visible = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        self.prev = gray
        return self.points.copy(), self.visible.copy()


class PhaseCorrelationTracker:
    """Implements visaflow_core.Tracker: track(video, queries) and start(frame, queries)."""

    def __init__(self, min_response: float = 0.05):
        self.min_response = float(min_response)

    def start(self, frame: np.ndarray, queries: np.ndarray) -> PhaseCorrelationSession:
        """First frame uint8 (H, W, 3), queries (N, 3) with t == 0 -> a session."""
        return PhaseCorrelationSession(frame, queries, self.min_response)

    def track(self, video: np.ndarray, queries: np.ndarray) -> Tracks:
        """video uint8 (T, H, W, 3), queries (N, 3) -> Tracks points (T, N, 2), visible (T, N)."""
        video = check_video(video)
        session = self.start(video[0], queries)
        points, visible = [session.points.copy()], [session.visible.copy()]
        for frame in video[1:]:
            p, v = session.step(frame)
            points.append(p)
            visible.append(v)
        return Tracks(np.stack(points), np.stack(visible), meta={"tracker": "phasecorr"})
