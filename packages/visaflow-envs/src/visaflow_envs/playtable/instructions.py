"""Language for the 34 tasks: CALVIN-style training paraphrases and one validation instruction per task.

The validation wording follows CALVIN's ``new_playtable_validation.yaml``; the training paraphrases
follow the style of ``new_playtable.yaml`` (several per task, none equal to the validation one).
"""

from __future__ import annotations

import re

from .tasks import TASK_NAMES

COLORS = ("red", "blue", "pink")


def _block_tasks() -> tuple[dict[str, str], dict[str, list[str]]]:
    val: dict[str, str] = {}
    train: dict[str, list[str]] = {}
    for c in COLORS:
        for side in ("right", "left"):
            val[f"rotate_{c}_block_{side}"] = f"take the {c} block and rotate it to the {side}"
            train[f"rotate_{c}_block_{side}"] = [
                f"grasp the {c} block and turn it {side}", f"rotate the {c} block to the {side}",
                f"turn the {c} block towards the {side}", f"pick up the {c} block and rotate it {side}",
                f"take the {c} block and turn it to the {side}", f"rotate the {c} block {side}wards",
                f"grab the {c} block, rotate it to the {side}", f"twist the {c} block to the {side}",
            ]
            val[f"push_{c}_block_{side}"] = f"go push the {c} block {side}"
            train[f"push_{c}_block_{side}"] = [
                f"push the {c} block to the {side}", f"slide the {c} block towards the {side}",
                f"push the {c} block {side}", f"move the {c} block to the {side} by pushing it",
                f"go slide the {c} block to the {side}", f"nudge the {c} block {side}",
                f"push the {c} block towards the {side} side", f"slide the {c} block to the {side} side",
            ]
        val[f"lift_{c}_block_table"] = f"grasp and lift the {c} block"
        train[f"lift_{c}_block_table"] = [
            f"pick up the {c} block from the table", f"lift the {c} block", f"grasp the {c} block and lift it up",
            f"take the {c} block from the table", f"pick up the {c} block", f"lift the {c} block off the table",
            f"grab the {c} block and raise it", f"hold the {c} block up in the air",
        ]
        val[f"lift_{c}_block_slider"] = f"lift the {c} block from the sliding cabinet"
        train[f"lift_{c}_block_slider"] = [
            f"pick up the {c} block in the sliding cabinet", f"take the {c} block from the slider",
            f"grasp the {c} block in the cabinet and lift it", f"lift the {c} block from the shelf",
            f"pick the {c} block out of the sliding cabinet", f"take the {c} block out of the cabinet",
            f"lift the {c} block lying in the slider", f"grab the {c} block from the sliding cabinet",
        ]
        val[f"lift_{c}_block_drawer"] = f"take the {c} block from the drawer"
        train[f"lift_{c}_block_drawer"] = [
            f"pick up the {c} block in the drawer", f"lift the {c} block from the drawer",
            f"grasp the {c} block lying in the drawer", f"take the {c} block out of the drawer",
            f"pick the {c} block out of the drawer", f"grab the {c} block from the drawer and lift it",
            f"lift the {c} block out of the drawer", f"get the {c} block from the drawer",
        ]
    return val, train


