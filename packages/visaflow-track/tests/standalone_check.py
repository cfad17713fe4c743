"""Standalone check: visaflow-track alone (core + numpy + OpenCV) tracks a real photo moved by a known warp.

Run in a fresh venv holding only the visaflow-core and visaflow-track wheels: `python standalone_check.py`.
The photo (Grace Hopper, public domain, from matplotlib's sample data, downscaled) is rotated by 8 deg,
scaled by 1.1 and shifted by (10, -6) px over 24 frames; `lk` (created through the plugin registry)
must reach TAP-Vid delta_avg >= 0.8 on the points that stay in the frame. Exits 1 otherwise.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
from visaflow_core import registry
from visaflow_track import sample_points, tapvid_metrics
from visaflow_track.synthetic import affine_motion, warp_points, warp_video

PHOTO = Path(__file__).resolve().parent / "data" / "grace_hopper_256x320.jpg"
FRAMES, MIN_DELTA_AVG = 24, 0.8


def main() -> int:
    image = cv2.imread(str(PHOTO), cv2.IMREAD_COLOR)
    if image is None:
        print(f"FAIL: cannot read {PHOTO}")
        return 1
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    h, w = image.shape[:2]
    matrices = affine_motion(FRAMES, (h, w), translate=(10.0, -6.0), rotate_deg=8.0, scale=1.1)
    video = warp_video(image, matrices)
    interior = np.zeros((1, h, w), bool)
    interior[0, 24:h - 24, 24:w - 24] = True
    queries = sample_points(interior, 400)
    gt = warp_points(queries[:, 1:], matrices)
    keep = ((gt >= 2) & (gt <= np.array([w - 3, h - 3]))).all(axis=(0, 2))  # stays inside every frame
    queries, gt = queries[keep], gt[:, keep]
    tracks = registry.create("tracker", "lk").track(video, queries)
    m = tapvid_metrics(gt, np.ones(gt.shape[:2], bool), tracks.points, tracks.visible)
    print(f"lk on {PHOTO.name} ({w}x{h}), {FRAMES} frames, {len(queries)} points: "
          + ", ".join(f"{k} {v:.3f}" for k, v in m.items() if not k.startswith("jaccard_")))
    if "torch" in sys.modules:
        print("FAIL: the lk path imported torch; visaflow-track must work without it")
        return 1
    if m["delta_avg"] < MIN_DELTA_AVG:
        print(f"FAIL: delta_avg {m['delta_avg']:.3f} < {MIN_DELTA_AVG}")
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
