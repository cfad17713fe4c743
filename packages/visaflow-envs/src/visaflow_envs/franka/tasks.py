"""The paper's real-world tasks: MoveContainer, PickEggplant and the sequence MoveContainer -> PickEggplant.

Success checks are functions of the reset-time info and the current info (``FrankaEnv.get_info()``), like
CALVIN's: the end state must hold and the start state must not already have held it.

- ``move_container``: the container's centre lies within :data:`TARGET_TOLERANCE` of the target region's
  centre and the container is upright.
- ``pick_eggplant``: the eggplant rests inside the container (its centre inside the inner walls, below the
  rim) and the gripper has let go of it.
- ``move_container->pick_eggplant``: the two in order in one episode; each subtask is judged against the
  state at its own start (see ``visaflow_envs.franka.evaluate``).

Initial positions: :func:`sample_scene` draws a seeded layout; :func:`initial_scenes` gives the 12 fixed
layouts per task the evaluation uses (the paper's "12 different initial positions").
"""

from __future__ import annotations

from typing import Any

import numpy as np
from visaflow_core.rotations import euler_to_matrix

from visaflow_envs.franka.scene import CONTAINER_HALF, CONTAINER_THICK, CONTAINER_WALL, EGGPLANT_RADIUS

TASKS = ("move_container", "pick_eggplant")
SEQUENCE = ("move_container", "pick_eggplant")
SEQUENCE_NAME = "->".join(SEQUENCE)
INSTRUCTIONS = {
    "move_container": "move the container to the target region",
    "pick_eggplant": "pick up the eggplant and put it in the container",
}
#: steps per subtask (CALVIN uses 360 at 30 Hz)
EPISODE_LENGTH = 360
#: container centre to target centre, metres
TARGET_TOLERANCE = 0.05
#: the target region's centre (x, y) on the table
TARGET_XY = (0.54, 0.15)


def check_task(task: str) -> str:
    """Return task if it names a task or the sequence, else raise ValueError listing the names."""
    if task not in TASKS and task != SEQUENCE_NAME:
        raise ValueError(f"unknown franka task {task!r}; choose one of {', '.join((*TASKS, SEQUENCE_NAME))}")
    return task


def task_of_instruction(instruction: str) -> str:
    """A task name or one of :data:`INSTRUCTIONS`' sentences (case and surrounding space ignored) -> task."""
    text = instruction.strip().lower().rstrip(".")
    if text in TASKS:
        return text
    for task, sentence in INSTRUCTIONS.items():
        if text == sentence:
            return task
    raise ValueError(
        f"no franka task has the instruction {instruction!r}; known: {sorted(INSTRUCTIONS.values())}"
    )


def container_in_target(info: dict[str, Any]) -> bool:
    """Container upright with its centre within TARGET_TOLERANCE of the target centre."""
    roll, pitch = info["container_euler"][:2]
    upright = abs(roll) < 0.3 and abs(pitch) < 0.3
    return bool(upright and np.linalg.norm(info["container_pos"][:2] - info["target_xy"]) <= TARGET_TOLERANCE)


def eggplant_in_container(info: dict[str, Any]) -> bool:
    """Eggplant centre inside the container's inner walls, below its rim, and not held by the gripper."""
    rot = euler_to_matrix(info["container_euler"])
    local = rot.T @ (info["eggplant_pos"] - info["container_pos"])
    hx, hy = CONTAINER_HALF
    inside = (
        abs(local[0]) <= hx and abs(local[1]) <= hy and 0.0 < local[2] <= CONTAINER_WALL + CONTAINER_THICK
    )
    return bool(inside and not info["eggplant_grasped"])


_CONDITIONS = {"move_container": container_in_target, "pick_eggplant": eggplant_in_container}


def task_success(task: str, start_info: dict[str, Any], end_info: dict[str, Any]) -> bool:
    """Whether `task` was achieved between the two states (the sequence: both conditions at the end)."""
    check_task(task)
    names = SEQUENCE if task == SEQUENCE_NAME else (task,)
    return all(_CONDITIONS[t](end_info) and not _CONDITIONS[t](start_info) for t in names)


def make_scene_obs(
    container: tuple[float, float, float], eggplant: tuple[float, float, float], target_xy=TARGET_XY
) -> np.ndarray:
    """container (x, y, yaw), eggplant (x, y, yaw), target (x, y) -> scene_obs (24,) resting on the table."""
    out = np.zeros(24)
    out[0:3] = (container[0], container[1], 0.001)
    out[5] = container[2]
    out[6:9] = (eggplant[0], eggplant[1], EGGPLANT_RADIUS + 0.001)
    out[11] = eggplant[2]
    out[12:14] = target_xy
    return out


def sample_scene(rng: np.random.Generator, task: str | None) -> np.ndarray:
    """A seeded layout for `task` -> scene_obs (24,).

    move_container and the sequence: the container starts 0.2-0.3 m from the target (-y side);
    pick_eggplant: the container starts in the target region. The eggplant lies near the robot (x 0.30-0.33 m).
    """
    if task == "pick_eggplant":
        container = (
            TARGET_XY[0] + rng.uniform(-0.025, 0.025),
            TARGET_XY[1] + rng.uniform(-0.025, 0.025),
            rng.uniform(-0.25, 0.25),
        )
    else:
        container = (rng.uniform(0.51, 0.58), rng.uniform(-0.16, -0.08), rng.uniform(-0.25, 0.25))
    eggplant = (rng.uniform(0.30, 0.33), rng.uniform(-0.12, 0.22), rng.uniform(-np.pi / 2, np.pi / 2))
    return make_scene_obs(container, eggplant)


def initial_scenes(task: str) -> list[np.ndarray]:
    """The 12 fixed initial layouts of `task` (the sequence uses move_container's) -> 12 scene_obs (24,).

    A 3 x 4 grid over the container's start (x, y; pick_eggplant: offsets inside the target region),
    with container yaw and the eggplant's position and yaw varied across the grid.
    """
    check_task(task)
    scenes = []
    for i in range(12):
        col, row = i % 3, i // 3
        yaw = (-0.2, 0.0, 0.2)[(col + row) % 3]
        if task == "pick_eggplant":
            container = (
                TARGET_XY[0] + (-0.02, 0.0, 0.02)[col],
                TARGET_XY[1] + (-0.02, -0.007, 0.007, 0.02)[row],
                yaw,
            )
        else:
            container = ((0.52, 0.545, 0.57)[col], (-0.15, -0.12, -0.10, -0.08)[row], yaw)
        eggplant = ((0.30, 0.315, 0.33)[row % 3], -0.1 + 0.03 * i, -1.4 + 0.25 * i)
        scenes.append(make_scene_obs(container, eggplant))
    return scenes
