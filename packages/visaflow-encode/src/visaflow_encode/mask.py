"""ViSA-Flow Eq. 1 (amplification mask) and Eq. 2 (modulation), fast paths and naive references.

Eq. 1: M_t(x, y) = max over visible points p of 1(||(x, y) - p||_2 <= r), with pixel centres at
integer coordinates (pixel column x, row y) and points (x, y) in the same pixel units.
Eq. 2: o_t * (1 + alpha * M_t) on uint8 RGB frames, computed in float32 and clipped to [0, 255]
(saturation rule: an amplified channel that would exceed 255 becomes exactly 255).

The fast paths give the same output as the naive definitions bit for bit: the mask tests exactly the
same float64 inequality, but only on a small window around each point (vectorised over all points
of all frames); the modulation multiplies only the masked pixels, by the same float32 factor.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np


def _check_tracks(points: np.ndarray, visible: np.ndarray, size: tuple[int, int], radius: float):
    points = np.asarray(points, dtype=np.float32)
    visible = np.asarray(visible, dtype=bool)
    if points.ndim != 3 or points.shape[-1] != 2:
        raise ValueError(f"points must be float (T, N, 2) as (x, y) px, got shape {points.shape}")
    if visible.shape != points.shape[:2]:
        raise ValueError(f"visible must be bool (T, N) = {points.shape[:2]}, got {visible.shape}")
    if len(size) != 2 or int(size[0]) < 1 or int(size[1]) < 1:
        raise ValueError(f"size must be (H, W) with H, W >= 1, got {size}")
    radius = float(radius)
    if not math.isfinite(radius) or radius < 0:
        raise ValueError(f"radius must be a finite number >= 0 (pixels), got {radius}")
    if not np.isfinite(points[visible]).all():
        raise ValueError("visible points contain NaN or inf; mark such points invisible instead")
    return points, visible, (int(size[0]), int(size[1])), radius


def amplification_mask(points: np.ndarray, visible: np.ndarray, size: tuple[int, int], radius: float,
                       dtype: type = np.float32) -> np.ndarray:
    """Eq. 1. points float32 (T, N, 2) (x, y) px, visible bool (T, N), size (H, W) -> M float32 (T, H, W) in {0, 1}
    (dtype=bool: the same pixels as a bool mask, which `modulate` takes without a conversion).

    Invisible points are ignored; points off the image light the part of their disk inside it.
    """
    points, visible, (h, w), radius = _check_tracks(points, visible, size, radius)
    t_count = points.shape[0]
    t_idx, n_idx = np.nonzero(visible)
    # A window of k pixels per axis starting one pixel before floor(p - r) covers every pixel centre
    # within r of p (floor(a) + floor(2r) + 1 >= floor(a + 2r)), with a pixel of margin each side.
    k = math.floor(2.0 * radius) + 4
    hp, wp = h + 2 * k, w + 2 * k  # a k-pixel border takes the parts of windows that fall off the image
    buffer = np.zeros(t_count * hp * wp, dtype=bool)
    if len(t_idx):
        p = points[t_idx, n_idx].astype(np.float64)  # (P, 2)
        start = np.floor(p - radius).astype(np.int64) - 1  # (P, 2) window origin (x, y)
        keep = (start[:, 0] + k > 0) & (start[:, 0] < w) & (start[:, 1] + k > 0) & (start[:, 1] < h)
        t_idx, p, start = t_idx[keep], p[keep], start[keep]
        offsets = np.arange(k)
        xs = start[:, 0:1] + offsets  # (P, k) pixel columns
        ys = start[:, 1:2] + offsets  # (P, k) pixel rows
        dx2 = (xs.astype(np.float64) - p[:, 0:1]) ** 2
        dy2 = (ys.astype(np.float64) - p[:, 1:2]) ** 2
        inside = (dy2[:, :, None] + dx2[:, None, :]) <= radius * radius  # (P, k, k): [point, row, column]
        rows = (t_idx[:, None] * hp + ys + k) * wp  # (P, k)
        flat = rows[:, :, None] + (xs + k)[:, None, :]
        buffer[flat[inside]] = True
    return buffer.reshape(t_count, hp, wp)[:, k: k + h, k: k + w].astype(dtype)


def amplification_mask_naive(points: np.ndarray, visible: np.ndarray, size: tuple[int, int], radius: float) -> np.ndarray:
    """Eq. 1 as written: every pixel against every visible point. Same shapes as amplification_mask."""
    points, visible, (h, w), radius = _check_tracks(points, visible, size, radius)
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    mask = np.zeros((points.shape[0], h, w), dtype=np.float32)
    for t in range(points.shape[0]):
        for n in range(points.shape[1]):
            if visible[t, n]:
                px, py = float(points[t, n, 0]), float(points[t, n, 1])
                hit = ((xs - px) ** 2 + (ys - py) ** 2) <= radius * radius
                mask[t] = np.maximum(mask[t], hit.astype(np.float32))
    return mask


def _check_modulation(frames: np.ndarray, mask: np.ndarray, alpha: float):
    frames = np.asarray(frames)
    mask = np.asarray(mask)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 (T, H, W, 3) RGB, got {frames.dtype} {frames.shape}")
    if mask.shape != frames.shape[:3]:
        raise ValueError(f"mask must be (T, H, W) = {frames.shape[:3]}, got {mask.shape}")
    alpha = float(alpha)
    if not math.isfinite(alpha) or alpha < 0:
        raise ValueError(f"alpha must be a finite amplification factor >= 0, got {alpha}")
    return frames, mask, alpha


def modulate(frames: np.ndarray, mask: np.ndarray, alpha: float, out: np.ndarray | None = None) -> np.ndarray:
    """Eq. 2. frames uint8 (T, H, W, 3), mask (T, H, W) in {0, 1} (bool or float) -> float32 (T, H, W, 3) in [0, 255],
    written into `out` (float32 (T, H, W, 3), C-contiguous) when given.

    Values are float32(o) * float32(1 + alpha) inside the mask, o outside, clipped to 255 (saturation).
    Mask values other than 0 and 1 are rejected (Eq. 1 masks are binary).
    """
    frames, mask, alpha = _check_modulation(frames, mask, alpha)
    if mask.dtype != bool:
        if not ((mask == 0) | (mask == 1)).all():
            raise ValueError("mask must be binary (Eq. 1 gives values in {0, 1})")
        mask = mask.astype(bool)
    if out is None:
        out = np.empty(frames.shape, np.float32)
    elif out.shape != frames.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be C-contiguous float32 {frames.shape}, got {out.dtype} {out.shape}")
    # Two table look-ups of the uint8 values (o and min(o * (1 + alpha), 255), both float32), then the amplified
    # table's values copied onto the masked pixels frame by frame: the same float32 products as one broadcast
    # multiply (modulate_naive's), 1.8x faster at 200 px with a tenth of the pixels masked.
    t, h, w, c = frames.shape
    flat = np.ascontiguousarray(frames).reshape(t, h, w * c)  # 2-D frames: OpenCV takes at most 512 channels
    table = _amplified_table(alpha)
    amplified = np.empty((h, w * c), np.float32)  # one frame's, reused
    masks = np.ascontiguousarray(mask).view(np.uint8)
    for i in range(t):
        frame = out[i].reshape(h, w * c)
        cv2.LUT(flat[i], _IDENTITY, dst=frame)
        cv2.LUT(flat[i], table, dst=amplified)
        cv2.copyTo(amplified.reshape(h, w, c), masks[i], frame.reshape(h, w, c))
    return out


#: float32 value of each uint8 level
_IDENTITY = np.arange(256, dtype=np.float32)


def _amplified_table(alpha: float) -> np.ndarray:
    """float32 (256,): float32(o) * float32(1 + alpha) clipped to 255 for each uint8 level o (Eq. 2 inside the mask)."""
    return np.minimum(_IDENTITY * (np.float32(1) + np.float32(alpha)), np.float32(255))


def modulate_naive(frames: np.ndarray, mask: np.ndarray, alpha: float) -> np.ndarray:
    """Eq. 2 as written, o * (1 + alpha * M) in float32 then clip to [0, 255]; same shapes as modulate."""
    frames, mask, alpha = _check_modulation(frames, mask, alpha)
    factor = np.float32(1) + np.float32(alpha) * mask.astype(np.float32)[..., None]
    return np.clip(frames.astype(np.float32) * factor, np.float32(0), np.float32(255))


def best_of(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """(minimum seconds over `repeats` calls of fn, last result): the least-disturbed run on a noisy machine."""
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def benchmark(size: tuple[int, int] = (224, 224), num_points: int = 1024, num_frames: int = 16,
              radius: float = 4.0, alpha: float = 1.0, repeats: int = 3, seed: int = 0) -> dict[str, Any]:
    """Time naive vs fast Eq. 1 + Eq. 2 on random tracks; returns seconds (best of `repeats`), ratios, equality."""
    rng = np.random.default_rng(seed)
    h, w = size
    points = (rng.random((num_frames, num_points, 2)) * np.array([w, h])).astype(np.float32)
    visible = rng.random((num_frames, num_points)) < 0.9
    frames = rng.integers(0, 256, (num_frames, h, w, 3), dtype=np.uint8)

    def best(fn):
        return best_of(fn, repeats)

    t_mask_fast, m_fast = best(lambda: amplification_mask(points, visible, size, radius))
    t_mask_naive, m_naive = best(lambda: amplification_mask_naive(points, visible, size, radius))
    t_mod_fast, o_fast = best(lambda: modulate(frames, m_fast, alpha))
    t_mod_naive, o_naive = best(lambda: modulate_naive(frames, m_naive, alpha))
    return {
        "size": list(size), "num_points": num_points, "num_frames": num_frames, "radius": radius, "alpha": alpha,
        "mask_fast_s": t_mask_fast, "mask_naive_s": t_mask_naive, "mask_speedup": t_mask_naive / t_mask_fast,
        "modulate_fast_s": t_mod_fast, "modulate_naive_s": t_mod_naive, "modulate_speedup": t_mod_naive / t_mod_fast,
        "total_speedup": (t_mask_naive + t_mod_naive) / (t_mask_fast + t_mod_fast),
        "identical": bool(np.array_equal(m_fast, m_naive) and np.array_equal(o_fast, o_naive)),
    }
