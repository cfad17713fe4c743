"""Symbolic playtable states (CALVIN's initial conditions) -> scene_obs (24,), and the default robot pose."""

from __future__ import annotations

import math

import numpy as np

from . import scene as S

#: joint values of the symbolic door states
SLIDER_STATES = {"right": 0.0, "left": 0.27}
DRAWER_STATES = {"closed": 0.0, "open": 0.18}
SWITCH_STATES = {0: 0.0, 1: S.JOINT_RANGES["switch"][1]}
BLOCK_PLACES = ("table", "slider_left", "slider_right")

#: arm joints (7,) of the neutral pose: IK solution for tcp (0, -0.22, 0.72), gripper down, yaw pi/2
NEUTRAL_JOINTS = (-0.49474, -0.62780, -0.07246, -2.42199, -0.04382, 1.79504, 0.24193)
#: robot_obs (15,) of the neutral pose (gripper open), what PlaytableEnv.reset() starts from by default
DEFAULT_ROBOT_OBS = np.array([0.0005, -0.2181, 0.7199, 3.1415, 0.0003, 1.5706, 0.08, *NEUTRAL_JOINTS, 1.0])


def _check_state(state: dict) -> dict:
    full = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
            "blue_block": "table", "pink_block": "table", "grasped": 0}
    unknown = set(state) - set(full)
    if unknown:
        raise ValueError(f"unknown symbolic state keys {sorted(unknown)}; accepted: {sorted(full)}")
    full.update(state)
    if full["slider"] not in SLIDER_STATES or full["drawer"] not in DRAWER_STATES:
        raise ValueError(f"slider must be one of {list(SLIDER_STATES)} and drawer one of {list(DRAWER_STATES)}, "
                         f"got {full['slider']!r}, {full['drawer']!r}")
    for b in S.BLOCKS:
        if full[b] not in BLOCK_PLACES:
            raise ValueError(f"{b} must be one of {BLOCK_PLACES}, got {full[b]!r}")
    for light in ("led", "lightbulb"):
        if int(full[light]) not in (0, 1):
            raise ValueError(f"{light} must be 0 or 1, got {full[light]!r}")
    if full["grasped"]:
        raise ValueError("initial states start with nothing grasped (grasped=0)")
    slots = [full[b] for b in S.BLOCKS if full[b] != "table"]
    if len(slots) != len(set(slots)):
        raise ValueError(f"at most one block per slider side, got {slots}")
    return full


def scene_obs_for_symbolic_state(state: dict, scene: str, rng: np.random.Generator | None = None) -> np.ndarray:
    """CALVIN symbolic state -> scene_obs float64 (24,); table blocks get random, non-overlapping poses.

    state keys: led, lightbulb (0/1), slider ("left"/"right"), drawer ("open"/"closed"),
    red_block/blue_block/pink_block ("table"/"slider_left"/"slider_right"), grasped (0).
    """
    spec = S.get_scene(scene)
    rng = rng if rng is not None else np.random.default_rng()
    full = _check_state(state)
    obs = np.zeros(24)
    obs[0] = SLIDER_STATES[full["slider"]]
    obs[1] = DRAWER_STATES[full["drawer"]]
    obs[2] = 0.0
    obs[3] = SWITCH_STATES[int(full["lightbulb"])]
    obs[4] = float(full["lightbulb"])
    obs[5] = float(full["led"])
    table = [b for b in S.BLOCKS if full[b] == "table"]
    spots = _table_spots(len(table), rng)
    for k, b in enumerate(S.BLOCKS):
        half = S.block_half_extents(spec, b)
        if full[b] == "table":
            xy = spots[table.index(b)]
            yaw = rng.uniform(-math.pi / 2, math.pi / 2)
            z = S.TABLE_Z + half[2]
        else:
            xy = np.array(spec.slider_slot(full[b].split("_")[1])) + rng.uniform(-0.01, 0.01, size=2)
            yaw = rng.uniform(-0.15, 0.15)
            z = S.PLANK_TOP + half[2]
        obs[6 + 6 * k: 12 + 6 * k] = [xy[0], xy[1], z + 0.001, 0.0, 0.0, yaw]
    return obs


def _table_spots(n: int, rng: np.random.Generator, min_dist: float = 0.12) -> list[np.ndarray]:
    """n random (x, y) block positions in the table region, pairwise >= min_dist apart."""
    (x0, x1), (y0, y1) = S.TABLE_REGION
    for _ in range(1000):
        spots = [np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]) for _ in range(n)]
        if all(np.linalg.norm(a - b) >= min_dist for i, a in enumerate(spots) for b in spots[i + 1:]):
            return spots
    raise RuntimeError(f"could not place {n} blocks {min_dist} m apart in the table region {S.TABLE_REGION}")


def sample_symbolic_state(rng: np.random.Generator) -> dict:
    """A random CALVIN initial condition: 1-3 blocks on the table, at most one per slider side."""
    while True:
        state = {"led": int(rng.integers(2)), "lightbulb": int(rng.integers(2)),
                 "slider": str(rng.choice(list(SLIDER_STATES))), "drawer": str(rng.choice(list(DRAWER_STATES))),
                 "grasped": 0}
        for b in S.BLOCKS:
            state[b] = str(rng.choice(BLOCK_PLACES, p=[0.6, 0.2, 0.2]))
        slots = [state[b] for b in S.BLOCKS if state[b] != "table"]
        if len(slots) == len(set(slots)) and len(slots) < 3:
            return state


def random_scene_obs(spec: S.SceneSpec, rng: np.random.Generator) -> np.ndarray:
    """scene_obs (24,) of a random CALVIN initial condition in this scene."""
    return scene_obs_for_symbolic_state(sample_symbolic_state(rng), spec.name, rng)


def symbolic_state_of(info: dict) -> dict:
    """The symbolic state of an env.get_info() dict (inverse of scene_obs_for_symbolic_state, plus "drawer" blocks)."""
    j = info["joints"]
    state = {"led": info["lights"]["led"], "lightbulb": info["lights"]["lightbulb"],
             "slider": "left" if j["slider"] > 0.5 * SLIDER_STATES["left"] else "right",
             "drawer": "open" if j["drawer"] > 0.5 * DRAWER_STATES["open"] else "closed",
             "grasped": int(bool(info["grasped"]))}
    spec = S.get_scene(info["scene"])
    for b, bi in info["blocks"].items():
        c = bi["contacts"]
        if "plank" in c:
            state[b] = "slider_left" if bi["pos"][0] < spec.slider_x else "slider_right"
        elif "drawer" in c:
            state[b] = "drawer"
        elif c & set(S.BLOCKS):
            state[b] = "stacked" if any(bi["pos"][2] > info["blocks"][o]["pos"][2] + 0.02 for o in c & set(S.BLOCKS)) \
                else "table"
        elif c == frozenset({"robot"}):
            state[b] = "grasped"
        else:
            state[b] = "table"
    return state
