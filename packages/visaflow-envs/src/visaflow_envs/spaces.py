"""gymnasium spaces of CALVIN's observation layout and relative action, shared by the playtable and Franka envs.

Bounds are given where the value is bounded by construction (pixels, entity ids, euler angles, light
states, the last gripper action, depth between the clipping planes) and are infinite where physics
bounds it only loosely (positions, joint angles, gripper width).
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

INF = math.inf
#: euler xyz as both envs report it: roll and yaw from atan2, pitch from asin
EULER_LOW, EULER_HIGH = (-math.pi, -math.pi / 2, -math.pi), (math.pi, math.pi / 2, math.pi)


def rgb(size: int) -> spaces.Box:
    """uint8 (size, size, 3) in [0, 255]."""
    return spaces.Box(0, 255, (size, size, 3), np.uint8)


def segmentation(size: int, entity_names: dict[int, str]) -> spaces.Box:
    """int16 (size, size) entity ids in [0, max id] (0: background)."""
    return spaces.Box(0, max(entity_names), (size, size), np.int16)


def depth(size: int, near: float, far: float) -> spaces.Box:
    """float32 (size, size) metres between the camera's clipping planes."""
    return spaces.Box(near, far, (size, size), np.float32)


def box(low, high) -> spaces.Box:
    """float64 vector with per-element bounds."""
    return spaces.Box(np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64), dtype=np.float64)


def robot_obs() -> spaces.Box:
    """(15,) CALVIN robot_obs: tcp xyz, tcp euler xyz, gripper width, 7 arm joints, last gripper action (+/-1)."""
    return box((-INF,) * 3 + EULER_LOW + (-INF,) * 8 + (-1.0,), (INF,) * 3 + EULER_HIGH + (INF,) * 8 + (1.0,))


def relative_action() -> spaces.Box:
    """(7,) CALVIN rel_actions: tcp delta xyz * 50, euler delta * 20, gripper (>= 0 open), each in [-1, 1]."""
    return spaces.Box(-1.0, 1.0, (7,), np.float64)
