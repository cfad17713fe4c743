"""Shared post-processing of open-vocabulary detectors: captions, token spans, thresholds, box conversion."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from visaflow_core import Detection


def check_phrases(phrases: Sequence[str]) -> list[str]:
    """Non-empty phrases without '.' (GroundingDINO uses '.' to separate them)."""
    phrases = [str(p).strip() for p in phrases]
    bad = [p for p in phrases if not p or "." in p]
    if bad:
        raise ValueError(f"phrases must be non-empty and contain no '.', got {bad!r}")
    return phrases


def caption_and_spans(phrases: Sequence[str], tokenizer: Any, max_tokens: int = 256) -> tuple[str, list[list[int]]]:
    """GroundingDINO caption "a . b ." (lower-cased) and, per phrase, the indices of its tokens.

    tokenizer: a fast (offset-mapping) tokenizer; indices refer to tokenizer(caption).input_ids, which
    must fit the model's max_tokens (GroundingDINO: 256).
    """
    caption, char_spans = "", []
    for p in phrases:
        start = len(caption)
        caption += p.lower()
        char_spans.append((start, len(caption)))
        caption += " . "
    caption = caption.strip()
    enc = tokenizer(caption, return_offsets_mapping=True)
    if len(enc["input_ids"]) > max_tokens:
        raise ValueError(
            f"caption {caption[:60]!r}... has {len(enc['input_ids'])} tokens, more than the text encoder's "
            f"{max_tokens}: ground fewer phrases per call"
        )
    spans: list[list[int]] = [[] for _ in phrases]
    for t, (a, b) in enumerate(enc["offset_mapping"]):
        if b <= a:  # special tokens
            continue
        for k, (s, e) in enumerate(char_spans):
            if a >= s and b <= e:
                spans[k].append(t)
    empty = [p for p, s in zip(phrases, spans) if not s]
    if empty:
        raise ValueError(f"phrases {empty!r} produced no tokens with this tokenizer")
    return caption, spans


def cxcywh_to_xyxy(boxes: np.ndarray, width: float, height: float) -> np.ndarray:
    """Normalised (cx, cy, w, h) in [0, 1] (Q, 4) -> pixel xyxy (Q, 4) clipped to the image."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    cx, cy, bw, bh = boxes.T
    xyxy = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1) * [width, height, width, height]
    xyxy[:, 0::2] = xyxy[:, 0::2].clip(0, width)
    xyxy[:, 1::2] = xyxy[:, 1::2].clip(0, height)
    return xyxy.astype(np.float32)


def clip_xyxy(boxes: np.ndarray, width: float, height: float) -> np.ndarray:
    """Pixel xyxy (Q, 4) clipped to the image, with x1 >= x0 and y1 >= y0."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4).copy()
    boxes[:, 0::2] = boxes[:, 0::2].clip(0, width)
    boxes[:, 1::2] = boxes[:, 1::2].clip(0, height)
    boxes[:, 2] = np.maximum(boxes[:, 2], boxes[:, 0])
    boxes[:, 3] = np.maximum(boxes[:, 3], boxes[:, 1])
    return boxes


def select_token_detections(
    probs: np.ndarray,
    boxes_xyxy: np.ndarray,
    spans: Sequence[Sequence[int]],
    phrases: Sequence[str],
    box_threshold: float,
    text_threshold: float,
    max_per_phrase: int | None,
) -> list[Detection]:
    """GroundingDINO `predict` semantics on one image.

    probs float (Q, L): sigmoid token scores over the caption's L tokens; boxes_xyxy (Q, 4) pixels.
    A query is kept when its best caption token exceeds box_threshold; it is given the phrase whose
    tokens score highest among tokens above text_threshold (dropped if none do); score = best token.
    """
    probs = np.asarray(probs, dtype=np.float32)
    best = probs.max(axis=1) if probs.size else np.zeros(len(probs), np.float32)
    scored: list[tuple[float, int, int]] = []
    for q in np.nonzero(best > box_threshold)[0]:
        per_phrase = [float(np.where(probs[q, s] > text_threshold, probs[q, s], -1.0).max()) for s in spans]
        k = int(np.argmax(per_phrase))
        if per_phrase[k] > text_threshold:
            scored.append((float(best[q]), int(q), k))
    return _top_per_phrase(scored, boxes_xyxy, phrases, max_per_phrase)


def select_query_detections(
    scores: np.ndarray,
    boxes_xyxy: np.ndarray,
    phrases: Sequence[str],
    threshold: float,
    max_per_phrase: int | None,
) -> list[Detection]:
    """OWL-style selection on one image: scores float (Q, P) per box and phrase; a box takes its best phrase."""
    scores = np.asarray(scores, dtype=np.float32)
    scored = []
    for q in range(len(scores)):
        k = int(scores[q].argmax())
        if scores[q, k] > threshold:
            scored.append((float(scores[q, k]), q, k))
    return _top_per_phrase(scored, boxes_xyxy, phrases, max_per_phrase)


def _top_per_phrase(scored, boxes_xyxy, phrases, max_per_phrase) -> list[Detection]:
    if max_per_phrase is not None and max_per_phrase < 1:
        raise ValueError(f"max_per_phrase must be >= 1 or None, got {max_per_phrase}")
    out: list[Detection] = []
    count = [0] * len(phrases)
    for score, q, k in sorted(scored, key=lambda s: (-s[0], s[1])):
        if max_per_phrase is None or count[k] < max_per_phrase:
            count[k] += 1
            out.append(Detection(tuple(boxes_xyxy[q]), score, phrases[k]))
    return out


def check_thresholds(**thresholds: float) -> None:
    """Every threshold must lie in [0, 1]."""
    for name, value in thresholds.items():
        if not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {value}")


def torch_device(device: str | None) -> str:
    """'cuda' when available for None/'auto', else the device given."""
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    return str(device)
