"""Renderer-backed grounding: the `sim` grounder and segmenter read an EntitySegmentation, `box` fills boxes.

Our envs and generated videos render entity ids (`obs["seg_static"]` with `env.entity_names`); these
plugins turn them into detections and masks, so the whole method runs on a CPU without model weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from visaflow_core import Detection, EntitySegmentation
from visaflow_core.contracts import check_image
from visaflow_core.entities import canonical_name, normalize_phrase

from visaflow_ground.result import record_missing


def _segmentation(context: dict[str, Any], image: np.ndarray, who: str) -> EntitySegmentation:
    seg = context.get("segmentation")
    if seg is None:
        raise ValueError(
            f"the {who} needs `segmentation=EntitySegmentation(ids (H, W), names)` in its context (from an env: "
            "EntitySegmentation(obs['seg_static'], env.entity_names)); use a model-backed plugin "
            "(gdino, hf-gdino, owlv2 / sam, hf-sam) for images without one"
        )
    if not isinstance(seg, EntitySegmentation):
        raise TypeError(f"segmentation must be an EntitySegmentation, got {type(seg).__name__}")
    if seg.ids.ndim != 2:
        raise ValueError(f"{who}: segmentation must be 2-D (H, W) for one frame, got {seg.ids.shape}; use seg.frame(t)")
    if seg.ids.shape != image.shape[:2]:
        raise ValueError(f"{who}: segmentation {seg.ids.shape} does not match image {image.shape[:2]}")
    return seg


def entity_ids(seg: EntitySegmentation, phrase: str) -> list[int]:
    """Ids whose entity name matches `phrase`, tried as written, then as its vocabulary name ("sliding door"
    -> "slider", `visaflow_core.entities.canonical_name`): the exact name, else names ending in it
    ("block" -> every "* block")."""
    want = normalize_phrase(phrase)
    keys = list(dict.fromkeys((want, canonical_name(want))))
    names = {i: normalize_phrase(n) for i, n in seg.names.items()}
    for key in keys:
        exact = [i for i, n in names.items() if n == key]
        if exact:
            return exact
    for key in keys:
        tail = [i for i, n in names.items() if key and n.endswith(" " + key)]
        if tail:
            return tail
    return []


def _bbox(mask: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(mask)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


class SimGrounder:
    """Boxes from a renderer's entity segmentation: one Detection per phrase found (mask bbox, score 1.0)."""

    def __init__(self) -> None:
        self.last_missing: list[str] = []
        self.last_warnings: list[str] = []

    def ground(self, image: np.ndarray, phrases: list[str], **context: Any) -> list[Detection]:
        """image uint8 (H, W, 3) + context segmentation (H, W) -> detections in pixel xyxy (exclusive max)."""
        image = check_image(image)
        seg = _segmentation(context, image, "sim grounder")
        out = []
        for phrase in phrases:
            ids = entity_ids(seg, phrase)
            mask = np.isin(seg.ids, ids) if ids else None
            if mask is not None and mask.any():
                out.append(Detection(_bbox(mask), 1.0, phrase))
        return record_missing(self, out, phrases)


class SimSegmenter:
    """Masks from a renderer's entity segmentation.

    With context `phrases` (one per box) the mask is the named entity's pixels (clipped to the box when
    `clip_to_box`); without phrases, each box takes the entity covering most of it.
    """

    def __init__(self, clip_to_box: bool = False) -> None:
        self.clip_to_box = clip_to_box

    def segment(self, image: np.ndarray, boxes: np.ndarray, **context: Any) -> np.ndarray:
        """image uint8 (H, W, 3), boxes (K, 4) pixel xyxy -> masks bool (K, H, W)."""
        image = check_image(image)
        boxes = check_boxes(boxes)
        seg = _segmentation(context, image, "sim segmenter")
        phrases: Sequence[str] | None = context.get("phrases")
        if phrases is not None and len(phrases) != len(boxes):
            raise ValueError(f"sim segmenter: {len(phrases)} phrases for {len(boxes)} boxes (need one per box)")
        h, w = image.shape[:2]
        masks = np.zeros((len(boxes), h, w), dtype=bool)
        for k, box in enumerate(boxes):
            inside = box_masks(box[None], (h, w))[0]
            if phrases is not None:
                ids = entity_ids(seg, phrases[k])
            else:
                values, counts = np.unique(seg.ids[inside], return_counts=True)
                keep = values != 0
                ids = [int(values[keep][counts[keep].argmax()])] if keep.any() else []
            masks[k] = np.isin(seg.ids, ids)
            if self.clip_to_box or phrases is None:
                masks[k] &= inside
        return masks


class BoxSegmenter:
    """The box itself as the mask (the baseline without a segmentation model)."""

    def segment(self, image: np.ndarray, boxes: np.ndarray, **context: Any) -> np.ndarray:
        """image uint8 (H, W, 3), boxes (K, 4) pixel xyxy -> masks bool (K, H, W)."""
        image = check_image(image)
        return box_masks(check_boxes(boxes), image.shape[:2])


def check_boxes(boxes: np.ndarray) -> np.ndarray:
    """Validate boxes float (K, 4) pixel xyxy with x1 >= x0, y1 >= y0."""
    boxes = np.asarray(boxes, dtype=np.float32)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 4)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes must be (K, 4) pixel xyxy, got shape {boxes.shape}")
    if not np.isfinite(boxes).all() or (boxes[:, 2] < boxes[:, 0]).any() or (boxes[:, 3] < boxes[:, 1]).any():
        raise ValueError(f"boxes must be finite xyxy with x1 >= x0 and y1 >= y0, got {boxes.tolist()}")
    return boxes


def box_masks(boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """boxes (K, 4) pixel xyxy -> bool (K, H, W); pixel (x, y) is inside when its centre x+0.5 lies in [x0, x1]."""
    h, w = size
    xs = np.arange(w, dtype=np.float32) + 0.5
    ys = np.arange(h, dtype=np.float32) + 0.5
    inx = (xs[None] >= boxes[:, 0:1]) & (xs[None] <= boxes[:, 2:3])
    iny = (ys[None] >= boxes[:, 1:2]) & (ys[None] <= boxes[:, 3:4])
    return iny[:, :, None] & inx[:, None, :]
