"""The experiment catalogue: flow variants, the arms built on them, the experiments that group arms, and
the flow spec (FlowPipeline keyword arguments) of a variant under a configuration."""

from __future__ import annotations

import copy
import re
from collections.abc import Iterable
from typing import Any

#: Switches on the one ViSA-Flow path (visaflow_encode.pipeline), per flow variant.
VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "no_seg": {"use_segmentation": False},  # w/o Seg: grid points over the whole image
    "no_trace": {"tracker": "static"},  # w/o Trace: the frame-0 mask held
    "no_hand": {"manipulator": False},  # w/o Hand: no manipulator entity
    # no flow at all (GR-1-style features z = phi(o_t)): alpha 0 makes Eq. 2 the identity; the grid and
    # the static tracker keep the (unused) tracking free
    "no_flow": {"use_segmentation": False, "tracker": "static", "alpha": 0.0},
}

#: The arm without image features (see ARMS).
NO_IMAGE = "no image (language + state)"

#: Arms: the flow variant they train on, whether stage 2 starts from that variant's stage-1 model, and model config
#: fields that define the arm (`overrides`, optional).
ARMS: dict[str, dict[str, Any]] = {
    "ViSA-Flow": {"variant": "full", "pretrain": True},
    "w/o pre": {"variant": "full", "pretrain": False},
    "w/o Seg": {"variant": "no_seg", "pretrain": True},
    "w/o Trace": {"variant": "no_trace", "pretrain": True},
    "w/o Hand": {"variant": "no_hand", "pretrain": True},
    "no-flow (GR-1-style)": {"variant": "no_flow", "pretrain": True},
    # the closed loop's trivial baseline: w/o pre with the image features z blanked in training and evaluation
    # (`overrides`: model config fields, under the run's own for the arm), so it acts from language and state alone
    NO_IMAGE: {"variant": "full", "pretrain": False, "overrides": {"z_dropout": 1.0}},
}

EXPERIMENTS: dict[str, list[str]] = {
    "run": ["ViSA-Flow"],
    "ablate": ["ViSA-Flow", "w/o pre", "w/o Seg", "w/o Trace", "w/o Hand"],
    "demo": ["ViSA-Flow", "w/o pre", "no-flow (GR-1-style)", NO_IMAGE],
}

#: config key (flow.<key>) -> registry kind
FLOW_KINDS = {"grounder": "grounder", "segmenter": "segmenter", "tracker": "tracker", "encoder": "encoder"}


def arm_with(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """ARMS[name] with the run's model `overrides` for it on top of the arm's own (a copy)."""
    spec = copy.deepcopy(ARMS[name])
    spec["overrides"] = {**spec.get("overrides", {}), **(overrides or {})}
    return spec


def scale_arms(fractions: Iterable[float]) -> dict[str, dict[str, Any]]:
    """Table III arms: the full method with the first-K-per-task rule of each percentage of CALVIN ABC."""
    return {f"{p:g}%": {"variant": "full", "pretrain": True, "percent": float(p)} for p in fractions}


def slug(name: str) -> str:
    """Folder-safe arm name: 'w/o Seg' -> 'wo-seg'."""
    return re.sub(r"[^a-z0-9%.]+", "-", name.lower().replace("w/o", "wo")).strip("-").replace("%", "pct")


def flow_spec(config: dict[str, Any], variant: str = "full") -> dict[str, Any]:
    """`FlowPipeline.from_registry` keyword arguments of a variant (JSON-able; no entity parser yet)."""
    from visaflow_encode.pipeline import DEFAULT_ALPHA, DEFAULT_NUM_POINTS, DEFAULT_RADIUS

    if variant not in VARIANTS:
        raise ValueError(f"unknown flow variant {variant!r}; variants: {', '.join(VARIANTS)}")
    f = config["flow"]
    spec = {
        "grounder": f["grounder"], "segmenter": f["segmenter"], "tracker": f["tracker"], "encoder": f["encoder"],
        "grounder_options": copy.deepcopy(f.get("grounder_options", {})),
        "segmenter_options": copy.deepcopy(f.get("segmenter_options", {})),
        "tracker_options": copy.deepcopy(f.get("tracker_options", {})),
        "encoder_options": copy.deepcopy(f.get("encoder_options", {})),
        "radius": DEFAULT_RADIUS if f.get("radius") is None else float(f["radius"]),
        "alpha": DEFAULT_ALPHA if f.get("alpha") is None else float(f["alpha"]),
        "num_points": DEFAULT_NUM_POINTS if f.get("points") is None else int(f["points"]),
        "use_segmentation": bool(f.get("use_segmentation", True)),
        "manipulator": bool(f.get("manipulator", True)),
        "gripper": bool(f.get("gripper", False)),
    }
    spec.update(VARIANTS[variant])
    if spec["tracker"] == "static":
        spec["tracker_options"] = {}
    if config.get("device", "cpu") != "cpu" and "device" not in spec["encoder_options"]:
        spec["encoder_options"]["device"] = config["device"]
    return spec

