"""Instruction -> entity phrases (paper Sec. III-B: the manipulator plus the task objects named by l).

Entity names follow the shared visaflow vocabulary, so the `sim` grounder finds them in the renderer's
segmentation: "gripper" / "robot arm" / "hand" for manipulators and CALVIN's objects "red block",
"blue block", "pink block", "block" (any block), "drawer", "drawer handle", "slider", "button", "led",
"switch", "lightbulb", and the Franka scene's "container", "eggplant", "target region". Support surfaces ("table") are never returned: they are background.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

#: domain -> default manipulator phrase ("robot arm" is the documented alternative for robot data)
MANIPULATORS: dict[str, str] = {"robot": "gripper", "human": "hand"}

_COLORS = ("red", "blue", "pink")

#: (regular expression, entity name); longest match wins, so "handle of the drawer" beats "drawer"
_VOCABULARY: tuple[tuple[str, str], ...] = (
    *((rf"{c} (?:block|cube)s?", f"{c} block") for c in _COLORS),
    (r"(?:drawer handle|handle of the drawer|handle)", "drawer handle"),
    (r"(?:cabinet drawer|drawer)s?", "drawer"),
    (r"(?:sliding door|sliding cabinet|door handle|slider|door|cabinet|shelf)", "slider"),
    (r"(?:light switch|switch)", "switch"),
    (r"(?:light bulb|lightbulb|yellow light|yellow lamp|bulb)", "lightbulb"),
    (r"(?:led light|led lamp|led|green light|green lamp)", "led"),
    (r"button", "button"),
    (r"(?:tower of blocks|stacked blocks?|top block|blocks?|cubes?|grasped object|object)", "block"),
    # the MuJoCo Franka scene (envs `franka`)
    (r"(?:container|bowl|basket)s?", "container"),
    (r"(?:eggplant|aubergine)s?", "eggplant"),
    (r"(?:target region|target area|target)", "target region"),
)
_PATTERNS = tuple((re.compile(rf"\b{p}\b"), name) for p, name in _VOCABULARY)
_ARTICLE = re.compile(r"^(?:a|an|the|some|one|two|few|several)\s+")


def normalize_phrase(text: str) -> str:
    """Lower-case, collapse spaces and drop a leading article: "A  Red Block" -> "red block"."""
    text = " ".join(str(text).lower().replace("_", " ").split())
    return _ARTICLE.sub("", text).strip(" .,;:")


def _check_domain(domain: str) -> str:
    if domain not in MANIPULATORS:
        raise ValueError(f"domain must be one of {sorted(MANIPULATORS)}, got {domain!r}")
    return domain


def vocabulary_objects(text: str) -> list[str]:
    """CALVIN object entities mentioned in `text`, in order of appearance, without repeats."""
    text = " ".join(text.lower().replace(",", " , ").split())
    matches = [(m.start(), m.end(), name) for pattern, name in _PATTERNS for m in pattern.finditer(text)]
    matches.sort(key=lambda m: (-(m[1] - m[0]), m[0]))  # longest first
    taken: list[tuple[int, int, str]] = []
    for start, end, name in matches:
        if all(end <= s or start >= e for s, e, _ in taken):
            taken.append((start, end, name))
    found: list[str] = []
    for _, _, name in sorted(taken):
        if name not in found:
            found.append(name)
    # a generic "block" next to a coloured one names the same object
    if "block" in found and any(f.endswith(" block") for f in found):
        found.remove("block")
    return found


def entities(
    instruction: str,
    domain: str = "robot",
    *,
    placeholders: Iterable[str] | None = None,
    manipulator: str | None = None,
) -> list[str]:
    """Entity phrases for one instruction: [manipulator, *objects].

    domain "robot" -> "gripper" (pass manipulator="robot arm" for the whole arm), "human" -> "hand".
    Objects: the placeholders when given (Something-Something-V2 labels: ["drawer"] for "Moving part
    of drawer"), else the CALVIN objects the text names. An instruction naming no object yields only
    the manipulator.
    """
    if not isinstance(instruction, str):
        raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
    _check_domain(domain)
    hand = normalize_phrase(manipulator) if manipulator is not None else MANIPULATORS[domain]
    if not hand:
        raise ValueError("manipulator must be a non-empty phrase")
    if placeholders is not None:
        objects = [normalize_phrase(p) for p in placeholders]
        objects = [p for p in objects if p]
    else:
        objects = vocabulary_objects(instruction)
    out = [hand]
    for name in objects:
        if name not in out:
            out.append(name)
    return out


def sthv2_entities(entry: Mapping[str, Any], manipulator: str | None = None) -> list[str]:
    """Entities of one Something-Something-V2 label entry ({"label", "template", "placeholders"}): hand + placeholders."""
    if "placeholders" not in entry:
        raise KeyError(
            "Something-Something-V2 entry has no 'placeholders' (expected a train.json/validation.json "
            f"entry such as {{'label': ..., 'template': ..., 'placeholders': [...]}}); got keys {sorted(entry)}"
        )
    return entities(str(entry.get("label", "")), "human", placeholders=entry["placeholders"], manipulator=manipulator)
