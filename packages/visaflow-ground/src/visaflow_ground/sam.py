"""`sam`: Segment Anything (segment-anything) with box prompts, multimask output off."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from visaflow_core import WeightsNotFoundError, resolve_weights
from visaflow_core.contracts import check_image
from visaflow_core.extras import MissingExtraError

from visaflow_ground.detect import torch_device
from visaflow_ground.sim import check_boxes

#: model type -> official checkpoint file (https://dl.fbaipublicfiles.com/segment_anything/<file>)
CHECKPOINTS = {
    "vit_b": "sam_vit_b_01ec64.pth",
    "vit_l": "sam_vit_l_0b3195.pth",
    "vit_h": "sam_vit_h_4b8939.pth",
}


class SamSegmenter:
    """segment-anything's SamPredictor over `sam_model_registry[model_type](checkpoint)`.

    checkpoint: a local .pth (or a hub id with `checkpoint_file`); model: an already built
    `segment_anything.modeling.Sam` instead (e.g. a custom-size one), in which case checkpoint is unused.
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike | None = None,
        *,
        model_type: str = "vit_b",
        checkpoint_file: str | None = None,
        model: Any = None,
        device: str | None = "auto",
    ) -> None:
        try:
            from segment_anything import SamPredictor, sam_model_registry
        except ImportError as exc:
            raise MissingExtraError(f"the sam segmenter needs segment-anything: pip install 'visaflow-ground[sam]' ({exc})") from exc
        self.device = torch_device(device)
        if model is None:
            if model_type not in CHECKPOINTS:
                raise ValueError(f"model_type must be one of {sorted(CHECKPOINTS)}, got {model_type!r}")
            file = checkpoint_file or CHECKPOINTS[model_type]
            if checkpoint is None:
                raise WeightsNotFoundError(
                    f"SAM (sam) needs checkpoint=PATH: download https://dl.fbaipublicfiles.com/segment_anything/{file} "
                    f"and pass its path (CLI: --checkpoint), or a hub id holding {file}"
                )
            path = resolve_weights(checkpoint, what="SAM (sam)", option="checkpoint", filename=file)
            if path.is_dir():
                path = path / file
            if not path.is_file():
                raise WeightsNotFoundError(f"SAM (sam): checkpoint file {path} not found; pass checkpoint=PATH.pth")
            model = sam_model_registry[model_type](checkpoint=str(path))
        self.model = model.to(self.device).eval()
        self.predictor = SamPredictor(self.model)

    def segment(self, image: np.ndarray, boxes: np.ndarray, **context: Any) -> np.ndarray:
        """image uint8 (H, W, 3) RGB, boxes (K, 4) pixel xyxy -> masks bool (K, H, W), all boxes in one batch."""
        import torch

        image = check_image(image)
        boxes = check_boxes(boxes)
        h, w = image.shape[:2]
        if len(boxes) == 0:
            return np.zeros((0, h, w), dtype=bool)
        with torch.no_grad():
            self.predictor.set_image(image, image_format="RGB")
            prompts = self.predictor.transform.apply_boxes_torch(torch.as_tensor(boxes, device=self.device), (h, w))
            masks, _, _ = self.predictor.predict_torch(
                point_coords=None, point_labels=None, boxes=prompts, multimask_output=False
            )
        return masks[:, 0].cpu().numpy().astype(bool)
