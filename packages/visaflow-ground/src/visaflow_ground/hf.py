"""transformers-backed plugins: `hf-gdino` (GroundingDinoForObjectDetection), `owlv2` (Owlv2ForObjectDetection)
and `hf-sam` (SamModel). Each loads a model folder (local path or hub id) holding the model and its processor.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from visaflow_core import Detection, WeightsNotFoundError, load_pretrained, resolve_weights
from visaflow_core.contracts import check_image
from visaflow_core.extras import MissingExtraError

from visaflow_ground.detect import (
    caption_and_spans,
    check_phrases,
    check_thresholds,
    clip_xyxy,
    cxcywh_to_xyxy,
    select_query_detections,
    select_token_detections,
    torch_device,
)
from visaflow_ground.result import record_missing
from visaflow_ground.sim import check_boxes

#: a processor folder holds either (transformers 5 saves processor_config.json, earlier ones preprocessor_config.json)
PROCESSOR_FILES = ("processor_config.json", "preprocessor_config.json")


def _load(model_cls: str, weights: str | os.PathLike | None, what: str):
    """(model, processor) from a folder saved with save_pretrained (config.json + processor files) or a hub id."""
    try:
        import transformers
    except ImportError as exc:
        raise MissingExtraError(f"{what} needs transformers: pip install 'visaflow-ground[hf]' ({exc})") from exc
    path = resolve_weights(weights, what=what, option="weights", files=("config.json",))
    if path.is_dir() and not any((path / name).is_file() for name in PROCESSOR_FILES):
        raise WeightsNotFoundError(
            f"{what}: folder {path} has no processor ({' or '.join(PROCESSOR_FILES)}); save the processor there "
            "too with `save_pretrained`."
        )
    model = load_pretrained(getattr(transformers, model_cls), path)
    processor = transformers.AutoProcessor.from_pretrained(path)
    return model.eval(), processor


def _pil(images: Sequence[np.ndarray]):
    from PIL import Image

    return [Image.fromarray(check_image(im)) for im in images]


class _BatchGrounder:
    """ground() on top of ground_batch(); records missing phrases."""

    last_missing: list[str]
    last_warnings: list[str]

    def ground(self, image: np.ndarray, phrases: list[str], **context: Any) -> list[Detection]:
        """image uint8 (H, W, 3) -> detections (pixel xyxy), at most max_per_phrase per phrase, best first."""
        phrases = check_phrases(phrases)
        return record_missing(self, self.ground_batch([image], phrases)[0], phrases)


class HFGroundingDinoGrounder(_BatchGrounder):
    """GroundingDINO in transformers (default IDEA-Research/grounding-dino-tiny); predict() thresholds."""

    def __init__(
        self,
        weights: str | os.PathLike | None = "IDEA-Research/grounding-dino-tiny",
        *,
        box_threshold: float = 0.35,
        text_threshold: float = 0.25,
        max_per_phrase: int | None = 1,
        device: str | None = "auto",
    ) -> None:
        check_thresholds(box_threshold=box_threshold, text_threshold=text_threshold)
        self.box_threshold, self.text_threshold = float(box_threshold), float(text_threshold)
        self.max_per_phrase = max_per_phrase
        self.device = torch_device(device)
        model, self.processor = _load("GroundingDinoForObjectDetection", weights, "GroundingDINO (hf-gdino)")
        self.model = model.to(self.device)
        self.last_missing, self.last_warnings = [], []

    def raw(self, images: Sequence[np.ndarray], phrases: Sequence[str]):
        """One forward pass -> (token probs float32 (B, Q, L), boxes normalised cxcywh (B, Q, 4), spans)."""
        import torch

        phrases = check_phrases(phrases)
        caption, spans = caption_and_spans(phrases, self.processor.tokenizer, self.model.config.max_text_len)
        inputs = self.processor(images=_pil(images), text=[caption] * len(images), return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.model(**inputs)
        n_tokens = inputs["input_ids"].shape[1]
        probs = out.logits.sigmoid()[:, :, :n_tokens].float().cpu().numpy()
        return probs, out.pred_boxes.float().cpu().numpy(), spans

    def ground_batch(self, images: Sequence[np.ndarray], phrases: list[str]) -> list[list[Detection]]:
        """B images uint8 (H, W, 3) -> per image, detections in its pixel xyxy."""
        phrases = check_phrases(phrases)
        if not images:
            return []
        probs, boxes, spans = self.raw(images, phrases)
        return [
            select_token_detections(
                p, cxcywh_to_xyxy(b, im.shape[1], im.shape[0]), spans, phrases,
                self.box_threshold, self.text_threshold, self.max_per_phrase,
            )
            for im, p, b in zip(images, probs, boxes)
        ]


class Owlv2Grounder(_BatchGrounder):
    """OWLv2 (default google/owlv2-base-patch16-ensemble): one text query per phrase, sigmoid score > threshold.

    OWLv2 pads images to a square before resizing, so its normalised boxes are scaled by max(H, W).
    """

    def __init__(
        self,
        weights: str | os.PathLike | None = "google/owlv2-base-patch16-ensemble",
        *,
        threshold: float = 0.1,
        max_per_phrase: int | None = 1,
        device: str | None = "auto",
    ) -> None:
        check_thresholds(threshold=threshold)
        self.threshold = float(threshold)
        self.max_per_phrase = max_per_phrase
        self.device = torch_device(device)
        model, self.processor = _load("Owlv2ForObjectDetection", weights, "OWLv2 (owlv2)")
        self.model = model.to(self.device)
        self.last_missing, self.last_warnings = [], []

    def raw(self, images: Sequence[np.ndarray], phrases: Sequence[str]):
        """One forward pass -> (scores float32 (B, Q, P) per box and phrase, boxes normalised cxcywh (B, Q, 4))."""
        import torch

        phrases = check_phrases(phrases)
        inputs = self.processor(
            images=_pil(images), text=[list(phrases)] * len(images), return_tensors="pt",
            padding="max_length", truncation=True, max_length=self.model.config.text_config.max_position_embeddings,
        ).to(self.device)
        with torch.no_grad():
            out = self.model(**inputs)
        return out.logits.sigmoid().float().cpu().numpy(), out.pred_boxes.float().cpu().numpy()

    def ground_batch(self, images: Sequence[np.ndarray], phrases: list[str]) -> list[list[Detection]]:
        """B images uint8 (H, W, 3) -> per image, detections in its pixel xyxy."""
        phrases = check_phrases(phrases)
        if not images:
            return []
        scores, boxes = self.raw(images, phrases)
        results = []
        for im, s, b in zip(images, scores, boxes):
            h, w = im.shape[:2]
            side = max(h, w)
            xyxy = clip_xyxy(cxcywh_to_xyxy(b, side, side), w, h)
            results.append(select_query_detections(s, xyxy, phrases, self.threshold, self.max_per_phrase))
        return results


class HFSamSegmenter:
    """SAM in transformers (default facebook/sam-vit-base): one box prompt per mask, multimask off."""

    def __init__(self, weights: str | os.PathLike | None = "facebook/sam-vit-base", *, device: str | None = "auto") -> None:
        self.device = torch_device(device)
        model, self.processor = _load("SamModel", weights, "SAM (hf-sam)")
        self.model = model.to(self.device)

    def segment(self, image: np.ndarray, boxes: np.ndarray, **context: Any) -> np.ndarray:
        """image uint8 (H, W, 3), boxes (K, 4) pixel xyxy -> masks bool (K, H, W)."""
        import torch

        image = check_image(image)
        boxes = check_boxes(boxes)
        h, w = image.shape[:2]
        if len(boxes) == 0:
            return np.zeros((0, h, w), dtype=bool)
        inputs = self.processor(images=_pil([image]), input_boxes=[boxes.tolist()], return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.model(**inputs, multimask_output=False)
        masks = self.processor.image_processor.post_process_masks(
            out.pred_masks.cpu(), inputs["original_sizes"].cpu(), inputs["reshaped_input_sizes"].cpu()
        )[0]  # (K, 1, H, W)
        return masks[:, 0].numpy().astype(bool)
