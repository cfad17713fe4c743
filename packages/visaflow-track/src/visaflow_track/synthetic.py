"""Videos with known motion and ground-truth tracks, for tests, benchmarks and the standalone check."""

from __future__ import annotations

import cv2
import numpy as np


def random_texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """uint8 (H, W, 3) multi-scale smoothed noise: texture at every scale, no repeating pattern."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((height, width, 3), np.float32)
    for sigma, weight in ((1.0, 1.0), (3.0, 1.0), (8.0, 0.7)):
        noise = rng.standard_normal((height, width, 3)).astype(np.float32)
        noise = cv2.GaussianBlur(noise, (0, 0), sigma)
        acc += weight * noise / (noise.std() + 1e-6)
    acc = (acc - acc.mean()) / (acc.std() + 1e-6)
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


def affine_motion(num_frames: int, size: tuple[int, int], translate: tuple[float, float] = (0.0, 0.0),
                  rotate_deg: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """Affine matrices float64 (T, 2, 3) moving frame 0 linearly to `translate` px, `rotate_deg` about
    the image centre and `scale` at the last frame (matrix t maps frame-0 pixels to frame-t pixels)."""
    h, w = size
    center = ((w - 1) / 2, (h - 1) / 2)
    mats = []
    for t in range(num_frames):
        a = t / max(num_frames - 1, 1)
        m = cv2.getRotationMatrix2D(center, rotate_deg * a, 1.0 + (scale - 1.0) * a)
        m[:, 2] += np.array(translate) * a
        mats.append(m)
    return np.stack(mats)


def warp_video(image: np.ndarray, matrices: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """Warp image uint8 (H0, W0, 3) by each matrix (T, 2, 3) -> video uint8 (T, H, W, 3) (size (H, W))."""
    h, w = size if size is not None else image.shape[:2]
    return np.stack([cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                     for m in matrices])


def warp_points(xy: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """Frame-0 points (N, 2) (x, y) -> ground-truth tracks float32 (T, N, 2) under matrices (T, 2, 3)."""
    xy1 = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return np.einsum("tij,nj->tni", matrices, xy1).astype(np.float32)


def moving_occluder(video: np.ndarray, gt_points: np.ndarray, box: tuple[int, int], start: tuple[float, float],
                    velocity: tuple[float, float], seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Paste a textured (bh, bw) box moving from `start` (x, y) by `velocity` px/frame over the video.

    Returns (video uint8 (T, H, W, 3), gt_visible bool (T, N)): a point is occluded inside the box.
    """
    video = video.copy()
    bh, bw = box
    patch = random_texture(bh, bw, seed=seed)
    t_, h, w = video.shape[:3]
    visible = np.ones(gt_points.shape[:2], bool)
    for t in range(t_):
        x0, y0 = round(start[0] + velocity[0] * t), round(start[1] + velocity[1] * t)
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + bw, w), min(y0 + bh, h)
        if xa < xb and ya < yb:
            video[t, ya:yb, xa:xb] = patch[ya - y0:yb - y0, xa - x0:xb - x0]
        px, py = gt_points[t, :, 0], gt_points[t, :, 1]
        visible[t] = ~((px >= x0 - 0.5) & (px <= x0 + bw - 0.5) & (py >= y0 - 0.5) & (py <= y0 + bh - 0.5))
    return video, visible
