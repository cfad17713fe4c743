"""CALVIN's 34 tasks and their language, in one place for every package: training paraphrases and
validation instructions.

From CALVIN's ``calvin_models/conf/annotations/new_playtable.yaml`` (training paraphrases) and
``new_playtable_validation.yaml`` (one instruction per task; ``VALIDATION_INSTRUCTION`` is the later
published version used by CALVIN's evaluation, ``EARLIER_VALIDATION_INSTRUCTION`` the first one).
Colour and direction families are written once with {c} / {d} placeholders. The envs' playtable
implements these tasks (`visaflow_envs.playtable.tasks`, same names in the same order).
"""

from __future__ import annotations

import re

COLORS = ("red", "blue", "pink")

_ROTATE = [
    "grasp the {c} block, then rotate it {d}", "grasp the {c} block, then turn it {d}",
    "grasp the {c} block and rotate it {d}", "grasp the {c} block and turn it {d}",
    "take the {c} block and rotate it {d}", "take the {c} block and turn it {d}",
    "rotate {d} the {c} block", "rotate the {c} block 90 degrees to the {d}", "rotate the {c} block to the {d}",
    "rotate the {c} block towards the {d}", "turn the {c} block {d}",
]
_PUSH = [
    "push the {c} block towards the {d}", "push {d} the {c} block", "push the {c} block to the {d}",
    "go push the {c} block to the {d}", "slide the {c} block towards the {d}", "slide {d} the {c} block",
    "slide the {c} block to the {d}", "sweep the {c} block to the {d}", "go slide the {c} block to the {d}",
]
_SLIDER = [
    "grasp the door handle, then slide the door to the {d}", "grasp the door handle, then move the door to the {d}",
    "grasp the door handle and slide the door to the {d}", "grasp the door handle and move the door to the {d}",
    "move the door all the way to the {d}", "slide the door all the way to the {d}", "move the door to the {d}",
    "slide the door to the {d}", "push the door to the {d}", "move the door to the {d} side",
    "slide the door to the {d} side", "push the door to the {d} side", "slide the door to the {d}, then let it go",
    "move the door all the way to the {d} and let go", "move the sliding door to the {d}",
    "push the sliding door to the {d}",
]
_DRAWER = [
    "grasp the drawer handle, then {v} it", "grasp the drawer handle and {v} it",
    "grasp the handle of the drawer, then {v} it", "grasp the handle of the drawer and {v} it", "{v} the drawer",
    "go {v} the drawer", "{p} the handle of the drawer", "{p} the drawer", "{v} the cabinet drawer",
]
_LIFT_TABLE = [
    "lift the {c} block from the table", "pick up the {c} block on the table", "pick up the {c} block from the table",
    "lift the {c} block", "pick up the {c} block", "lift the {c} block up",
    "grasp the {c} block on the table and lift it up", "grasp the {c} block and lift it up",
    "grasp the {c} block on the table, then lift it up", "grasp the {c} block, then lift it up",
]
_LIFT_SLIDER = [
    "pick up the {c} block from the shelf", "pick up the {c} block from the sliding cabinet",
    "pick up the {c} block in the sliding cabinet", "grasp the {c} block lying on the shelf",
    "grasp the {c} block lying in the cabinet", "grasp the {c} block lying in the sliding cabinet",
    "grasp the {c} block lying in the slider", "lift the {c} block lying on the shelf",
    "lift the {c} block lying in the cabinet", "lift the {c} block lying in the sliding cabinet",
    "lift the {c} block lying in the slider", "in the slider pick up the {c} block",
    "in the cabinet pick up the {c} block", "in the slider grasp the {c} block", "in the cabinet grasp the {c} block",
    "in the sliding cabinet grasp the {c} block", "lift the {c} block on the shelf",
]
_LIFT_DRAWER = [
    "grasp the {c} block from the drawer", "grasp the {c} block lying in the drawer", "grasp the {c} block in the drawer",
    "pick up the {c} block lying in the drawer", "pick up the {c} block from the drawer",
    "pick up the {c} block in the drawer", "go towards the {c} block in the drawer and pick it up",
    "go towards the {c} block in the drawer and grasp it", "go towards the {c} block in the drawer and lift it",
    "lift the {c} block in the drawer", "lift the {c} block lying in the drawer",
]
_PLACE_SLIDER = ["place in slider", "put it in the slider"] + [
    f"{v} the {o} in the {s}" for s in ("sliding cabinet", "cabinet", "slider") for v in ("place", "put")
    for o in ("block", "object", "grasped object")
]
_PLACE_DRAWER = [f"{v} the {o} in the drawer" for v in ("place", "put", "store")
                 for o in ("block", "object", "grasped object")] + [
    "move to the drawer and place the object", "go towards the drawer and place the object",
    "move to the drawer, then place the object", "move to the drawer and store the object",
    "go towards the drawer and store the object", "move to the drawer, then store the object",
]
_LIGHTBULB = [
    "turn {s} the light bulb", "turn {s} the yellow light", "turn {s} the yellow lamp", "move {u} the switch",
    "push the switch {u}wards", "slide {u} the switch", "move the light switch to turn {s} the light bulb",
    "toggle the light switch to turn {s} the light bulb", "move the light switch to turn {s} the yellow light",
    "toggle the light switch to turn {s} the yellow light",
]
_LED = [f"turn {{s}} the {x}" for x in ("led light", "led", "led lamp", "green light", "green lamp")] + [
    f"{v} the button to turn {{s}} the {x}" for v in ("push down", "push", "toggle")
    for x in ("led light", "led", "green light")
]

