"""entities(): manipulator + CALVIN objects for all 34 tasks' train and validation instructions; SthV2 placeholders."""

import pytest
from visaflow_core.datasets.calvin_tasks import (
    COLORS,
    EARLIER_VALIDATION_INSTRUCTION,
    TASK_NAMES,
    TRAIN_INSTRUCTIONS,
    VALIDATION_INSTRUCTION,
)
from visaflow_core.entities import (
    canonical_name,
    entities,
    entity_names,
    normalize_phrase,
    sthv2_entities,
    task_objects,
)

#: both published validation files (the later one is used by CALVIN's evaluation)
VALIDATION = {t: [EARLIER_VALIDATION_INSTRUCTION[t], VALIDATION_INSTRUCTION[t]] for t in TASK_NAMES}


def _expected(task: str) -> list[str]:
    """Canonical object names of a CALVIN task, in OBJECT_ORDER."""
    color = next((c for c in COLORS if f"_{c}_" in task), None)
    drawer = ["drawer handle", "drawer"]
    if task.startswith(("rotate_", "push_")) and color or task.startswith("lift_") and task.endswith("_table"):
        return [f"{color} block"]
    if task.startswith("lift_") and task.endswith("_slider"):
        return [f"{color} block", "slider"]
    if task.startswith("lift_") and task.endswith("_drawer"):
        return [f"{color} block", *drawer]
    if task.startswith("move_slider"):
        return ["slider"]
    if task in ("open_drawer", "close_drawer"):
        return drawer
    if task == "place_in_slider":
        return ["block", "slider"]
    if task in ("place_in_drawer", "push_into_drawer"):
        return ["block", *drawer]
    if task in ("stack_block", "unstack_block"):
        return ["block"]
    if "lightbulb" in task:
        return ["switch", "lightbulb"]
    if "led" in task:
        return ["button", "led"]
    raise AssertionError(f"unknown CALVIN task {task}")


@pytest.mark.parametrize("split", ["train", "validation"])
def test_every_calvin_instruction(split):
    table = TRAIN_INSTRUCTIONS if split == "train" else VALIDATION
    assert len(table) == 34
    for task, instructions in table.items():
        for text in instructions:
            found = entities(text, "robot")
            assert found[0] == "gripper", text
            assert entity_names(text) == ["gripper", *_expected(task)], f"{task}: {text!r} -> {found}"
            assert len(found) == len(set(found)) == len(entity_names(text))
            assert [canonical_name(p) for p in found] == entity_names(text), f"{task}: {text!r} -> {found}"


def test_train_and_validation_ground_the_same_entities():
    """The policy trains on any paraphrase and is evaluated on the validation sentence: one entity set per task."""
    for task in TASK_NAMES:
        sets = {tuple(entity_names(t)) for t in TRAIN_INSTRUCTIONS[task] + VALIDATION[task]}
        assert len(sets) == 1, f"{task}: {sorted(sets)}"


def test_grounding_phrases_keep_the_instruction_words():
    assert entities("push the sliding door to the left side") == ["gripper", "sliding door"]
    assert entities("move the door to the left") == ["gripper", "door"]
    # jargon and implied parts get a phrase naming the visible thing
    assert entities("lift the red block lying in the slider") == ["gripper", "red block", "sliding door"]
    assert entities("place in slider") == ["gripper", "block", "sliding door"]
    assert entities("open the drawer") == ["gripper", "drawer handle", "drawer"]
    assert entities("turn on the yellow lamp") == ["gripper", "light switch", "yellow lamp"]
    assert entities("stack the object on top of another object") == ["gripper", "block"]
    assert [e.name for e in task_objects("slide up the switch")] == ["switch", "lightbulb"]
    assert canonical_name("The sliding door") == "slider" and canonical_name("pen") == "pen"


def test_order_manipulator_alternatives_and_no_object():
    assert entities("pull the handle to open the drawer") == ["gripper", "drawer handle", "drawer"]
    assert entities("press the button to turn on the led light") == ["gripper", "button", "led light"]
    assert entities("lift the red block", manipulator="robot arm") == ["robot arm", "red block"]
    assert entities("Lift The Red Block", "human") == ["hand", "red block"]
    assert entity_names("Lift The Red Cube", "human") == ["hand", "red block"]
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
    with pytest.raises(TypeError, match="str"):
        entity_names(None)
