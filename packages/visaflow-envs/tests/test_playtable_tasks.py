"""The 34 task checks, each with a positive and a negative start/end pair (CALVIN oracle semantics)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from visaflow_core.datasets import calvin_tasks
from visaflow_core.datasets.calvin_tasks import (
    EARLIER_VALIDATION_INSTRUCTION,
    TRAIN_INSTRUCTIONS,
    VALIDATION_INSTRUCTION,
    task_for_instruction,
)
from visaflow_core.rotations import axis_angle, quat_mul
from visaflow_envs.playtable.tasks import TASK_NAMES, get_task_info, get_task_info_for_set


def quat_z(deg: float, tilt_x: float = 0.0) -> np.ndarray:
    """xyzw quaternion of Rz(deg) * Rx(tilt_x) (degrees)."""
    return quat_mul(axis_angle([0, 0, 1], math.radians(deg)), axis_angle([1, 0, 0], math.radians(tilt_x)))


def base_info() -> dict:
    blocks = {f"{c}_block": {"pos": np.array([x, -0.2, 0.4825]), "orn": quat_z(0), "contacts": frozenset({"table"})}
              for c, x in zip(("red", "blue", "pink"), (-0.15, 0.0, 0.15))}
    return {"scene": "D", "joints": {"slider": 0.0, "drawer": 0.0, "button": 0.0, "switch": 0.0},
            "lights": {"led": 0, "lightbulb": 0}, "blocks": blocks, "grasped": []}


def edit(info: dict, block: str | None = None, **changes) -> dict:
    out = copy.deepcopy(info)
    for key, value in changes.items():
        if block is not None:
            out["blocks"][block][key] = value
        elif key in out["joints"]:
            out["joints"][key] = value
        else:
            out["lights"][key] = value
    return out


def cases(task: str):
    """(start, positive end, negative end) for one task."""
    s = base_info()
    parts = task.split("_")
    if parts[0] == "rotate":
        b, deg = f"{parts[1]}_block", (-70 if parts[3] == "right" else 70)
        pos = edit(s, b, orn=quat_z(deg))
        return s, pos, edit(s, b, orn=quat_z(-deg))
    if parts[0] == "push" and parts[1] != "into":
        b, dx = f"{parts[1]}_block", (0.12 if parts[3] == "right" else -0.12)
        p0 = s["blocks"][b]["pos"]
        return s, edit(s, b, pos=p0 + [dx, 0, 0]), edit(s, b, pos=p0 + [dx, 0, 0], contacts=frozenset({"robot"}))
    if task.startswith("move_slider"):
        if task.endswith("left"):
            return s, edit(s, slider=0.2), edit(s, slider=0.1)
        s = edit(s, slider=0.27)
        return s, edit(s, slider=0.05), edit(s, slider=0.2)
    if task == "open_drawer":
        return s, edit(s, drawer=0.2), edit(s, drawer=0.1)
    if task == "close_drawer":
        s = edit(s, drawer=0.2)
        return s, edit(s, drawer=0.0), edit(s, drawer=0.15)
    if parts[0] == "lift":
        b, where = f"{parts[1]}_block", parts[3]
        surface = {"table": "table", "slider": "plank", "drawer": "drawer"}[where]
        s = edit(s, b, contacts=frozenset({surface, "robot"}))
        p0 = s["blocks"][b]["pos"]
        held = edit(s, b, pos=p0 + [0, 0, 0.08], contacts=frozenset({"robot"}))
        return s, held, edit(s, b, pos=p0 + [0, 0, 0.08], contacts=frozenset({"robot", "blue_block" if parts[1] != "blue" else "red_block"}))
    if task in ("place_in_slider", "place_in_drawer"):
        surface = "plank" if task.endswith("slider") else "drawer"
        s = edit(s, "red_block", pos=np.array([0.0, 0.0, 0.6]), contacts=frozenset({"robot"}))
        end = edit(s, "red_block", contacts=frozenset({surface}))
        return s, end, edit(s, "red_block", contacts=frozenset({surface, "robot"}))
    if task == "push_into_drawer":
        end = edit(s, "pink_block", contacts=frozenset({"drawer"}))
        return s, end, edit(s, "pink_block", contacts=frozenset({"drawer", "robot"}))
    if task == "stack_block":
        end = edit(s, "red_block", pos=np.array([0.0, -0.2, 0.528]), contacts=frozenset({"blue_block"}))
        end["blocks"]["blue_block"]["contacts"] = frozenset({"table", "red_block"})
        neg = edit(end, "red_block", contacts=frozenset({"blue_block", "robot"}))
        return s, end, neg
    if task == "unstack_block":
        s = edit(s, "red_block", pos=np.array([0.0, -0.2, 0.528]), contacts=frozenset({"blue_block"}))
        end = edit(s, "red_block", pos=np.array([-0.15, -0.2, 0.4825]), contacts=frozenset({"table"}))
        return s, end, edit(s, "red_block", contacts=frozenset({"blue_block", "robot"}))
    light = "lightbulb" if "lightbulb" in task else "led"
    on = "_on_" in task
    s = edit(s, **{light: 0 if on else 1})
    return s, edit(s, **{light: 1 if on else 0}), s


def test_34_calvin_task_names():
    assert len(TASK_NAMES) == 34 == len(set(TASK_NAMES))
    for name in ("rotate_red_block_right", "push_pink_block_left", "move_slider_left", "open_drawer",
                 "lift_blue_block_drawer", "place_in_slider", "push_into_drawer", "stack_block", "unstack_block",
                 "turn_off_lightbulb", "turn_on_led"):
        assert name in TASK_NAMES


@pytest.mark.parametrize("task", TASK_NAMES)
def test_task_check_positive_and_negative(task):
    start, pos, neg = cases(task)
    assert get_task_info_for_set(start, pos, {task}) == {task}
    assert get_task_info_for_set(start, neg, {task}) == set()
    assert task not in get_task_info(start, start)


def test_rotation_needs_small_tilt_and_position_change():
    s = base_info()
    tilted = edit(s, "red_block", orn=quat_z(-70, tilt_x=40))
    moved = edit(s, "red_block", orn=quat_z(-70), pos=s["blocks"]["red_block"]["pos"] + [0.15, 0, 0])
    held = edit(s, "red_block", orn=quat_z(-70), contacts=frozenset({"robot"}))
    for end in (tilted, moved, held):
        assert not get_task_info_for_set(s, end, {"rotate_red_block_right"})


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown playtable tasks"):
        get_task_info_for_set(base_info(), base_info(), {"fly_away"})


def test_instructions_cover_every_task_and_map_back():
    assert TASK_NAMES == calvin_tasks.TASK_NAMES  # the playtable implements CALVIN's tasks, in the same order
    assert list(VALIDATION_INSTRUCTION) == list(TASK_NAMES) == list(TRAIN_INSTRUCTIONS)
    assert VALIDATION_INSTRUCTION["open_drawer"] == "pull the handle to open the drawer"
    assert VALIDATION_INSTRUCTION["turn_on_led"] == "press the button to turn on the led light"
    for task in TASK_NAMES:
        assert len(TRAIN_INSTRUCTIONS[task]) >= 5
        assert VALIDATION_INSTRUCTION[task] not in TRAIN_INSTRUCTIONS[task]
        assert task_for_instruction(VALIDATION_INSTRUCTION[task].upper() + ".") == task
        assert all(task_for_instruction(t) == task for t in TRAIN_INSTRUCTIONS[task])
        assert task_for_instruction(EARLIER_VALIDATION_INSTRUCTION[task]) == task
        assert task_for_instruction(task) == task
    with pytest.raises(ValueError, match="unknown CALVIN instruction"):
        task_for_instruction("make me a sandwich")
