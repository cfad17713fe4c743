"""TAP-Vid point-tracking metrics (Doersch et al. 2022): position accuracy, occlusion accuracy, Jaccard."""

from __future__ import annotations

import numpy as np

THRESHOLDS = (1, 2, 4, 8, 16)


def tapvid_metrics(
    gt_points: np.ndarray,
    gt_visible: np.ndarray,
    pred_points: np.ndarray,
    pred_visible: np.ndarray,
    query_frames: np.ndarray | None = None,
    *,
    image_size: tuple[int, int] | None = None,
    thresholds: tuple[float, ...] = THRESHOLDS,
) -> dict[str, float]:
    """TAP-Vid metrics ("query first" protocol) of a prediction against ground truth.

    gt_points, pred_points float (T, N, 2) px; gt_visible, pred_visible bool (T, N); query_frames int (N,)
    (default 0): frames at and before a point's query frame are not scored. image_size (H, W) rescales
    coordinates to 256x256 as TAP-Vid does; without it thresholds are in pixels of the given frames.
    Returns delta_avg (mean position accuracy over thresholds, on ground-truth-visible points),
    occlusion_accuracy, average_jaccard, and per-threshold pts_within_{d} and jaccard_{d}.
    """
    gt_points = np.asarray(gt_points, np.float64)
    pred_points = np.asarray(pred_points, np.float64)
    gt_visible = np.asarray(gt_visible, bool)
    pred_visible = np.asarray(pred_visible, bool)
    if gt_points.ndim != 3 or gt_points.shape[-1] != 2:
        raise ValueError(f"gt_points must be (T, N, 2), got {gt_points.shape}")
    for name, arr, shape in (("pred_points", pred_points, gt_points.shape), ("gt_visible", gt_visible, gt_points.shape[:2]),
                             ("pred_visible", pred_visible, gt_points.shape[:2])):
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape} to match gt_points, got {arr.shape}")
    t, n = gt_visible.shape
    query_frames = np.zeros(n, int) if query_frames is None else np.asarray(query_frames).astype(int).reshape(-1)
    if query_frames.shape != (n,):
        raise ValueError(f"query_frames must be (N,) = ({n},), got {query_frames.shape}")
    if image_size is not None:
        h, w = image_size
        scale = np.array([256.0 / w, 256.0 / h])
        gt_points, pred_points = gt_points * scale, pred_points * scale
    evaluated = np.arange(t)[:, None] > query_frames[None, :]
    if not evaluated.any():
        raise ValueError("no frame after any query frame: nothing to evaluate")
    out = {"occlusion_accuracy": float(((pred_visible == gt_visible) & evaluated).sum() / evaluated.sum())}
    dist = np.linalg.norm(pred_points - gt_points, axis=-1)
    visible_eval = gt_visible & evaluated
    accs, jacs = [], []
    for d in thresholds:
        within = dist < d
        acc = (within & visible_eval).sum() / max(visible_eval.sum(), 1)
        tp = (within & gt_visible & pred_visible & evaluated).sum()
        fp = (pred_visible & ~(within & gt_visible) & evaluated).sum()
        fn = (gt_visible & ~(within & pred_visible) & evaluated).sum()
        jac = tp / max(tp + fp + fn, 1)
        out[f"pts_within_{d:g}"] = float(acc)
        out[f"jaccard_{d:g}"] = float(jac)
        accs.append(acc)
        jacs.append(jac)
    out["delta_avg"] = float(np.mean(accs))
    out["average_jaccard"] = float(np.mean(jacs))
    return out
