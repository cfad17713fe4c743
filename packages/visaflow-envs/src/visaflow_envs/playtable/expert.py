"""`ExpertPolicy`: scripted experts for the 34 playtable tasks, as a visaflow Policy.

Each task is a short plan of motion primitives (reach, grasp, lift, carry, place, push, rotate, hook /
push a handle, slide a door or switch, press) built from the live state when each phase starts, so the
expert also works when a subtask starts wherever the previous one ended (it first lets go of a block
the new task does not use and rises clear of the desk). A phase is a tcp goal (xyz, yaw with the
gripper pointing down) and a gripper command; the relative action drives the tcp towards it (CALVIN
scaling, clipped to (-1, 1)). A failed grasp is detected and the plan rebuilt (up to two retries).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from visaflow_core.datasets.calvin_tasks import task_for_instruction

from visaflow_envs.playtable import scene as S
from visaflow_envs.playtable.env import MAX_REL_ORN, MAX_REL_POS

OPEN, CLOSE = 1.0, -1.0
SAFE_Z = 0.62
NEUTRAL_YAW = math.pi / 2
USES_HELD_BLOCK = ("place_in_slider", "place_in_drawer", "stack_block")


@dataclass
class Phase:
    """Drive the tcp to goal(state) -> (xyz (3,), yaw) with gripper `grip`; done within tol after min_steps,
    or after max_steps; `until(state)` ends it early, `check(state)` False after it triggers a replan."""

    name: str
    goal: Callable[[dict], tuple[np.ndarray, float]]
    grip: float
    tol: float = 0.01
    min_steps: int = 0
    max_steps: int = 60
    speed: float = 0.8
    until: Callable[[dict], bool] | None = None
    check: Callable[[dict], bool] | None = None


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class ExpertPolicy:
    """Scripted expert: ``reset()``, ``step(obs, instruction) -> action (7,)`` relative CALVIN action.

    env: the PlaytableEnv (gives the scene and privileged contacts); without it pass ``scene``.
    noise: std of Gaussian noise added to the 6 arm action dims. ``task_done`` is True once the plan ran out.
    """

    def __init__(self, env=None, noise: float = 0.0, seed: int = 0, scene: str | None = None):
        if env is None and scene is None:
            scene = "D"
        self.env = env
        self.spec = S.get_scene(scene if scene is not None else env.scene)
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Forget the plan (call at the start of every subtask)."""
        self.task: str | None = None
        self.phases: list[Phase] = []
        self.index = 0
        self.phase_steps = 0
        self.target: tuple[np.ndarray, float] | None = None
        self.retries = 0
        self.task_done = False
        self.grip = OPEN

    @property
    def phase(self) -> str:
        """Name of the current phase ("done" when the plan ran out)."""
        return self.phases[self.index].name if self.index < len(self.phases) else "done"

    # ------------------------------------------------------------------ state
    def _state(self, obs: dict) -> dict:
        ro, so = np.asarray(obs["robot_obs"], dtype=np.float64), np.asarray(obs["scene_obs"], dtype=np.float64)
        blocks = {}
        for k, name in enumerate(S.BLOCKS):
            blocks[name] = {"pos": so[6 + 6 * k: 9 + 6 * k].copy(), "yaw": float(so[11 + 6 * k]),
                            "half": S.block_half_extents(self.spec, name)}
        state = {"tcp": ro[:3].copy(), "yaw": float(ro[5]), "width": float(ro[6]),
                 "joints": {"slider": so[0], "drawer": so[1], "button": so[2], "switch": so[3]},
                 "led": int(so[5] > 0.5), "lightbulb": int(so[4] > 0.5), "blocks": blocks}
        if self.env is not None:
            info = self.env.get_info()
            for name in S.BLOCKS:
                blocks[name]["contacts"] = info["blocks"][name]["contacts"]
        return state

    def _held(self, state: dict, name: str) -> bool:
        b = state["blocks"][name]
        near = np.linalg.norm(b["pos"] - state["tcp"]) < 0.04 and state["width"] > 0.01
        if "contacts" in b:
            return near and "robot" in b["contacts"] and not (b["contacts"] & {"table", "plank", "drawer"})
        return near

    def _held_block(self, state: dict) -> str | None:
        held = [n for n in S.BLOCKS if self._held(state, n)]
        return held[0] if held else None

    # ------------------------------------------------------------------ primitives
    def _grasp_yaw(self, block: dict, prefer: float) -> float:
        hx, hy = block["half"][:2]
        step = math.pi / 2 if abs(hx - hy) < 1e-4 else math.pi
        base = block["yaw"] + math.pi / 2 if hx <= hy else block["yaw"]
        cands = [base + k * step for k in range(-4, 5)]
        return float(min(cands, key=lambda g: abs(_wrap(g - prefer))))

    def _pick(self, name: str, lift: float, prefer_yaw: float = NEUTRAL_YAW) -> list[Phase]:
        memo: dict = {}

        def above(s):
            b = s["blocks"][name]
            memo["yaw"] = self._grasp_yaw(b, prefer_yaw)
            memo["pos"] = b["pos"].copy()
            z = max(b["pos"][2] + 0.10, SAFE_Z - 0.04)
            return np.array([b["pos"][0], b["pos"][1], z]), memo["yaw"]

        def at(s):
            b = memo["pos"]
            return np.array([b[0], b[1], b[2] + 0.002]), memo["yaw"]

        def lifted(s):
            b = memo["pos"]
            return np.array([b[0], b[1], b[2] + lift]), memo["yaw"]

        return [
            Phase("reach", above, OPEN, tol=0.012, max_steps=80),
            Phase("descend", at, OPEN, tol=0.005, max_steps=50, speed=0.6),
            Phase("grasp", at, CLOSE, tol=1.0, min_steps=10, max_steps=10),
            Phase("lift", lifted, CLOSE, tol=0.01, max_steps=40, speed=0.5,
                  check=lambda s: self._held(s, name)),
        ]

    def _place(self, where: Callable[[dict], tuple[np.ndarray, float]], rise: float = 0.10) -> list[Phase]:
        """Carry the held block so its centre reaches where(state) -> (xyz, yaw), release, retreat."""
        memo: dict = {}

        def plan(s):
            held = self._held_block(s)
            offset = s["blocks"][held]["pos"] - s["tcp"] if held else np.zeros(3)
            goal, yaw = where(s)
            memo["goal"], memo["yaw"] = goal - np.array([0.0, 0.0, offset[2]]), yaw
            return np.array([s["tcp"][0], s["tcp"][1], SAFE_Z]), s["yaw"]

        def over(s):
            g = memo["goal"]
            return np.array([g[0], g[1], max(g[2] + 0.08, SAFE_Z - 0.04)]), memo["yaw"]

        return [
            Phase("raise", plan, CLOSE, tol=0.02, max_steps=40, speed=0.6),
            Phase("carry", over, CLOSE, tol=0.012, max_steps=80, speed=0.6),
            Phase("lower", lambda s: (memo["goal"], memo["yaw"]), CLOSE, tol=0.006, max_steps=50, speed=0.4),
            Phase("release", lambda s: (memo["goal"], memo["yaw"]), OPEN, tol=1.0, min_steps=8, max_steps=8),
            Phase("retreat", lambda s: (memo["goal"] + np.array([0, 0, rise]), memo["yaw"]), OPEN, tol=0.015,
                  max_steps=40),
        ]

    def _push_along(self, start: Callable[[dict], np.ndarray], delta: Callable[[dict], np.ndarray],
                    yaw: float, approach_z: float, back: np.ndarray, speed: float = 0.45) -> list[Phase]:
        """Closed gripper: go above start, lower to it, move by delta, back off by `back`, rise."""
        memo: dict = {}

        def above(s):
            memo["p0"] = np.asarray(start(s), dtype=np.float64)
            memo["p1"] = memo["p0"] + np.asarray(delta(s), dtype=np.float64)
            return np.array([memo["p0"][0], memo["p0"][1], approach_z]), yaw

        def high(s):
            p, _ = above(s)
            return np.array([p[0], p[1], max(approach_z, SAFE_Z - 0.04)]), yaw

        return [
            Phase("transit", high, CLOSE, tol=0.015, max_steps=80),
            Phase("approach", lambda s: (np.array([memo["p0"][0], memo["p0"][1], approach_z]), yaw), CLOSE, tol=0.012,
                  max_steps=40),
            Phase("lower", lambda s: (memo["p0"], yaw), CLOSE, tol=0.006, max_steps=40, speed=0.5),
            Phase("push", lambda s: (memo["p1"], yaw), CLOSE, tol=0.006, max_steps=60, speed=speed),
            Phase("back off", lambda s: (memo["p1"] + back, yaw), CLOSE, tol=0.01, max_steps=20),
            Phase("rise", lambda s: (memo["p1"] + back + np.array([0, 0, 0.12]), yaw), CLOSE, tol=0.02,
                  max_steps=30),
        ]

    # ------------------------------------------------------------------ task plans
    @staticmethod
    def _clear(s: dict, grip: float) -> list[Phase]:
        """Rise straight up first when the tcp starts low (e.g. where the previous subtask ended)."""
        here = (s["tcp"].copy(), float(s["yaw"]))
        phases = [] if grip < 0 or s["width"] > 0.075 else [
            Phase("let go", lambda st: here, OPEN, tol=1.0, min_steps=8, max_steps=8)]
        if s["tcp"][2] < SAFE_Z - 0.07:
            goal = np.array([s["tcp"][0], s["tcp"][1], SAFE_Z - 0.02])
            phases.append(Phase("clear", lambda st: (goal, here[1]), OPEN if grip > 0 else CLOSE, tol=0.02,
                                max_steps=30, speed=0.6))
        return phases

    def _table_blocks(self, s: dict) -> list[str]:
        return [n for n, b in s["blocks"].items() if abs(b["pos"][2] - (S.TABLE_Z + b["half"][2])) < 0.01
                and S.DESK_FRONT_Y < b["pos"][1] < S.PLANK_Y[0]]

    def _plan(self, task: str, s: dict) -> list[Phase]:
        spec = self.spec
        parts = task.split("_")
        if parts[0] == "rotate":
            name, sign = f"{parts[1]}_block", (-1.0 if parts[3] == "right" else 1.0)
            turn = math.radians(78.0) * sign
            phases = self._pick(name, 0.025, prefer_yaw=NEUTRAL_YAW - turn / 2)
            memo: dict = {}

            def turned(st):
                memo["p"] = st["tcp"].copy()
                return memo["p"], float(_wrap(st["yaw"] + turn))

            return phases + [
                Phase("rotate", turned, CLOSE, tol=0.01, max_steps=60, speed=0.5,
                      check=lambda st: self._held(st, name)),
                Phase("put down", lambda st: (memo["p"] - np.array([0, 0, 0.022]), float(_wrap(st["yaw"]))),
                      CLOSE, tol=0.005, max_steps=30, speed=0.3),
                Phase("release", lambda st: (st["tcp"], float(st["yaw"])), OPEN, tol=1.0, min_steps=8, max_steps=8),
                Phase("retreat", lambda st: (st["tcp"] + np.array([0, 0, 0.1]), float(st["yaw"])), OPEN,
                      tol=0.02, max_steps=30),
            ]
        if parts[0] == "push" and parts[1] in ("red", "blue", "pink"):
            name, sign = f"{parts[1]}_block", (1.0 if parts[3] == "right" else -1.0)

            def start(st):
                b = st["blocks"][name]
                hx, hy = b["half"][:2]
                ext = abs(hx * math.cos(b["yaw"])) + abs(hy * math.sin(b["yaw"]))
                return np.array([b["pos"][0] - sign * (ext + 0.022), b["pos"][1], S.TABLE_Z + 0.016])

            return self._push_along(start, lambda st: np.array([sign * 0.135, 0, 0]), 0.0, S.TABLE_Z + 0.11,
                                    np.array([-sign * 0.03, 0, 0]))
        if task.startswith("move_slider"):
            sign = 1.0 if task.endswith("left") else -1.0  # +q moves the door towards -x
            lo, hi = S.JOINT_RANGES["slider"]

            def start(st):
                knob_x = spec.slider_x + S.SLIDE_OFFSET - st["joints"]["slider"]
                return np.array([knob_x + sign * 0.026, S.SLIDER_Y - 0.026, S.TABLE_Z + 0.035])

            def delta(st):
                q = st["joints"]["slider"]
                q_goal = float(np.clip(q + sign * 0.24, lo + 0.005, 0.50))
                return np.array([-(q_goal - q), 0, 0])

            return self._push_along(start, delta, NEUTRAL_YAW, S.TABLE_Z + 0.12, np.array([sign * 0.03, 0, 0]))
        if task == "open_drawer":
            def start(st):
                q = st["joints"]["drawer"]
                return np.array([spec.drawer_x, S.DESK_FRONT_Y - 0.015 - 0.025 - q, S.HANDLE_Z])

            return self._push_along(start, lambda st: np.array([0, -(0.205 - st["joints"]["drawer"]), 0]),
                                    NEUTRAL_YAW, S.HANDLE_Z + 0.09, np.array([0, 0.0, 0.0]), speed=0.4)
        if task == "close_drawer":
            bar_out = S.DESK_FRONT_Y - 0.015 - S.HANDLE_STANDOFF - 0.006  # outer face of the bar at q = 0

            def start(st):
                return np.array([spec.drawer_x, bar_out - st["joints"]["drawer"] - 0.03, S.HANDLE_Z])

            def delta(st):
                return np.array([0, (bar_out - 0.018) - (bar_out - st["joints"]["drawer"] - 0.03), 0])

            return self._push_along(start, delta, NEUTRAL_YAW, S.HANDLE_Z + 0.09, np.array([0, -0.03, 0]), speed=0.5)
        if task in ("turn_on_led", "turn_off_led"):
            led0 = s["led"]
            top = S.TABLE_Z + 0.035
            xy = (spec.button_x, S.BUTTON_Y)
            return [
                Phase("above", lambda st: (np.array([*xy, top + 0.06]), NEUTRAL_YAW), CLOSE, tol=0.01, max_steps=80),
                Phase("press", lambda st: (np.array([*xy, top - 0.016]), NEUTRAL_YAW), CLOSE, tol=0.003,
                      max_steps=30, speed=0.4, until=lambda st: st["led"] != led0),
                Phase("release", lambda st: (np.array([*xy, top + 0.08]), NEUTRAL_YAW), CLOSE, tol=0.015,
                      max_steps=30),
            ]
        if "lightbulb" in task:
            sign = 1.0 if "_on_" in task else -1.0
            hi = S.JOINT_RANGES["switch"][1]

            def start(st):
                ky = S.SWITCH_Y + st["joints"]["switch"]
                return np.array([spec.switch_x, ky - sign * 0.026, S.TABLE_Z + 0.03])

            def delta(st):
                q = st["joints"]["switch"]
                return np.array([0, (hi + 0.004 - q) if sign > 0 else (-q - 0.004), 0])

            return self._push_along(start, delta, NEUTRAL_YAW, S.TABLE_Z + 0.10, np.array([0, -sign * 0.02, 0]),
                                    speed=0.35)
        if parts[0] == "lift":
            name, where = f"{parts[1]}_block", parts[3]
            return self._pick(name, {"table": 0.12, "slider": 0.10, "drawer": 0.14}[where])
        if task in ("place_in_slider", "place_in_drawer", "push_into_drawer"):
            phases: list[Phase] = []
            if task == "push_into_drawer" or self._held_block(s) is None:
                cands = self._table_blocks(s) or list(S.BLOCKS)
                name = min(cands, key=lambda n: abs(s["blocks"][n]["pos"][0] - spec.drawer_x))
                phases = self._pick(name, 0.10)
            if task == "place_in_slider":
                def where(st):
                    x, y = self._free_slider_spot(st)
                    held = self._held_block(st)
                    hz = st["blocks"][held]["half"][2] if held else 0.0225
                    return np.array([x, y, S.PLANK_TOP + hz + 0.012]), NEUTRAL_YAW
            else:
                def where(st):
                    q = st["joints"]["drawer"]
                    held = self._held_block(st)
                    hz = st["blocks"][held]["half"][2] if held else 0.0225
                    y = S.DESK_FRONT_Y - q / 2 - 0.02
                    others = [b["pos"][:2] for n, b in st["blocks"].items() if n != held
                              and b["pos"][2] < S.TABLE_Z - 0.05 and abs(b["pos"][0] - spec.drawer_x) < S.DRAWER_HALF_W]
                    x = max((spec.drawer_x + dx for dx in (0.0, -0.06, 0.06)),
                            key=lambda x: min((np.linalg.norm(o - (x, y)) for o in others), default=1.0) + 0.01 * (x == spec.drawer_x))
                    return np.array([x, y, S.DRAWER_FLOOR_Z + hz + 0.03]), self._fingers_along_x_yaw(st)
            return phases + self._place(where)
        if task == "stack_block":
            held = self._held_block(s)
            table = [n for n in self._table_blocks(s) if n != held] or [n for n in S.BLOCKS if n != held]
            lower = max(table, key=lambda n: float(np.prod(s["blocks"][n]["half"][:2])))
            if held is not None:  # CALVIN's stack_block follows a lift: stack the block in the hand
                def on_held_top(st):
                    b, u = st["blocks"][lower], st["blocks"][held]
                    z = b["pos"][2] + b["half"][2] + u["half"][2] + 0.01
                    return np.array([b["pos"][0], b["pos"][1], z]), st["yaw"]

                return self._place(on_held_top)
            others = [n for n in S.BLOCKS if n != lower]
            upper = min(others, key=lambda n: (n not in table, float(np.prod(s["blocks"][n]["half"][:2]))))

            def on_top(st):
                b, u = st["blocks"][lower], st["blocks"][upper]
                return np.array([b["pos"][0], b["pos"][1], b["pos"][2] + b["half"][2] + u["half"][2] + 0.01]), st["yaw"]

            return self._pick(upper, 0.10) + self._place(on_top)
        if task == "unstack_block":
            pairs = [(u, lw) for u in S.BLOCKS for lw in S.BLOCKS
                     if u != lw and s["blocks"][u]["pos"][2] > s["blocks"][lw]["pos"][2] + 0.02
                     and np.linalg.norm(s["blocks"][u]["pos"][:2] - s["blocks"][lw]["pos"][:2]) < 0.06]
            upper = pairs[0][0] if pairs else max(S.BLOCKS, key=lambda n: s["blocks"][n]["pos"][2])

            def free_spot(st):
                spot = self._free_table_spot(st, exclude=upper)
                hz = st["blocks"][upper]["half"][2]
                return np.array([spot[0], spot[1], S.TABLE_Z + hz + 0.01]), st["yaw"]

            return self._pick(upper, 0.08) + self._place(free_spot)
        raise ValueError(f"no expert plan for task {task!r}")

    @staticmethod
    def _fingers_along_x_yaw(s: dict) -> float:
        """Gripper yaw (fingers opening along x, hand clear of the drawer walls) closest to the current one."""
        return float(min((NEUTRAL_YAW + k * math.pi for k in range(-2, 3)), key=lambda g: abs(_wrap(g - s["yaw"]))))

    def _free_slider_spot(self, s: dict) -> tuple[float, float]:
        """(x, y) on the shelf: a free slot (left, then right), else the gap between the two slots."""
        for side in ("left", "right"):
            x, y = self.spec.slider_slot(side)
            if all(np.linalg.norm(b["pos"][:2] - (x, y)) > 0.07 or self._held(s, n) for n, b in s["blocks"].items()):
                return x, y
        return self.spec.slider_x, self.spec.slider_slot("left")[1]

    def _free_table_spot(self, s: dict, exclude: str) -> np.ndarray:
        (x0, x1), (y0, y1) = S.TABLE_REGION
        best, best_d = np.array([0.0, -0.21]), -1.0
        for x in np.linspace(x0, x1, 9):
            for y in np.linspace(y0, y1, 3):
                d = min(np.linalg.norm(b["pos"][:2] - (x, y)) for n, b in s["blocks"].items() if n != exclude)
                if d > best_d:
                    best, best_d = np.array([x, y]), d
        return best

    # ------------------------------------------------------------------ policy API
    def step(self, obs: dict, instruction: str) -> np.ndarray:
        """obs (PlaytableEnv observation) + instruction -> relative action float32 (7,)."""
        task = task_for_instruction(instruction)
        s = self._state(obs)
        if task != self.task:
            self.reset()
            self.task = task
            grip = float(obs["robot_obs"][14])
            if grip < 0 and task not in USES_HELD_BLOCK:  # e.g. a rotate judged done before the release
                grip = OPEN
            self.phases = self._clear(s, grip) + self._plan(task, s)
        while self.index < len(self.phases):
            ph = self.phases[self.index]
            if self.target is None:
                self.target = ph.goal(s)
                self.phase_steps = 0
            pos, yaw = self.target
            err = np.asarray(pos) - s["tcp"]
            yaw_err = float(_wrap(yaw - s["yaw"]))
            reached = np.linalg.norm(err) < ph.tol and abs(yaw_err) < 0.06 and self.phase_steps >= ph.min_steps
            if reached or self.phase_steps >= ph.max_steps or (ph.until is not None and ph.until(s)):
                if ph.check is not None and not ph.check(s) and self.retries < 2:
                    self.retries += 1
                    self.phases, self.index, self.target = self._plan(task, s), 0, None
                    continue
                self.index += 1
                self.target = None
                continue
            break
        if self.index >= len(self.phases):
            self.task_done = True
            return np.array([0, 0, 0, 0, 0, 0, self.grip], dtype=np.float32)
        ph = self.phases[self.index]
        self.phase_steps += 1
        self.grip = ph.grip
        pos, yaw = self.target
        dpos = (np.asarray(pos) - s["tcp"]) / MAX_REL_POS * 0.7
        n = np.linalg.norm(dpos)
        if n > ph.speed:
            dpos *= ph.speed / n
        cur = np.array(obs["robot_obs"][3:6], dtype=np.float64)
        dorn = _wrap(np.array([math.pi, 0.0, yaw]) - cur) / MAX_REL_ORN * 0.5
        action = np.concatenate([dpos, np.clip(dorn, -0.6, 0.6), [ph.grip]])
        if self.noise > 0:
            action[:6] += self.rng.normal(0.0, self.noise, size=6)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