_VAL, _TRAIN = _block_tasks()
_VAL.update({
    "move_slider_left": "push the sliding door to the left side",
    "move_slider_right": "push the sliding door to the right side",
    "open_drawer": "pull the handle to open the drawer",
    "close_drawer": "push the handle to close the drawer",
    "place_in_slider": "store the grasped block in the sliding cabinet",
    "place_in_drawer": "store the grasped block in the drawer",
    "push_into_drawer": "push the block into the drawer",
    "stack_block": "stack the blocks on top of each other",
    "unstack_block": "remove the stacked block",
    "turn_on_lightbulb": "use the switch to turn on the light bulb",
    "turn_off_lightbulb": "use the switch to turn off the light bulb",
    "turn_on_led": "press the button to turn on the led light",
    "turn_off_led": "press the button to turn off the led light",
})
_TRAIN.update({
    "move_slider_left": ["slide the door to the left", "move the sliding door left", "push the slider to the left",
                         "slide the cabinet door to the left side", "move the slider to the left",
                         "open the sliding door on the left", "shift the sliding door to the left",
                         "go slide the door left"],
    "move_slider_right": ["slide the door to the right", "move the sliding door right", "push the slider to the right",
                          "slide the cabinet door to the right side", "move the slider to the right",
                          "open the sliding door on the right", "shift the sliding door to the right",
                          "go slide the door right"],
    "open_drawer": ["open the drawer", "pull the drawer open", "grasp the handle and open the drawer",
                    "pull out the drawer", "open the drawer by its handle", "slide the drawer open",
                    "go open the drawer", "pull the drawer handle"],
    "close_drawer": ["close the drawer", "push the drawer shut", "push the drawer in", "shut the drawer",
                     "close the drawer by pushing its handle", "slide the drawer closed", "go close the drawer",
                     "push the drawer closed"],
    "place_in_slider": ["put the block into the sliding cabinet", "place the block in the slider",
                        "store the block in the cabinet", "put the grasped object into the sliding cabinet",
                        "place the grasped block on the shelf of the cabinet", "drop the block in the sliding cabinet",
                        "put the object you hold into the cabinet", "place the block inside the slider"],
    "place_in_drawer": ["put the block into the drawer", "place the block in the drawer",
                        "store the block in the drawer", "put the grasped object into the drawer",
                        "drop the block in the drawer", "put the object you hold into the drawer",
                        "place the grasped block inside the drawer", "leave the block in the drawer"],
    "push_into_drawer": ["slide the block into the drawer", "push the object into the drawer",
                         "move the block into the drawer", "put the block in the drawer from the table",
                         "sweep the block into the drawer", "get the block into the drawer",
                         "push a block so that it falls into the drawer", "shove the block into the open drawer"],
    "stack_block": ["stack the blocks", "put one block on top of another", "place a block on another block",
                    "build a tower of two blocks", "stack a block on top of another one",
                    "put the block on top of the other block", "pile up the blocks", "place one block onto another"],
    "unstack_block": ["take the top block off the stack", "unstack the blocks", "remove the block from the stack",
                      "take off the stacked block", "put the top block back on the table", "take down the stacked block",
                      "separate the stacked blocks", "lift the top block off the other one"],
    "turn_on_lightbulb": ["turn on the light bulb", "switch on the yellow light", "move the switch to turn on the lamp",
                          "slide the switch up to turn on the light bulb", "toggle the switch to light the bulb",
                          "turn the yellow lamp on", "switch the light bulb on", "use the switch so the bulb lights up"],
    "turn_off_lightbulb": ["turn off the light bulb", "switch off the yellow light",
                           "move the switch to turn off the lamp", "slide the switch down to turn off the light bulb",
                           "toggle the switch to darken the bulb", "turn the yellow lamp off", "switch the light bulb off",
                           "use the switch so the bulb goes dark"],
    "turn_on_led": ["turn on the led", "press the button to switch on the green light", "push the button",
                    "turn the green light on", "press the button so the led lights up", "switch on the led",
                    "push down the button to turn on the led", "toggle the button to turn the green lamp on"],
    "turn_off_led": ["turn off the led", "press the button to switch off the green light", "push the button again",
                     "turn the green light off", "press the button so the led goes dark", "switch off the led",
                     "push down the button to turn off the led", "toggle the button to turn the green lamp off"],
})

TRAIN_INSTRUCTIONS: dict[str, list[str]] = {t: list(_TRAIN[t]) for t in TASK_NAMES}
VALIDATION_INSTRUCTION: dict[str, str] = {t: _VAL[t] for t in TASK_NAMES}


def _norm(text: str) -> str:
    return re.sub(r"[^a-z0-9 ]+", "", re.sub(r"\s+", " ", str(text).lower())).strip()


_LOOKUP: dict[str, str] = {}
for _task in TASK_NAMES:
    for _text in [VALIDATION_INSTRUCTION[_task], *TRAIN_INSTRUCTIONS[_task]]:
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
    raise ValueError(f"unknown playtable instruction {text!r}: use one of TRAIN_INSTRUCTIONS / VALIDATION_INSTRUCTION "
                     "in visaflow_envs.playtable.instructions, or a task name")
