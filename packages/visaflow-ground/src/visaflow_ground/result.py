"""Grounding outputs with their warnings, and the ground-then-segment step shared by the CLI and callers.

`Grounder.ground()` returns `list[Detection]` (the contract); an entity with no detection is not an
error. Every visaflow-ground grounder records the phrases it could not find in `grounder.last_missing`
after each call (and logs it at INFO), and `missing_phrases(detections, phrases)` computes the same for any grounder.
`ground_and_segment` bundles detections, masks and the warnings in a `GroundingResult`; callers decide
what to do with missing entities (the flow pipeline falls back to the rest, or to a whole-image grid).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from visaflow_core import Detection
from visaflow_core.contracts import check_image

log = logging.getLogger("visaflow_ground")


def missing_phrases(detections: Sequence[Detection], phrases: Sequence[str]) -> list[str]:
    """Phrases (in request order) that no detection carries."""
    found = {d.phrase for d in detections}
    return [p for p in phrases if p not in found]


def missing_warning(missing: Sequence[str], grounder: str) -> str:
    """The warning text recorded when entities were not found."""
    return (
        f"{grounder}: no detection for {', '.join(repr(m) for m in missing)}; "
        "the caller falls back to the remaining entities or to the whole image"
    )


def record_missing(grounder: Any, detections: list[Detection], phrases: Sequence[str]) -> list[Detection]:
    """Set `grounder.last_missing` / `last_warnings` (also logged at INFO on `visaflow_ground`), return detections."""
    missing = missing_phrases(detections, phrases)
    grounder.last_missing = missing
    grounder.last_warnings = [missing_warning(missing, type(grounder).__name__)] if missing else []
    for w in grounder.last_warnings:
        log.info(w)
    return detections


@dataclass
class GroundingResult:
    """Entities grounded on one frame.

    detections: one per kept box (pixel xyxy); masks bool (K, H, W) aligned with detections (None when
    no segmenter ran); missing: requested phrases without a detection; warnings: human-readable notes.
    """

    phrases: list[str]
    detections: list[Detection]
    masks: np.ndarray | None = None
    missing: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def boxes(self) -> np.ndarray:
        """float32 (K, 4) pixel xyxy."""
        return np.array([d.box for d in self.detections], dtype=np.float32).reshape(-1, 4)

    def union_mask(self) -> np.ndarray | None:
        """bool (H, W): any entity (None without masks)."""
        return None if self.masks is None else self.masks.any(axis=0)


def ground_and_segment(
    image: np.ndarray,
    phrases: Sequence[str],
    grounder: Any,
    segmenter: Any | None = None,
    **context: Any,
) -> GroundingResult:
    """Ground `phrases` on image uint8 (H, W, 3), then segment the boxes -> GroundingResult.

    context is passed to both (e.g. `segmentation=EntitySegmentation` for the sim plugins); the
    segmenter also receives `phrases`, one per box.
    """
    image = check_image(image)
    phrases = list(phrases)
    if not phrases:
        raise ValueError("no phrases to ground: pass at least one entity (see visaflow_ground.entities)")
    detections = list(grounder.ground(image, phrases, **context))
    missing = missing_phrases(detections, phrases)
    warnings = [missing_warning(missing, type(grounder).__name__)] if missing else []
    masks = None
    if segmenter is not None:
        boxes = np.array([d.box for d in detections], dtype=np.float32).reshape(-1, 4)
        seg_context = {**context, "phrases": [d.phrase for d in detections]}
        masks = np.asarray(segmenter.segment(image, boxes, **seg_context), dtype=bool)
        expected = (len(detections), *image.shape[:2])
        if masks.shape != expected:
            raise RuntimeError(f"segmenter {type(segmenter).__name__} returned masks {masks.shape}, expected {expected}")
        for det, m in zip(detections, masks):
            if not m.any():
                warnings.append(f"{type(segmenter).__name__}: empty mask for {det.phrase!r}")
    return GroundingResult(phrases, detections, masks, missing, warnings)
