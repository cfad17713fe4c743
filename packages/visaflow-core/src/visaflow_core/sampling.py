"""Dense query points inside entity masks, with a per-entity quota so small objects are not starved.

The one query sampler of visaflow: `visaflow track` (re-exported as `visaflow_track.sample_points`) and
the flow pipeline of visaflow-encode (strategy "raster") both call `sample_points`.
"""

from __future__ import annotations

import numpy as np


def _grid_in_mask(mask: np.ndarray, stride: float) -> np.ndarray:
    """Pixel centres (M, 2) as (x, y) on a grid of `stride` px (offset by half a stride) inside mask."""
    h, w = mask.shape
    offset = (stride - 1) / 2
    ys = np.round(np.arange(offset, h, stride)).astype(int)
    xs = np.round(np.arange(offset, w, stride)).astype(int)
    ys, xs = ys[ys < h], xs[xs < w]
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    keep = mask[gy, gx]
    return np.stack([gx[keep], gy[keep]], axis=1).astype(np.float32)


def _quotas(areas: np.ndarray, n: int) -> np.ndarray:
    """Split n points equally over entities, never more than an entity's pixel count (water filling)."""
    quota = np.zeros(len(areas), dtype=int)
    open_ = areas > 0
    remaining = n
    while remaining > 0 and open_.any():
        share = max(remaining // int(open_.sum()), 1)
        for k in np.flatnonzero(open_):
            take = min(share, areas[k] - quota[k], remaining)
            quota[k] += take
            remaining -= take
            if quota[k] >= areas[k]:
                open_[k] = False
            if remaining == 0:
                break
    return quota


def _grid_count(mask: np.ndarray, count: int) -> np.ndarray:
    """`count` grid points inside mask: the sparsest grid with at least `count` points, evenly thinned.

    At stride 1 the grid is every pixel, so the loop ends with enough points (count <= mask area).
    """
    area = int(mask.sum())
    stride = max(np.sqrt(area / count), 1.0)
    points = _grid_in_mask(mask, stride)
    while len(points) < count and stride > 1.0:
        stride = max(stride * 0.9, 1.0)
        points = _grid_in_mask(mask, stride)
    keep = np.round(np.linspace(0, len(points) - 1, count)).astype(int)
    return points[keep]


def _raster_count(mask: np.ndarray, count: int) -> np.ndarray:
    """`count` points (x, y) of a pixel-aligned lattice inside a non-empty mask, in raster order.

    The lattice is the pixels with y % s == x % s == s // 2 for s = floor(sqrt(area / count)); when it
    holds fewer than `count` points every mask pixel is used instead. `count` of them are then kept,
    evenly spaced in raster order (count >= area keeps every pixel).
    """
    ys, xs = np.nonzero(mask)
    if len(xs) > count:
        step = max(1, int(np.floor(np.sqrt(len(xs) / count))))
        on_grid = (ys % step == step // 2) & (xs % step == step // 2)
        if on_grid.sum() >= count:
            ys, xs = ys[on_grid], xs[on_grid]
        if len(xs) > count:
            pick = np.linspace(0, len(xs) - 1, count).round().astype(np.int64)
            ys, xs = ys[pick], xs[pick]
    return np.stack([xs, ys], axis=1).astype(np.float32)


STRATEGIES = ("grid", "random", "raster")


def sample_points(
    masks: np.ndarray,
    n: int | None = None,
    *,
    stride: float | None = None,
    strategy: str = "grid",
    seed: int = 0,
    return_labels: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Query points inside masks bool (K, H, W) -> float32 (N, 3) rows (t=0, x, y), grouped by entity.

    Give either `n` (total count, split equally over non-empty masks, so a small object gets as many
    points as a large one unless it has fewer pixels) or `stride` (every `stride` px on a grid; each
    non-empty mask gets at least its most central pixel). strategy "grid" (regular lattice centred in
    the image, the sparsest one with enough points), "random" (uniform over the mask's pixels, seeded)
    or "raster" (the flow pipeline's: a pixel-aligned lattice in raster order, see `_raster_count`; with
    `n` only). return_labels adds int (N,) mask indices.
    """
    masks = np.asarray(masks)
    if masks.dtype != bool:
        raise TypeError(f"masks must be bool (K, H, W), got dtype {masks.dtype}")
    if masks.ndim == 2:
        masks = masks[None]
    if masks.ndim != 3:
        raise ValueError(f"masks must be bool (K, H, W), got shape {masks.shape}")
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if (n is None) == (stride is None):
        raise ValueError("give exactly one of n (a point count) or stride (grid spacing in px)")
    if strategy == "raster" and n is None:
        raise ValueError("strategy 'raster' takes a point count n, not a stride")
    areas = masks.reshape(len(masks), -1).sum(axis=1).astype(int)
    nonempty = int((areas > 0).sum())
    if nonempty == 0:
        raise ValueError("every mask is empty: nothing to sample (check the grounder/segmenter output)")
    rng = np.random.default_rng(seed)
    if n is not None:
        if n < nonempty:
            raise ValueError(f"n={n} is smaller than the {nonempty} non-empty masks: each needs at least one point")
        quotas = _quotas(areas, int(n))
    else:
        if stride <= 0:
            raise ValueError(f"stride must be > 0 px, got {stride}")
        quotas = None
    chunks, labels = [], []
    for k, mask in enumerate(masks):
        if areas[k] == 0:
            continue
        if quotas is not None:
            if strategy == "grid":
                pts = _grid_count(mask, int(quotas[k]))
            elif strategy == "raster":
                pts = _raster_count(mask, int(quotas[k]))
            else:
                ys, xs = np.nonzero(mask)
                pick = rng.choice(len(xs), size=int(quotas[k]), replace=False)
                pts = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float32)
        else:
            pts = _grid_in_mask(mask, float(stride))
            if strategy == "random":  # same density as the grid, uniform positions
                ys, xs = np.nonzero(mask)
                pick = rng.choice(len(xs), size=max(len(pts), 1), replace=False)
                pts = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float32)
            elif len(pts) == 0:  # a mask thinner than the stride: keep its most central pixel
                ys, xs = np.nonzero(mask)
                i = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
                pts = np.array([[xs[i], ys[i]]], np.float32)
        chunks.append(pts)
        labels.append(np.full(len(pts), k, dtype=np.int64))
    xy = np.concatenate(chunks)
    queries = np.concatenate([np.zeros((len(xy), 1), np.float32), xy], axis=1)
    return (queries, np.concatenate(labels)) if return_labels else queries
