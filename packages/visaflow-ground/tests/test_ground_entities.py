"""entities(): manipulator + CALVIN objects for all 34 tasks' train and validation instructions; SthV2 placeholders."""

import importlib.util
from pathlib import Path

import pytest
from visaflow_ground import entities, normalize_phrase, sthv2_entities

_spec = importlib.util.spec_from_file_location("calvin_instructions", Path(__file__).with_name("calvin_instructions.py"))
calvin = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(calvin)


def _expected(task: str) -> tuple[set[str], set[str]]:
    """(required, allowed) object entities of a CALVIN task."""
    color = next((c for c in calvin.COLORS if f"_{c}_" in task), None)
    if task.startswith(("rotate_", "push_")) and color or task.startswith("lift_") and task.endswith("_table"):
        return {f"{color} block"}, {f"{color} block"}
    if task.startswith("lift_") and task.endswith("_slider"):
        return {f"{color} block", "slider"}, {f"{color} block", "slider"}
    if task.startswith("lift_") and task.endswith("_drawer"):
        return {f"{color} block", "drawer"}, {f"{color} block", "drawer"}
    if task.startswith("move_slider"):
        return {"slider"}, {"slider"}
    if task in ("open_drawer", "close_drawer"):
        return set(), {"drawer", "drawer handle"}
    if task == "place_in_slider":
        return {"slider"}, {"slider", "block"}
    if task == "place_in_drawer":
        return {"drawer"}, {"drawer", "block"}
    if task == "push_into_drawer":
        return {"block", "drawer"}, {"block", "drawer"}
    if task in ("stack_block", "unstack_block"):
        return {"block"}, {"block"}
    if "lightbulb" in task:
        return set(), {"switch", "lightbulb"}
    if "led" in task:
        return set(), {"button", "led"}
    raise AssertionError(f"unknown CALVIN task {task}")


@pytest.mark.parametrize("split", ["train", "validation"])
def test_every_calvin_instruction(split):
    table = calvin.TRAIN if split == "train" else calvin.VALIDATION
    assert len(table) == 34
    for task, instructions in table.items():
        required, allowed = _expected(task)
        for text in instructions:
            found = entities(text, "robot")
            assert found[0] == "gripper", text
            objects = set(found[1:])
            assert objects, f"{task}: no object in {text!r}"
            assert required <= objects <= allowed, f"{task}: {text!r} -> {found}"
            assert len(found) == len(set(found))


def test_order_manipulator_alternatives_and_no_object():
    assert entities("pull the handle to open the drawer") == ["gripper", "drawer handle", "drawer"]
    assert entities("press the button to turn on the led light") == ["gripper", "button", "led"]
    assert entities("lift the red block", manipulator="robot arm") == ["robot arm", "red block"]
    assert entities("Lift The Red Block", "human") == ["hand", "red block"]
    assert entities("wave around", "robot") == ["gripper"]
    assert entities("", "human") == ["hand"]


def test_franka_instructions():
    assert entities("move the container to the target region") == ["gripper", "container", "target region"]
    assert entities("pick up the eggplant and put it in the container") == ["gripper", "eggplant", "container"]


def test_sthv2_placeholders():
    entry = {"id": "41775", "label": "Moving part of drawer", "template": "Moving part of [something]", "placeholders": ["drawer"]}
    assert sthv2_entities(entry) == ["hand", "drawer"]
    entry = {"label": "Putting a pen into the cup", "template": "Putting [something] into [something]",
             "placeholders": ["a pen", "the cup"]}
    assert sthv2_entities(entry) == ["hand", "pen", "cup"]
    assert entities("Pushing red block from left to right", "human") == ["hand", "red block"]
    assert entities("Moving hand", "human", placeholders=["hand", ""]) == ["hand"]
    assert normalize_phrase("  The  Red_Block. ") == "red block"


def test_bad_input():
    with pytest.raises(ValueError, match="domain"):
        entities("lift the red block", "dog")
    with pytest.raises(TypeError, match="str"):
        entities(["lift"], "robot")
    with pytest.raises(KeyError, match="placeholders"):
        sthv2_entities({"label": "Moving part of drawer"})
    with pytest.raises(ValueError, match="manipulator"):
        entities("lift", manipulator="  ")