#: The 34 tasks, in the order every table below follows.
TASK_NAMES: tuple[str, ...] = (
    *(f"rotate_{c}_block_{d}" for c in COLORS for d in ("right", "left")),
    *(f"push_{c}_block_{d}" for c in COLORS for d in ("right", "left")),
    "move_slider_left", "move_slider_right", "open_drawer", "close_drawer",
    *(f"lift_{c}_block_{where}" for c in COLORS for where in ("table", "slider", "drawer")),
    "place_in_slider", "place_in_drawer", "push_into_drawer", "stack_block", "unstack_block",
    "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led",
)


def _tables() -> tuple[dict[str, list[str]], dict[str, str], dict[str, str]]:
    train: dict[str, list[str]] = {}
    val: dict[str, str] = {}
    early: dict[str, str] = {}
    for c in COLORS:
        for d in ("right", "left"):
            train[f"rotate_{c}_block_{d}"] = [t.format(c=c, d=d) for t in _ROTATE]
            train[f"push_{c}_block_{d}"] = [t.format(c=c, d=d) for t in _PUSH]
            early[f"rotate_{c}_block_{d}"] = f"rotate the {c} block to the {d}"
            val[f"rotate_{c}_block_{d}"] = f"take the {c} block and rotate it to the {d}"
            early[f"push_{c}_block_{d}"] = f"push the {c} block to the {d}"
            val[f"push_{c}_block_{d}"] = f"go push the {c} block {d}"
        train[f"lift_{c}_block_table"] = [t.format(c=c) for t in _LIFT_TABLE]
        train[f"lift_{c}_block_slider"] = [t.format(c=c) for t in _LIFT_SLIDER]
        train[f"lift_{c}_block_drawer"] = [t.format(c=c) for t in _LIFT_DRAWER]
        early[f"lift_{c}_block_table"], val[f"lift_{c}_block_table"] = f"pick up the {c} block", f"grasp and lift the {c} block"
        early[f"lift_{c}_block_slider"] = f"pick up the {c} block in the sliding cabinet"
        val[f"lift_{c}_block_slider"] = f"lift the {c} block from the sliding cabinet"
        early[f"lift_{c}_block_drawer"] = f"grasp the {c} block in the drawer"
        val[f"lift_{c}_block_drawer"] = f"Take the {c} block from the drawer"
    for d in ("left", "right"):
        train[f"move_slider_{d}"] = [t.format(d=d) for t in _SLIDER]
        early[f"move_slider_{d}"], val[f"move_slider_{d}"] = f"slide the door to the {d}", f"push the sliding door to the {d} side"
    train["open_drawer"] = [t.format(v="open", p="pull") for t in _DRAWER]
    train["close_drawer"] = [t.format(v="close", p="push") for t in _DRAWER]
    train["place_in_slider"] = _PLACE_SLIDER
    train["place_in_drawer"] = _PLACE_DRAWER
    train["push_into_drawer"] = [
        "push the object into the drawer", "push the block into the drawer", "slide the object into the drawer",
        "slide the block into the drawer", "sweep the object into the drawer", "sweep the block into the drawer",
        "push the object that it falls into the drawer",
    ]
    train["stack_block"] = [
        "stack blocks on top of each other", "stack the blocks", "stack the object on top of another object",
        "place the block on top of another block", "place the grasped block on top of another block",
        "put the grasped block on top of a block", "put the block on top of another block",
        "stack the block on top of another block",
    ]
    train["unstack_block"] = [
        "collapse the stacked blocks", "take off the stacked block", "unstack the blocks",
        "go to the tower of blocks and take off the top one", "remove a block from the stack",
        "take off the block that is on top of the other one", "remove the top block",
    ]
    train["turn_on_lightbulb"] = [t.format(s="on", u="up") for t in _LIGHTBULB]
    train["turn_off_lightbulb"] = [t.format(s="off", u="down") for t in _LIGHTBULB]
    train["turn_on_led"] = [t.format(s="on") for t in _LED]
    train["turn_off_led"] = [t.format(s="off") for t in _LED]
    pairs = {
        "open_drawer": ("open the drawer", "pull the handle to open the drawer"),
        "close_drawer": ("close the drawer", "push the handle to close the drawer"),
        "place_in_slider": ("put the block in the sliding cabinet", "store the grasped block in the sliding cabinet"),
        "place_in_drawer": ("put the block in the drawer", "store the grasped block in the drawer"),
        "push_into_drawer": ("push the block into the drawer", "slide the block that it falls into the drawer"),
        "stack_block": ("stack the blocks", "stack the grasped block"),
        "unstack_block": ("unstack the blocks", "remove the stacked block"),
        "turn_on_lightbulb": ("turn on the light bulb", "use the switch to turn on the light bulb"),
        "turn_off_lightbulb": ("turn off the light bulb", "use the switch to turn off the light bulb"),
        "turn_on_led": ("turn on the led light", "press the button to turn on the led light"),
        "turn_off_led": ("turn off the led light", "press the button to turn off the led light"),
    }
    for task, (first, later) in pairs.items():
        early[task], val[task] = first, later
    return train, val, early


