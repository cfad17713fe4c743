"""Shared tracker machinery: offline tracking is the streaming session run over the clip."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from visaflow_core.contracts import Tracks

from visaflow_track._checks import check_frame, check_frame_queries, check_track_inputs


class QuerySession:
    """Bookkeeping every streaming session shares: frame checks, the clock and queries with t > 0.

    A query (t, x, y) with t > 0 is inactive until frame t arrives: before that it is reported at its
    query position with visible False; at frame t it appears there with visible True.
    Attributes points float32 (N, 2) and visible bool (N,) hold the estimate for the latest frame.
    """

    def __init__(self, frame: np.ndarray, queries: np.ndarray):
        frame = check_frame(frame, name="first frame")
        self.shape = frame.shape[:2]
        queries = check_frame_queries(queries, *self.shape)
        self.t = 0
        self.start_frames = queries[:, 0].astype(np.int64)
        self.query_xy = queries[:, 1:].astype(np.float32)
        self.points = self.query_xy.copy()
        self.active = self.start_frames == 0
        self.visible = self.active.copy()

    def _next_frame(self, frame: np.ndarray) -> np.ndarray:
        frame = check_frame(frame, self.shape)
        self.t += 1
        return frame

    def _activate(self) -> None:
        """Switch on the queries whose start frame is the current one."""
        new = self.start_frames == self.t
        if new.any():
            self.points[new] = self.query_xy[new]
            self.visible[new] = True
            self.active[new] = True

    def _output(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.copy(), self.visible.copy()


class StreamingTracker(ABC):
    """Base of trackers whose offline `track` replays the streaming session, so the two agree exactly."""

    name = "tracker"

    @abstractmethod
    def start(self, frame: np.ndarray, queries: np.ndarray) -> QuerySession:
        """First frame uint8 (H, W, 3), queries (N, 3) (t, x, y) -> a session with .step(frame)."""

    def _meta(self, session: QuerySession) -> dict[str, Any]:
        return {"tracker": self.name}

    def track(self, video: np.ndarray, queries: np.ndarray) -> Tracks:
        """video uint8 (T, H, W, 3), queries float32 (N, 3) (t, x, y) -> Tracks points (T, N, 2), visible (T, N)."""
        video, queries = check_track_inputs(video, queries)
        session = self.start(video[0], queries)
        points = np.empty((len(video), len(queries), 2), np.float32)
        visible = np.empty((len(video), len(queries)), bool)
        points[0], visible[0] = session.points, session.visible
        for t in range(1, len(video)):
            points[t], visible[t] = session.step(video[t])
        return Tracks(points, visible, meta=self._meta(session))
