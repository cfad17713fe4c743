"""The 34 CALVIN tasks as changes between two `PlaytableEnv.get_info()` dicts (CALVIN's `Tasks` oracle).

Each check reads the start and end info: joint values (``joints``), light states (``lights``) and per
block ``pos`` (3,), ``orn`` quaternion xyzw (4,) and ``contacts`` (names of touching bodies: "table",
"plank" (slider shelf), "drawer", "robot", other blocks, ...).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from functools import partial

import numpy as np
from visaflow_core.datasets.calvin_tasks import COLORS
from visaflow_core.rotations import matrix_to_euler, quat_to_mat

BLOCK_NAMES = tuple(f"{c}_block" for c in COLORS)
SURFACES = frozenset({"table", "plank", "drawer"})


def relative_euler_deg(q0, q1) -> tuple[float, float, float]:
    """Extrinsic xyz euler (deg) of the world-frame rotation taking quaternion q0 (xyzw) to q1, like CALVIN."""
    x, y, z = np.degrees(matrix_to_euler(quat_to_mat(q1) @ quat_to_mat(q0).T))
    return float(x), float(y), float(z)


def rotate_object(block: str, z_degrees: float, start: dict, end: dict, xy_threshold: float = 30.0) -> bool:
    """Yaw changes past z_degrees, tilt < 30 deg, moved < 0.1 m, resting on something besides the robot."""
    b0, b1 = start["blocks"][block], end["blocks"][block]
    if np.linalg.norm(b1["pos"] - b0["pos"]) > 0.1 or not (b1["contacts"] - {"robot"}):
        return False
    x, y, z = relative_euler_deg(b0["orn"], b1["orn"])
    if abs(x) >= xy_threshold or abs(y) >= xy_threshold:
        return False
    return z > z_degrees if z_degrees > 0 else z < z_degrees


def push_object(block: str, x_direction: float, start: dict, end: dict) -> bool:
    """Block x moves past x_direction (m) while touching the table at start and end."""
    b0, b1 = start["blocks"][block], end["blocks"][block]
    if "table" not in b0["contacts"] or "table" not in b1["contacts"]:
        return False
    dx = b1["pos"][0] - b0["pos"][0]
    return dx > x_direction if x_direction > 0 else dx < x_direction


def move_door_relative(joint: str, threshold: float, start: dict, end: dict) -> bool:
    """Joint value changes past threshold (signed)."""
    d = end["joints"][joint] - start["joints"][joint]
    return d > threshold if threshold > 0 else d < threshold


def lift_object(block: str, z_direction: float, surface: str, start: dict, end: dict) -> bool:
    """Block rises > z_direction from the given surface and only the robot touches it at the end."""
    b0, b1 = start["blocks"][block], end["blocks"][block]
    return (b1["pos"][2] - b0["pos"][2] > z_direction and surface in b0["contacts"]
            and b1["contacts"] == frozenset({"robot"}))


def place_object(surface: str, start: dict, end: dict) -> bool:
    """A block held by the robot alone at the start rests released on the surface at the end."""
    for name in start["blocks"]:
        c0, c1 = start["blocks"][name]["contacts"], end["blocks"][name]["contacts"]
        if c0 == frozenset({"robot"}) and surface in c1 and "robot" not in c1:
            return True
    return False


def push_object_into(surface_from: str, surface_to: str, start: dict, end: dict) -> bool:
    """A block on surface_from at the start lies on surface_to, untouched by the robot, at the end."""
    for name in start["blocks"]:
        c0, c1 = start["blocks"][name]["contacts"], end["blocks"][name]["contacts"]
        if surface_from in c0 and surface_to not in c0 and surface_to in c1 and "robot" not in c1:
            return True
    return False


def _on_top(info: dict, upper: str, lower: str) -> bool:
    bu, bl = info["blocks"][upper], info["blocks"][lower]
    return lower in bu["contacts"] and bu["pos"][2] > bl["pos"][2] + 0.02


def stack_objects(start: dict, end: dict) -> bool:
    """A block not on another block at the start rests (released) on top of another at the end."""
    for up in start["blocks"]:
        for low in start["blocks"]:
            if up != low and not _on_top(start, up, low) and _on_top(end, up, low) \
                    and "robot" not in end["blocks"][up]["contacts"] and not (end["blocks"][up]["contacts"] & SURFACES):
                return True
    return False


def unstack_objects(start: dict, end: dict) -> bool:
    """A block stacked on another at the start no longer touches it and rests on a surface at the end."""
    for up in start["blocks"]:
        for low in start["blocks"]:
            if up != low and _on_top(start, up, low):
                c1 = end["blocks"][up]["contacts"]
                if low not in c1 and c1 & SURFACES:
                    return True
    return False


def toggle_light(light: str, start_state: int, end_state: int, start: dict, end: dict) -> bool:
    """The light's logical state goes from start_state to end_state."""
    return start["lights"][light] == start_state and end["lights"][light] == end_state


