"""`gdino`: GroundingDINO through groundingdino-py (the `gdino` extra; its BERT adapted to transformers 5
by `gdino_compat`).

Follows `groundingdino.util.inference.predict`: the image resized to `image_size` (shorter side,
longer side <= `max_size`) and ImageNet-normalised, the caption lower-cased and '.'-separated,
box_threshold 0.35 / text_threshold 0.25, normalised cxcywh boxes converted to pixel xyxy.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core import Detection, WeightsNotFoundError, resolve_weights
from visaflow_core.contracts import check_image
from visaflow_core.extras import MissingExtraError

from visaflow_ground.detect import (
    caption_and_spans,
    check_phrases,
    check_thresholds,
    cxcywh_to_xyxy,
    select_token_detections,
    torch_device,
)
from visaflow_ground.gdino_compat import build_model
from visaflow_ground.result import record_missing

log = logging.getLogger("visaflow_ground")

DEFAULT_CHECKPOINT = "ShilongLiu/GroundingDINO"
DEFAULT_CHECKPOINT_FILE = "groundingdino_swint_ogc.pth"
DEFAULT_TEXT_ENCODER = "google-bert/bert-base-uncased"
#: a BERT tokenizer folder holds either (transformers 5 saves tokenizer.json only)
TOKENIZER_FILES = ("tokenizer.json", "vocab.txt")


def packaged_config(name: str = "GroundingDINO_SwinT_OGC.py") -> Path:
    """A config file shipped inside groundingdino-py (SwinT_OGC or SwinB_cfg)."""
    import groundingdino.config

    path = Path(groundingdino.config.__file__).parent / name
    if not path.exists():
        raise WeightsNotFoundError(f"groundingdino-py ships no config {name!r}; pass config=PATH to a .py config")
    return path


class GroundingDinoGrounder:
    """GroundingDINO (groundingdino-py) open-vocabulary detector.

    config: a .py config file (default: the SwinT-OGC config shipped with groundingdino-py) or a hub id
    with `config_file`; checkpoint: a local .pth or hub id (default ShilongLiu/GroundingDINO,
    groundingdino_swint_ogc.pth); text_encoder: a local folder with a BERT model and its tokenizer
    (tokenizer.json or vocab.txt) or a hub id (default google-bert/bert-base-uncased), replacing the
    config's `text_encoder_type`.
    """

    def __init__(
        self,
        config: str | os.PathLike | None = None,
        checkpoint: str | os.PathLike | None = DEFAULT_CHECKPOINT,
        text_encoder: str | os.PathLike | None = DEFAULT_TEXT_ENCODER,
        *,
        config_file: str = "GroundingDINO_SwinT_OGC.cfg.py",
        checkpoint_file: str = DEFAULT_CHECKPOINT_FILE,
        box_threshold: float = 0.35,
        text_threshold: float = 0.25,
        max_per_phrase: int | None = 1,
        image_size: int = 800,
        max_size: int = 1333,
        device: str | None = "auto",
    ) -> None:
        try:
            import torch
            from groundingdino.util.misc import clean_state_dict
            from groundingdino.util.slconfig import SLConfig
        except ImportError as exc:
            raise MissingExtraError(
                f"the gdino grounder needs groundingdino-py: pip install 'visaflow-ground[gdino]' ({exc})"
            ) from exc
        check_thresholds(box_threshold=box_threshold, text_threshold=text_threshold)
        self.box_threshold, self.text_threshold = float(box_threshold), float(text_threshold)
        self.max_per_phrase = max_per_phrase
        self.image_size, self.max_size = int(image_size), int(max_size)
        self.device = torch_device(device)
        self.last_missing: list[str] = []
        self.last_warnings: list[str] = []

        what = "GroundingDINO (gdino)"
        config_path = (
            packaged_config()
            if config is None
            else resolve_weights(config, what=f"{what} config", option="config", filename=config_file)
        )
        if config_path.is_dir():
            config_path = config_path / config_file
        text_path = resolve_weights(
            text_encoder, what=f"{what} BERT text encoder", option="text_encoder", files=("config.json",)
        )
        if not any((text_path / name).is_file() for name in TOKENIZER_FILES):
            raise WeightsNotFoundError(
                f"{what} BERT text encoder: folder {text_path} has no tokenizer ({' or '.join(TOKENIZER_FILES)}); "
                "save the tokenizer there too with `save_pretrained`."
            )
        ckpt_path = resolve_weights(checkpoint, what=f"{what} checkpoint", option="checkpoint", filename=checkpoint_file)
        if ckpt_path.is_dir():
            ckpt_path = ckpt_path / checkpoint_file
        if not ckpt_path.is_file():
            raise WeightsNotFoundError(f"{what}: checkpoint file {ckpt_path} not found; pass checkpoint=PATH.pth")

        args = SLConfig.fromfile(str(config_path))
        args.text_encoder_type = str(text_path)
        args.device = self.device
        with contextlib.redirect_stdout(io.StringIO()):  # groundingdino prints the tokenizer path
            model = build_model(args)
        try:
            state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError:  # original checkpoints may pickle more than tensors
            log.warning("gdino: %s is not a weights-only checkpoint; loading it with pickle", ckpt_path)
            state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        state = state.get("model", state)
        result = model.load_state_dict(clean_state_dict(state), strict=False)
        if result.missing_keys:
            raise WeightsNotFoundError(
                f"{what}: checkpoint {ckpt_path} does not match config {config_path}: "
                f"{len(result.missing_keys)} missing keys (first: {result.missing_keys[:3]})"
            )
        self.model = model.to(self.device).eval()
        self.tokenizer = model.tokenizer

    def _transform(self, image: np.ndarray):
        import groundingdino.datasets.transforms as T
        from PIL import Image

        transform = T.Compose(
            [
                T.RandomResize([self.image_size], max_size=self.max_size),
                T.ToTensor(),
                T.Normalize([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
            ]
        )
        tensor, _ = transform(Image.fromarray(image), None)
        return tensor

    def raw(self, images: Sequence[np.ndarray], phrases: Sequence[str]):
        """One forward pass -> (token probs float32 (B, Q, L), boxes normalised cxcywh (B, Q, 4), spans)."""
        import torch
        from groundingdino.util.misc import nested_tensor_from_tensor_list

        phrases = check_phrases(phrases)
        caption, spans = caption_and_spans(phrases, self.tokenizer, self.model.max_text_len)
        samples = nested_tensor_from_tensor_list([self._transform(check_image(im)) for im in images]).to(self.device)
        with torch.no_grad():
            out = self.model(samples, captions=[caption] * len(images))
        n_tokens = len(self.tokenizer(caption)["input_ids"])
        probs = out["pred_logits"].sigmoid()[:, :, :n_tokens].float().cpu().numpy()
        return probs, out["pred_boxes"].float().cpu().numpy(), spans

    def ground_batch(self, images: Sequence[np.ndarray], phrases: list[str]) -> list[list[Detection]]:
        """B images uint8 (H, W, 3) (sizes may differ) -> per image, detections in its pixel xyxy."""
        phrases = check_phrases(phrases)
        if not images:
            return []
        probs, boxes, spans = self.raw(images, phrases)
        results = []
        for im, p, b in zip(images, probs, boxes):
            h, w = im.shape[:2]
            results.append(
                select_token_detections(
                    p, cxcywh_to_xyxy(b, w, h), spans, phrases, self.box_threshold, self.text_threshold, self.max_per_phrase
                )
            )
        return results

    def ground(self, image: np.ndarray, phrases: list[str], **context: Any) -> list[Detection]:
        """image uint8 (H, W, 3) -> detections (pixel xyxy), at most max_per_phrase per phrase, best first."""
        phrases = check_phrases(phrases)
        return record_missing(self, self.ground_batch([image], phrases)[0], phrases)
