"""`static`: every point held at its query position (the paper's w/o Trace ablation)."""

from __future__ import annotations

import numpy as np

from visaflow_track.base import QuerySession, StreamingTracker


class StaticSession(QuerySession):
    """Points never move; a point is visible from its query frame on."""

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame uint8 (H, W, 3) -> (points float32 (N, 2), visible bool (N,))."""
        self._next_frame(frame)
        self._activate()
        return self._output()


class StaticTracker(StreamingTracker):
    """No temporal tracking: the frame-0 mask is held (ablation "w/o Trace")."""

    name = "static"

    def start(self, frame: np.ndarray, queries: np.ndarray) -> StaticSession:
        """First frame uint8 (H, W, 3), queries (N, 3) (t, x, y) -> a session."""
        return StaticSession(frame, queries)
