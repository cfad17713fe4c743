"""Drawing tracks on frames (overlay videos for `visaflow track --overlay`)."""

from __future__ import annotations

import cv2
import numpy as np


def point_colors(n: int) -> np.ndarray:
    """uint8 (n, 3) RGB colours, one hue per point index (stable across frames)."""
    hsv = np.stack([np.linspace(0, 179, n, endpoint=False), np.full(n, 220), np.full(n, 255)], 1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def draw_points(frame: np.ndarray, points: np.ndarray, visible: np.ndarray, colors: np.ndarray | None = None,
                radius: int = 2) -> np.ndarray:
    """Copy of frame uint8 (H, W, 3) with points (N, 2): filled dots when visible, rings when not."""
    out = np.ascontiguousarray(frame).copy()
    colors = point_colors(len(points)) if colors is None else colors
    for (x, y), vis, c in zip(points, visible, colors):
        if np.isfinite(x) and np.isfinite(y):
            cv2.circle(out, (round(x), round(y)), radius, tuple(int(v) for v in c),
                       -1 if vis else 1, lineType=cv2.LINE_AA)
    return out
