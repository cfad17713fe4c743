"""Scripted experts for the Franka tasks, as a Policy reading robot_obs (15,) and scene_obs (24,) only.

MoveContainer drags: the gripper grasps the middle of the container's trailing wall and slides the
container over the table until its centre is on the target's, then lets go (re-grasping if the wall slips).
PickEggplant grasps the eggplant across its axis, lifts it, turns it to the container's long axis, lowers
it inside and lets go (and retries the grasp if the eggplant did not come up).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from visaflow_core.rotations import euler_to_matrix

from visaflow_envs.franka.env import MAX_REL_ORN, MAX_REL_POS, SCENE_OBS_LAYOUT
from visaflow_envs.franka.scene import CONTAINER_HALF, CONTAINER_THICK, EGGPLANT_RADIUS
from visaflow_envs.franka.tasks import task_of_instruction

CLEAR_Z = 0.14  # travel height of the TCP
GRASP_WALL_Z = 0.035  # TCP height above the container's origin when holding a wall (walls are 5.1 cm high)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def _half_turn(yaw: float, near: float) -> float:
    """The yaw equal to `yaw` modulo pi that is closest to `near` (a parallel gripper is symmetric)."""
    return float(near + _wrap(2 * (yaw - near)) / 2)


class FrankaExpert:
    """Scripted expert Policy for move_container and pick_eggplant (chosen by the instruction).

    env is accepted for the playtable ExpertPolicy's signature and unused (the expert reads obs only);
    noise adds Gaussian noise (std in action units) to the arm's 6 dims, seeded by seed.
    """

    def __init__(self, env: Any = None, noise: float = 0.0, seed: int = 0) -> None:
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Start the current task's script from its first phase."""
        self.task: str | None = None
        self.phase = "approach"
        self.timer = 0
        self.wall: int | None = None

    # -------------------------------------------------------------- helpers
    @staticmethod
    def _move(tcp: np.ndarray, goal: np.ndarray, speed: float) -> np.ndarray:
        """xyz action toward goal, at most `speed` (action units) along the largest axis."""
        delta = (goal - tcp) / MAX_REL_POS
        return np.clip(delta * 0.8, -speed, speed)

    @staticmethod
    def _above(tcp: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Travel goal over xy at CLEAR_Z; straight up first when low and far (never sweep the table)."""
        if tcp[2] < CLEAR_Z - 0.03 and np.linalg.norm(xy - tcp[:2]) > 0.02:
            return np.array([tcp[0], tcp[1], CLEAR_Z])
        return np.array([xy[0], xy[1], CLEAR_Z])

    def _arrived(self, tcp: np.ndarray, goal: np.ndarray, yaw: float, goal_yaw: float) -> bool:
        """At goal (1 cm, 0.08 rad), or close enough (2 cm) after 60 steps (a pose at the reach limit)."""
        err, yaw_err = np.linalg.norm(goal - tcp), abs(_wrap(yaw - goal_yaw))
        return (err < 0.01 and yaw_err < 0.08) or (self.timer > 60 and err < 0.02 and yaw_err < 0.15)

    @staticmethod
    def _turn(euler: np.ndarray, yaw: float) -> np.ndarray:
        """euler action that brings the gripper to pointing down with `yaw`."""
        goal = np.array([np.pi, 0.0, yaw])
        return np.clip(_wrap(goal - euler) / MAX_REL_ORN * 0.6, -1.0, 1.0)

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """obs with robot_obs (15,) and scene_obs (24,) + instruction -> action float32 (7,)."""
        task = task_of_instruction(instruction)
        if task != self.task:
            self.task, self.phase, self.timer, self.wall = task, "approach", 0, None
        robot = np.asarray(obs["robot_obs"], float)
        scene = np.asarray(obs["scene_obs"], float)
        if task == "move_container":
            xyz, yaw, grip = self._drag(robot, scene)
        else:
            xyz, yaw, grip = self._pick(robot, scene)
        action = np.zeros(7)
        action[:3] = xyz
        action[3:6] = self._turn(robot[3:6], yaw)
        if self.noise:
            action[:6] += self.rng.normal(0.0, self.noise, 6)
        action[6] = grip
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # -------------------------------------------------------------- move_container
    def _drag(self, robot: np.ndarray, scene: np.ndarray) -> tuple[np.ndarray, float, float]:
        L = SCENE_OBS_LAYOUT
        tcp, width = robot[:3], robot[6]
        c, yaw_c = scene[L["container_pos"]], scene[L["container_euler"]][2]
        to_target = scene[L["target_xy"]] - c[:2]
        # the trailing wall (outward normal most opposite to the motion): grasp its middle, so the
        # gripper stays inside the corridor the container sweeps
        normals = [np.array([np.cos(yaw_c + k * np.pi / 2), np.sin(yaw_c + k * np.pi / 2)]) for k in range(4)]
        if self.phase == "approach" or self.wall is None:
            self.wall = int(np.argmin([n @ to_target for n in normals]))
        k = self.wall
        half = (CONTAINER_HALF[0], CONTAINER_HALF[1])[k % 2] + CONTAINER_THICK
        grasp = c[:2] + normals[k] * half
        # closing axis (the gripper's y) across the wall: the gripper's x runs along it
        yaw = _half_turn(float(np.arctan2(normals[k][1], normals[k][0])) + np.pi / 2, robot[5])
        self.timer += 1
        phase = self.phase
        if phase == "approach":
            goal = self._above(tcp, grasp)
            if self._arrived(tcp, goal, robot[5], yaw):
                self._go("descend")
            return self._move(tcp, goal, 1.0), yaw, 1.0
        if phase == "descend":
            goal = np.array([*grasp, c[2] + GRASP_WALL_Z])
            if tcp[2] < goal[2] + 0.006:
                self._go("close")
            return self._move(tcp, goal, 0.6), yaw, 1.0
        if phase == "close":
            if self.timer > 12:
                self._go("drag")
            return np.zeros(3), robot[5], -1.0
        if phase == "drag":
            if width < 0.004:  # closed on nothing: the wall slipped out
                self._go("reopen")
            elif np.linalg.norm(to_target) < 0.01:
                self._go("open")
            goal = np.array([*(tcp[:2] + to_target), c[2] + GRASP_WALL_Z])
            return self._move(tcp, goal, 0.4), robot[5], -1.0
        if phase == "reopen":
            if self.timer > 10:
                self._go("approach")
            return self._move(tcp, np.array([*tcp[:2], CLEAR_Z]), 0.7), robot[5], 1.0
        if phase == "open":
            if self.timer > 10:
                self._go("retreat")
            return np.zeros(3), robot[5], 1.0
        return self._move(tcp, np.array([*tcp[:2], CLEAR_Z]), 0.7), robot[5], 1.0

    # -------------------------------------------------------------- pick_eggplant
    def _pick(self, robot: np.ndarray, scene: np.ndarray) -> tuple[np.ndarray, float, float]:
        L = SCENE_OBS_LAYOUT
        tcp, width = robot[:3], robot[6]
        e = scene[L["eggplant_pos"]]
        axis = euler_to_matrix(scene[L["eggplant_euler"]])[:, 0]
        grasp_yaw = _half_turn(float(np.arctan2(axis[1], axis[0])), robot[5])
        c, yaw_c = scene[L["container_pos"]], scene[L["container_euler"]][2]
        place_yaw = _half_turn(yaw_c, robot[5])
        self.timer += 1
        phase = self.phase
        if phase == "approach":
            goal = self._above(tcp, e[:2])
            if self._arrived(tcp, goal, robot[5], grasp_yaw):
                self._go("descend")
            return self._move(tcp, goal, 1.0), grasp_yaw, 1.0
        if phase == "descend":
            goal = np.array([e[0], e[1], max(e[2], 0.022)])
            if tcp[2] < goal[2] + 0.006:
                self._go("close")
            return self._move(tcp, goal, 0.6), grasp_yaw, 1.0
        if phase == "close":
            if self.timer > 12:
                self._go("lift")
            return np.zeros(3), robot[5], -1.0
        if phase == "lift":
            if self.timer > 8 and e[2] < EGGPLANT_RADIUS + 0.01:  # did not come up: try again
                self._go("release_retry")
            elif tcp[2] > CLEAR_Z - 0.02:
                self._go("carry")
            return self._move(tcp, np.array([*tcp[:2], CLEAR_Z]), 0.7), robot[5], -1.0
        if phase == "release_retry":
            if self.timer > 10:
                self._go("approach")
            return self._move(tcp, np.array([*tcp[:2], CLEAR_Z]), 0.7), robot[5], 1.0
        if phase == "carry":
            goal = np.array([c[0], c[1], CLEAR_Z])
            if self._arrived(tcp, goal, robot[5], place_yaw):
                self._go("lower")
            return self._move(tcp, goal, 0.8), place_yaw, -1.0
        if phase == "lower":
            goal = np.array([c[0], c[1], c[2] + 2 * CONTAINER_THICK + EGGPLANT_RADIUS + 0.03])
            if tcp[2] < goal[2] + 0.008:
                self._go("open")
            return self._move(tcp, goal, 0.6), place_yaw, -1.0
        if phase == "open":
            if self.timer > 10 and width > 0.06:
                self._go("retreat")
            return np.zeros(3), robot[5], 1.0
        return self._move(tcp, np.array([*tcp[:2], CLEAR_Z]), 0.7), robot[5], 1.0

    def _go(self, phase: str) -> None:
        self.phase, self.timer = phase, 0
