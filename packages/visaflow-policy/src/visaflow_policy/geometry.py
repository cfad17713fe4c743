"""End-effector-frame actions (GR-MG): world <-> EE-frame relative actions in CALVIN scaling.

Euler angles follow pybullet / CALVIN: extrinsic x-y-z, R = Rz(yaw) Ry(pitch) Rx(roll).
Scaling: position x 50, rotation x 20, clipped to (-1, 1); gripper +1 open / -1 close.
"""

from __future__ import annotations

import numpy as np
from visaflow_core.rotations import euler_to_matrix, matrix_to_euler

POS_SCALE = 50.0
ROT_SCALE = 20.0


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def world_to_ee_actions(robot_obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """robot_obs (T, 15) + absolute actions (T, 7) (target tcp xyz, euler, gripper) -> (T, 7).

    Output: target pose relative to the current tcp, expressed in the tcp frame, scaled (xyz x 50,
    euler x 20) and clipped to (-1, 1); gripper mapped to {0 closed, 1 open} for the BCE target.
    """
    robot_obs, actions = np.asarray(robot_obs, np.float64), np.asarray(actions, np.float64)
    rot = euler_to_matrix(robot_obs[:, 3:6])
    rot_t = np.swapaxes(rot, -1, -2)
    dpos = np.einsum("tij,tj->ti", rot_t, actions[:, :3] - robot_obs[:, :3]) * POS_SCALE
    drot = matrix_to_euler(rot_t @ euler_to_matrix(actions[:, 3:6])) * ROT_SCALE
    arm = np.clip(np.concatenate([dpos, drot], -1), -1.0, 1.0)
    gripper = (actions[:, 6:7] > 0).astype(np.float64)
    return np.concatenate([arm, gripper], -1).astype(np.float32)


def world_relative_to_absolute(robot_obs: np.ndarray, rel_actions: np.ndarray) -> np.ndarray:
    """CALVIN rel_actions (T, 7) (world deltas, scaled) + robot_obs (T, 15) -> absolute actions (T, 7)."""
    robot_obs, rel = np.asarray(robot_obs, np.float64), np.asarray(rel_actions, np.float64)
    return np.concatenate([robot_obs[:, :3] + rel[:, :3] / POS_SCALE,
                           robot_obs[:, 3:6] + rel[:, 3:6] / ROT_SCALE, rel[:, 6:7]], -1)


def ee_to_world_action(robot_obs: np.ndarray, arm_ee: np.ndarray, gripper_open: bool) -> np.ndarray:
    """One step: robot_obs (15,), EE-frame scaled arm action (6,) -> CALVIN rel action (7,) in the world frame."""
    robot_obs = np.asarray(robot_obs, np.float64)
    arm_ee = np.asarray(arm_ee, np.float64)
    rot = euler_to_matrix(robot_obs[3:6])
    dpos = rot @ arm_ee[:3]
    target = matrix_to_euler(rot @ euler_to_matrix(arm_ee[3:6] / ROT_SCALE))
    drot = _wrap(target - robot_obs[3:6]) * ROT_SCALE
    action = np.concatenate([dpos, drot, [1.0 if gripper_open else -1.0]])
    return np.clip(action, -1.0, 1.0).astype(np.float32)


#: Width of `state_features`: tcp xyz (3) + sin, cos of the tcp euler angles (6) + gripper action (1).
STATE_DIM = 10


def state_features(robot_obs: np.ndarray) -> np.ndarray:
    """robot_obs (..., 15) -> policy state (..., 10) float32: tcp xyz, sin(euler), cos(euler), gripper (+1/-1).

    Raw Euler angles wrap: the gripper's roll sits at +-pi, so half the frames of a demo read ~-pi and the
    rest ~+pi. sin/cos is continuous; the dataset and the agent both call this one function.
    """
    robot_obs = np.asarray(robot_obs, np.float64)
    euler = robot_obs[..., 3:6]
    return np.concatenate([robot_obs[..., :3], np.sin(euler), np.cos(euler), robot_obs[..., 14:15]], -1).astype(np.float32)


#: Per entity slot: visible fraction, mean x, mean y, std x, std y, correlation of x and y, cos 2θ, sin 2θ of the
#: points' principal axis.
FLOW_FEATURES = 8


def flow_feature_columns(correlation: bool = True, axis: bool = False) -> list[int]:
    """Which of the FLOW_FEATURES columns a token keeps: the first five always, then the correlation, then the axis."""
    return [0, 1, 2, 3, 4] + [5] * correlation + [6, 7] * axis


#: The flow forecast's displacements (image units of [-1, 1]) are multiplied by this, so that a hand's motion over a
#: few steps (~0.05) is a target of order 1.
FLOW_FORECAST_SCALE = 10.0


def flow_centroids(points: np.ndarray, visible: np.ndarray, points_per_entity: list[int],
                   frame_size: tuple[int, int], slots: int) -> np.ndarray:
    """Per entity slot, whether any of its points is visible and their mean: (T, N, 2) px, (T, N) -> (T, slots, 3)
    float32 (visible fraction, mean x, mean y in [-1, 1]; the first three features of `flow_geometry`)."""
    return flow_geometry(points, visible, points_per_entity, frame_size, slots, correlation=False)[..., :3]


def flow_geometry(points: np.ndarray, visible: np.ndarray, points_per_entity: list[int],
                  frame_size: tuple[int, int], slots: int, correlation: bool = True, axis: bool = False) -> np.ndarray:
    """Where each grounded entity's tracked points are: (T, N, 2) px, visible (T, N) -> (T, slots, F) float32, F =
    len(flow_feature_columns(correlation, axis)): 5 (the token of version 0.2), 6 with `correlation`, 8 with both.

    The points of entity k are the k-th run of `points_per_entity` (the pipeline's sampling order: the
    manipulator first, then the instruction's objects). Per slot: visible fraction, then mean and std of
    the visible points' x, y scaled to [-1, 1] by `frame_size` (H, W), then the correlation of x and y
    (the sign of an elongated entity's tilt, which the stds alone cannot tell), then with `axis` the
    direction of the points' principal axis as (cos 2θ, sin 2θ) (θ its angle from the image x axis, doubled
    so that θ and θ + π, the same axis, are one value; zeros for points with no main direction). Slots past
    the entities, and entities with no visible point, are all zeros.
    """
    points, visible = np.asarray(points, np.float64), np.asarray(visible, bool)
    if points.ndim != 3 or visible.shape != points.shape[:2] or sum(points_per_entity) != points.shape[1]:
        raise ValueError(f"flow_geometry needs points (T, N, 2), visible (T, N) and points_per_entity summing to N; "
                         f"got {points.shape}, {visible.shape}, {points_per_entity}")
    h, w = frame_size
    scaled = points / np.array([w, h]) * 2.0 - 1.0
    out = np.zeros((len(points), slots, FLOW_FEATURES), np.float32)
    start = 0
    for k, n in enumerate(points_per_entity):
        sl = slice(start, start + n)
        start += n
        if k >= slots or n == 0:
            continue
        vis = visible[:, sl]
        count = vis.sum(1)
        seen = count > 0
        weights = vis / np.maximum(count, 1)[:, None]
        mean = np.einsum("tn,tnc->tc", weights, scaled[:, sl])
        centred = scaled[:, sl] - mean[:, None]
        std = np.sqrt(np.einsum("tn,tnc->tc", weights, centred**2))
        cov = np.einsum("tn,tn->t", weights, centred[..., 0] * centred[..., 1])
        spread = std.prod(1)
        out[:, k, 0] = count / n
        out[seen, k, 1:3] = mean[seen]
        out[seen, k, 3:5] = std[seen]
        elongated = seen & (spread > 1e-9)
        out[elongated, k, 5] = cov[elongated] / spread[elongated]
        # (cos 2θ, sin 2θ) = (var x - var y, 2 cov) / its norm: the norm is the eigenvalue gap of the covariance
        doubled = np.stack([std[:, 0] ** 2 - std[:, 1] ** 2, 2 * cov], -1)
        gap = np.linalg.norm(doubled, axis=-1)
        directed = seen & (gap > 1e-9)
        out[directed, k, 6:8] = doubled[directed] / gap[directed, None]
    return out[..., flow_feature_columns(correlation, axis)]
