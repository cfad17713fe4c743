"""Overlay of grounded boxes and masks on the frame (used by `visaflow ground`)."""

from __future__ import annotations

import numpy as np

from visaflow_ground.result import GroundingResult

#: distinct RGB colours, cycled per detection
PALETTE = np.array(
    [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230),
     (210, 245, 60), (250, 190, 212), (0, 128, 128)],
    dtype=np.float32,
)


def overlay(image: np.ndarray, result: GroundingResult, alpha: float = 0.45) -> np.ndarray:
    """image uint8 (H, W, 3) + result -> uint8 (H, W, 3) with masks tinted, boxes outlined and labelled."""
    from PIL import Image, ImageDraw

    out = image.astype(np.float32)
    if result.masks is not None:
        for k, mask in enumerate(result.masks):
            out[mask] = (1 - alpha) * out[mask] + alpha * PALETTE[k % len(PALETTE)]
    canvas = Image.fromarray(out.clip(0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(canvas)
    for k, det in enumerate(result.detections):
        color = tuple(int(c) for c in PALETTE[k % len(PALETTE)])
        x0, y0, x1, y1 = det.box
        draw.rectangle([x0, y0, max(x0, x1 - 1), max(y0, y1 - 1)], outline=color, width=1)
        draw.text((x0 + 2, y0 + 1), f"{det.phrase} {det.score:.2f}", fill=color)
    return np.asarray(canvas)
