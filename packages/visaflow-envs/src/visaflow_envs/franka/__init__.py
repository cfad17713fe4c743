"""MuJoCo Franka Panda tabletop scene with the paper's real-world tasks (MoveContainer, PickEggplant)."""

from visaflow_envs.franka.env import ENTITY_NAMES, SCENE_OBS_LAYOUT, FrankaEnv
from visaflow_envs.franka.tasks import INSTRUCTIONS, SEQUENCE_NAME, TASKS, task_success

__all__ = [
    "ENTITY_NAMES",
    "INSTRUCTIONS",
    "SCENE_OBS_LAYOUT",
    "SEQUENCE_NAME",
    "TASKS",
    "FrankaEnv",
    "task_success",
]
