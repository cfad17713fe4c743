"""Damped least-squares IK for the Panda's TCP site and the rotation error it minimises (euler <-> matrix: visaflow_core.rotations)."""

from __future__ import annotations

import numpy as np


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle (3,) that rotates `current` (3, 3) onto `target` (3, 3)."""
    err = target @ current.T
    angle = np.arccos(np.clip((np.trace(err) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.array([err[2, 1] - err[1, 2], err[0, 2] - err[2, 0], err[1, 0] - err[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:
        if angle < 1e-6:
            return np.zeros(3)
        # a half turn: the axis is the eigenvector of err with eigenvalue 1
        vals, vecs = np.linalg.eigh((err + err.T) / 2.0)
        return vecs[:, np.argmax(vals)] * angle
    return axis / norm * angle


class PandaIK:
    """Damped least-squares IK of the 7 arm joints for a TCP site pose, on a scratch MjData.

    A null-space term pulls toward `rest` so the elbow stays up; joints are kept inside their limits.
    """

    def __init__(
        self, model, site: str, rest: np.ndarray, damping: float = 0.05, iterations: int = 8
    ) -> None:
        import mujoco

        self._mujoco = mujoco
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site(site).id
        self.rest = np.asarray(rest, float)
        self.damping = damping
        self.iterations = iterations
        self.lower = model.jnt_range[:7, 0].copy()
        self.upper = model.jnt_range[:7, 1].copy()
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """joints (7,) -> TCP position (3,), rotation (3, 3)."""
        self.data.qpos[:7] = q
        self._mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(self, q: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Start at joints q (7,) -> joints (7,) reaching TCP position pos (3,) and rotation rot (3, 3)."""
        mj = self._mujoco
        q = np.asarray(q, float).copy()
        for _ in range(self.iterations):
            cur_pos, cur_rot = self.forward(q)
            err = np.concatenate([pos - cur_pos, rotation_error(rot, cur_rot)])
            if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3:
                break
            mj.mj_comPos(self.model, self.data)
            mj.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, :7], self._jacr[:, :7]])
            jjt = jac @ jac.T + self.damping**2 * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            null = np.eye(7) - jac.T @ np.linalg.solve(jjt, jac)
            dq += null @ (0.1 * (self.rest - q))
            q = np.clip(q + dq, self.lower, self.upper)
        return q
