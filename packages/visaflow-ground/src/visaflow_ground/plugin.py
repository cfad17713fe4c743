"""Built-in visaflow-ground plugins. Factories import their libraries lazily so `visaflow plugins list` stays fast.

grounders: gdino (groundingdino-py), hf-gdino and owlv2 (transformers), sim (renderer segmentation)
segmenters: sam (segment-anything), hf-sam (transformers), sim (renderer segmentation), box (box as mask)
"""

from __future__ import annotations

from typing import Any

from visaflow_core import hookimpl


def _gdino(**options: Any):
    from visaflow_ground.gdino import GroundingDinoGrounder

    return GroundingDinoGrounder(**options)


def _hf_gdino(**options: Any):
    from visaflow_ground.hf import HFGroundingDinoGrounder

    return HFGroundingDinoGrounder(**options)


def _owlv2(**options: Any):
    from visaflow_ground.hf import Owlv2Grounder

    return Owlv2Grounder(**options)


def _sim_grounder(**options: Any):
    from visaflow_ground.sim import SimGrounder

    return SimGrounder(**options)


def _sam(**options: Any):
    from visaflow_ground.sam import SamSegmenter

    return SamSegmenter(**options)


def _hf_sam(**options: Any):
    from visaflow_ground.hf import HFSamSegmenter

    return HFSamSegmenter(**options)


def _sim_segmenter(**options: Any):
    from visaflow_ground.sim import SimSegmenter

    return SimSegmenter(**options)


def _box(**options: Any):
    from visaflow_ground.sim import BoxSegmenter

    return BoxSegmenter(**options)


@hookimpl
def register_grounders(register) -> None:
    """gdino, hf-gdino, owlv2, sim."""
    register("gdino", _gdino)
    register("hf-gdino", _hf_gdino)
    register("owlv2", _owlv2)
    register("sim", _sim_grounder)


@hookimpl
def register_segmenters(register) -> None:
    """sam, hf-sam, sim, box."""
    register("sam", _sam)
    register("hf-sam", _hf_sam)
    register("sim", _sim_segmenter)
    register("box", _box)
