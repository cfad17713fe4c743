"""Euler angles <-> rotation matrices in pybullet's / CALVIN's convention, for every package (numpy).

Extrinsic x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll); angles (..., 3) as (roll, pitch, yaw) in radians.
"""

from __future__ import annotations

import numpy as np


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """euler (..., 3) -> rotation matrices (..., 3, 3), float64."""
    a, b, c = (np.asarray(euler, dtype=np.float64)[..., i] for i in range(3))
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    return np.stack([
        np.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa], -1),
        np.stack([sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa], -1),
        np.stack([-sb, cb * sa, cb * ca], -1),
    ], -2)


def matrix_to_euler(matrix: np.ndarray) -> np.ndarray:
    """rotation matrices (..., 3, 3) (or 9 values each) -> euler (..., 3), the inverse of `euler_to_matrix`."""
    m = np.asarray(matrix, dtype=np.float64)
    m = m.reshape(*m.shape[:-1], 3, 3) if m.shape[-1] == 9 else m
    pitch = np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)
