"""visaflow-ground: instruction -> entity phrases, grounders (text -> boxes) and segmenters (boxes -> masks).

The entity parser is visaflow_core.entities (re-exported here), which the flow pipeline uses too.
Heavy libraries load only inside the plugin classes (visaflow_ground.gdino, .hf, .sam).
"""

from visaflow_core.entities import (
    MANIPULATORS,
    entities,
    normalize_phrase,
    sthv2_entities,
    vocabulary_objects,
)

from visaflow_ground.result import GroundingResult, ground_and_segment, missing_phrases
from visaflow_ground.sim import BoxSegmenter, SimGrounder, SimSegmenter, box_masks

__all__ = [
    "MANIPULATORS",
    "BoxSegmenter",
    "GroundingResult",
    "SimGrounder",
    "SimSegmenter",
    "box_masks",
    "entities",
    "ground_and_segment",
    "missing_phrases",
    "normalize_phrase",
    "sthv2_entities",
    "vocabulary_objects",
]