def _build() -> dict[str, Callable[[dict, dict], bool]]:
    tasks: dict[str, Callable[[dict, dict], bool]] = {}
    for c in COLORS:
        tasks[f"rotate_{c}_block_right"] = partial(rotate_object, f"{c}_block", -60.0)
        tasks[f"rotate_{c}_block_left"] = partial(rotate_object, f"{c}_block", 60.0)
    for c in COLORS:
        tasks[f"push_{c}_block_right"] = partial(push_object, f"{c}_block", 0.1)
        tasks[f"push_{c}_block_left"] = partial(push_object, f"{c}_block", -0.1)
    tasks["move_slider_left"] = partial(move_door_relative, "slider", 0.15)
    tasks["move_slider_right"] = partial(move_door_relative, "slider", -0.15)
    tasks["open_drawer"] = partial(move_door_relative, "drawer", 0.12)
    tasks["close_drawer"] = partial(move_door_relative, "drawer", -0.12)
    for c in COLORS:
        tasks[f"lift_{c}_block_table"] = partial(lift_object, f"{c}_block", 0.05, "table")
        tasks[f"lift_{c}_block_slider"] = partial(lift_object, f"{c}_block", 0.03, "plank")
        tasks[f"lift_{c}_block_drawer"] = partial(lift_object, f"{c}_block", 0.05, "drawer")
    tasks["place_in_slider"] = partial(place_object, "plank")
    tasks["place_in_drawer"] = partial(place_object, "drawer")
    tasks["push_into_drawer"] = partial(push_object_into, "table", "drawer")
    tasks["stack_block"] = stack_objects
    tasks["unstack_block"] = unstack_objects
    tasks["turn_on_lightbulb"] = partial(toggle_light, "lightbulb", 0, 1)
    tasks["turn_off_lightbulb"] = partial(toggle_light, "lightbulb", 1, 0)
    tasks["turn_on_led"] = partial(toggle_light, "led", 0, 1)
    tasks["turn_off_led"] = partial(toggle_light, "led", 1, 0)
    return tasks


TASKS = _build()
TASK_NAMES: tuple[str, ...] = tuple(TASKS)
TASK_TO_ID = {name: i for i, name in enumerate(TASK_NAMES)}


def get_task_info(start_info: dict, end_info: dict) -> set[str]:
    """Every task whose change happened between start_info and end_info."""
    return {name for name, fn in TASKS.items() if fn(start_info, end_info)}


def get_task_info_for_set(start_info: dict, end_info: dict, task_filter: Iterable[str]) -> set[str]:
    """The tasks of task_filter that happened between start_info and end_info (CALVIN's oracle)."""
    wanted = set(task_filter)
    unknown = wanted - set(TASKS)
    if unknown:
        raise ValueError(f"unknown playtable tasks {sorted(unknown)}; see visaflow_envs.playtable.tasks.TASK_NAMES")
    return {name for name in wanted if TASKS[name](start_info, end_info)}
