"""visaflow-encode: Eq. 1 mask, Eq. 2 modulation, frozen encoders, the flow pipeline and feature extraction.

Importing this package is light (numpy only); encoders and extraction load torch/transformers lazily.
"""

from visaflow_encode.mask import amplification_mask, amplification_mask_naive, modulate, modulate_naive
from visaflow_encode.pipeline import (
    DEFAULT_ALPHA,
    DEFAULT_NUM_POINTS,
    DEFAULT_RADIUS,
    FlowPipeline,
    StreamingFlow,
)

__all__ = [
    "DEFAULT_ALPHA",
    "DEFAULT_NUM_POINTS",
    "DEFAULT_RADIUS",
    "FlowPipeline",
    "StreamingFlow",
    "amplification_mask",
    "amplification_mask_naive",
    "modulate",
    "modulate_naive",
]