_TRAIN, _VAL, _EARLY = _tables()
TRAIN_INSTRUCTIONS: dict[str, list[str]] = {t: list(_TRAIN[t]) for t in TASK_NAMES}
VALIDATION_INSTRUCTION: dict[str, str] = {t: _VAL[t] for t in TASK_NAMES}
EARLIER_VALIDATION_INSTRUCTION: dict[str, str] = {t: _EARLY[t] for t in TASK_NAMES}


def _norm(text: str) -> str:
    return re.sub(r"[^a-z0-9 ]+", "", re.sub(r"\s+", " ", str(text).lower())).strip()


_LOOKUP: dict[str, str] = {}
for _task in TASK_NAMES:
    for _text in [VALIDATION_INSTRUCTION[_task], EARLIER_VALIDATION_INSTRUCTION[_task], *TRAIN_INSTRUCTIONS[_task]]:
        key = _norm(_text)
        if key in _LOOKUP and _LOOKUP[key] != _task:  # pragma: no cover - guarded by a test
            raise RuntimeError(f"instruction {_text!r} is ambiguous ({_LOOKUP[key]} / {_task})")
        _LOOKUP[key] = _task


def task_for_instruction(text: str) -> str:
    """The task of a train or validation instruction (case and punctuation ignored), or a task name itself."""
    if text in VALIDATION_INSTRUCTION:
        return text
    key = _norm(text)
    if key in _LOOKUP:
        return _LOOKUP[key]
    raise ValueError(f"unknown CALVIN instruction {text!r}: use one of TRAIN_INSTRUCTIONS / VALIDATION_INSTRUCTION "
                     "in visaflow_core.datasets.calvin_tasks, or a task name")
