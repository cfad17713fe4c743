"""Instruction -> entity phrases (paper Sec. III-B: the manipulator plus the task objects named by l).

visaflow's one entity parser: the grounding stage (visaflow-ground re-exports it, its `sim` grounder
maps phrases back with `canonical_name`) and the flow pipeline of visaflow-encode (its default) both use
it, so it lives in core.

Every entity has a canonical `name` from the shared visaflow vocabulary, which the `sim` grounder finds
in the renderer's segmentation: "gripper" / "robot arm" / "hand" for manipulators and CALVIN's objects
"red block", "blue block", "pink block", "block" (any block), "drawer", "drawer handle", "slider",
"button", "led", "switch", "lightbulb", and the Franka scene's "container", "eggplant", "target
region". Support surfaces ("table") are never returned: they are background.

The entity set is a function of the task, not of the paraphrase: every CALVIN phrasing of a task (its
training paraphrases and validation instructions) yields the same canonical names, in one fixed order.
Two rules make that so: a CALVIN mechanism is grounded as a whole (drawer + drawer handle, switch +
lightbulb, button + led: naming one part names the other), and placing into the slider or drawer
without naming the object ("place in slider") grounds the held "block".

`entities()` returns the phrases a grounder is asked for: the instruction's own words for an object
it names ("sliding door", "yellow lamp"), the entity's descriptive phrase for an implied object or
for jargon an open-vocabulary grounder has no reason to box ("slider" -> "sliding door", "object" ->
"block"). `canonical_name()` maps such a phrase back to its name ("sliding door" -> "slider").
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

from visaflow_core.datasets.calvin_tasks import COLORS

#: domain -> default manipulator phrase ("robot arm" is the documented alternative for robot data)
MANIPULATORS: dict[str, str] = {"robot": "gripper", "human": "hand"}

#: (regular expression, name, phrase): phrase None keeps the matched words as the grounding phrase.
#: Longest match wins, so "handle of the drawer" beats "drawer" and "door handle" beats "handle".
_VOCABULARY: tuple[tuple[str, str, str | None], ...] = (
    *((rf"{c} (?:block|cube)s?", f"{c} block", None) for c in COLORS),
    (r"(?:drawer handle|handle of the drawer)", "drawer handle", None),
    (r"handle", "drawer handle", "drawer handle"),
    (r"(?:cabinet drawer|drawer)s?", "drawer", None),
    (r"(?:sliding door|sliding cabinet|door handle|door|cabinet|shelf)", "slider", None),
    (r"slider", "slider", "sliding door"),
    (r"(?:light switch|switch)", "switch", None),
    (r"(?:light bulb|lightbulb|yellow light|yellow lamp|bulb)", "lightbulb", None),
    (r"(?:led light|led lamp|green light|green lamp)", "led", None),
    (r"led", "led", "led light"),
    (r"button", "button", None),
    (r"(?:tower of blocks|stacked blocks?|top block|blocks?|cubes?)", "block", None),
    (r"(?:grasped object|object)", "block", "block"),
    # the MuJoCo Franka scene (envs `franka`)
    (r"(?:container|bowl|basket)s?", "container", None),
    (r"(?:eggplant|aubergine)s?", "eggplant", None),
    (r"(?:target region|target area|target)", "target region", None),
)
_PATTERNS = tuple((re.compile(rf"\b{p}\b"), name, phrase) for p, name, phrase in _VOCABULARY)
_ARTICLE = re.compile(r"^(?:a|an|the|some|one|two|few|several)\s+")

#: Fixed order of object names: what the hand moves or touches first, then what it changes.
OBJECT_ORDER: tuple[str, ...] = (
    "red block", "blue block", "pink block", "block", "eggplant", "drawer handle", "drawer", "slider",
    "switch", "lightbulb", "button", "led", "container", "target region",
)
#: Phrase of an object grounded without being named (an implied part or the held block).
PHRASES: dict[str, str] = {
    "drawer handle": "drawer handle", "drawer": "drawer", "switch": "light switch", "lightbulb": "light bulb",
    "button": "button", "led": "led light", "block": "block",
}
#: CALVIN mechanisms grounded as a whole: naming one part grounds the other.
COUPLED: dict[str, str] = {
    "drawer": "drawer handle", "drawer handle": "drawer", "switch": "lightbulb", "lightbulb": "switch",
    "button": "led", "led": "button",
}
_PLACING = re.compile(r"\b(?:place|put|store)\b")
_RECEPTACLES = frozenset({"slider", "drawer"})
_HELD = frozenset({"red block", "blue block", "pink block", "block", "eggplant"})


class Entity(NamedTuple):
    """One task object: canonical `name` (what `sim` matches) and the `phrase` a grounder is asked for."""

    name: str
    phrase: str


def normalize_phrase(text: str) -> str:
    """Lower-case, collapse spaces and drop a leading article: "A  Red Block" -> "red block"."""
    text = " ".join(str(text).lower().replace("_", " ").split())
    return _ARTICLE.sub("", text).strip(" .,;:")


def _check_domain(domain: str) -> str:
    if domain not in MANIPULATORS:
        raise ValueError(f"domain must be one of {sorted(MANIPULATORS)}, got {domain!r}")
    return domain


def _mentions(text: str) -> list[Entity]:
    """Vocabulary objects named in `text`, in order of appearance, first mention of each name."""
    text = " ".join(text.lower().replace(",", " , ").split())
    matches = [(m.start(), m.end(), name, phrase or m.group(0))
               for pattern, name, phrase in _PATTERNS for m in pattern.finditer(text)]
    matches.sort(key=lambda m: (-(m[1] - m[0]), m[0]))  # longest first
    taken: list[tuple[int, int, str, str]] = []
    for start, end, name, phrase in matches:
        if all(end <= s or start >= e for s, e, _, _ in taken):
            taken.append((start, end, name, phrase))
    found: dict[str, Entity] = {}
    for _, _, name, phrase in sorted(taken):
        found.setdefault(name, Entity(name, phrase))
    # a generic "block" next to a coloured one names the same object
    if "block" in found and any(n.endswith(" block") for n in found if n != "block"):
        del found["block"]
    return list(found.values())


def vocabulary_objects(text: str) -> list[str]:
    """Canonical names of the vocabulary objects `text` mentions, in order of appearance, without repeats."""
    return [e.name for e in _mentions(text)]


def canonical_name(phrase: str) -> str:
    """The vocabulary name a grounding phrase refers to ("sliding door" -> "slider", "yellow lamp" ->
    "lightbulb"); the normalised phrase itself when it names no single vocabulary object ("gripper")."""
    phrase = normalize_phrase(phrase)
    names = vocabulary_objects(phrase)
    return names[0] if len(names) == 1 else phrase


def task_objects(instruction: str) -> list[Entity]:
    """The task objects of a CALVIN / Franka instruction, in `OBJECT_ORDER`, coupled parts and the held block added.

    All phrasings of one CALVIN task give the same names; phrases are the instruction's own words where
    it names the object (`PHRASES` for implied ones).
    """
    found = {e.name: e for e in _mentions(instruction)}
    for name in list(found):
        partner = COUPLED.get(name)
        if partner is not None and partner not in found:
            found[partner] = Entity(partner, PHRASES[partner])
    if _PLACING.search(instruction.lower()) and found.keys() & _RECEPTACLES and not found.keys() & _HELD:
        found["block"] = Entity("block", PHRASES["block"])
    return sorted(found.values(), key=lambda e: OBJECT_ORDER.index(e.name))


def _manipulator(domain: str, manipulator: str | None) -> str:
    _check_domain(domain)
    hand = normalize_phrase(manipulator) if manipulator is not None else MANIPULATORS[domain]
    if not hand:
        raise ValueError("manipulator must be a non-empty phrase")
    return hand


def entities(
    instruction: str,
    domain: str = "robot",
    *,
    placeholders: Iterable[str] | None = None,
    manipulator: str | None = None,
) -> list[str]:
    """Grounding phrases for one instruction: [manipulator, *objects].

    domain "robot" -> "gripper" (pass manipulator="robot arm" for the whole arm), "human" -> "hand".
    Objects: the placeholders when given (Something-Something-V2 labels: ["drawer"] for "Moving part
    of drawer"), else the phrases of `task_objects(instruction)` ("push the sliding door to the left
    side" -> ["gripper", "sliding door"]). An instruction naming no object yields only the manipulator.
    """
    if not isinstance(instruction, str):
        raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
    hand = _manipulator(domain, manipulator)
    if placeholders is not None:
        objects = [normalize_phrase(p) for p in placeholders]
        objects = [p for p in objects if p]
    else:
        objects = [e.phrase for e in task_objects(instruction)]
    out = [hand]
    for name in objects:
        if name not in out:
            out.append(name)
    return out


def entity_names(instruction: str, domain: str = "robot", *, manipulator: str | None = None) -> list[str]:
    """Canonical names behind `entities(instruction, domain)`: [manipulator, *task_objects names]."""
    if not isinstance(instruction, str):
        raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
    return [_manipulator(domain, manipulator), *(e.name for e in task_objects(instruction))]


def sthv2_entities(entry: Mapping[str, Any], manipulator: str | None = None) -> list[str]:
    """Entities of one Something-Something-V2 label entry ({"label", "template", "placeholders"}): hand + placeholders."""
    if "placeholders" not in entry:
        raise KeyError(
            "Something-Something-V2 entry has no 'placeholders' (expected a train.json/validation.json "
            f"entry such as {{'label': ..., 'template': ..., 'placeholders': [...]}}); got keys {sorted(entry)}"
        )
    return entities(str(entry.get("label", "")), "human", placeholders=entry["placeholders"], manipulator=manipulator)
