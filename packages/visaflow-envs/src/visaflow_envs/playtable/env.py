"""`PlaytableEnv`: a CALVIN-style playtable in pybullet with the Franka Panda.

Control runs at 30 Hz over 240 Hz physics (8 substeps per action). Observations follow CALVIN:

- ``rgb_static`` uint8 (S, S, 3) (S = ``static_size``, 200 by default), ``rgb_gripper`` uint8 (84, 84, 3),
  ``seg_static`` int16 (S, S) entity ids named by ``env.entity_names``, optional ``depth_static`` float32
  (S, S) metres;
- ``robot_obs`` float64 (15,): tcp xyz, tcp euler xyz, gripper width, 7 arm joints, last gripper action;
- ``scene_obs`` float64 (24,): slider, drawer, button, switch joints, lightbulb, green LED, then the red,
  blue and pink blocks (xyz + euler xyz each).

It is a ``gymnasium.Env`` (``observation_space`` is a ``spaces.Dict`` of exactly the keys above that the
options give, ``action_space`` the (7,) action of ``action_mode``), registered as ``visaflow/Playtable-v0``.
"""

from __future__ import annotations

import math
import operator
import shutil
import tempfile
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium.utils import seeding

from visaflow_envs import spaces

from . import scene as S
from .state import NEUTRAL_JOINTS

PHYSICS_HZ = 240
CONTROL_HZ = 30
MAX_REL_POS = 1.0 / 50.0  # m per unit of relative action (CALVIN: xyz * 50)
MAX_REL_ORN = 1.0 / 20.0  # rad per unit of relative action (CALVIN: euler * 20)
ARM_JOINTS = list(range(7))
FINGER_JOINTS = [9, 10]
TCP_LINK = 11
HAND_LINK = 8
ARM_FORCES = [87.0] * 4 + [12.0] * 3
GRIPPER_FORCE = 40.0
LOWER = [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671]
UPPER = [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671]
NEUTRAL_TCP = (0.0, -0.22, 0.72)
NEUTRAL_EULER = (math.pi, 0.0, math.pi / 2)
WORKSPACE = ((-0.6, 0.6), (-0.75, 0.35), (0.3, 1.1))  # tcp target box
BUTTON_PRESSED = -0.010  # button joint below this counts as a press (toggles the LED)
BUTTON_RELEASED = -0.004
SWITCH_ON = 0.5 * S.JOINT_RANGES["switch"][1]
STATIC_CAMERA = {"eye": (2.05, -1.95, 2.15), "target": (0.02, -0.12, 0.42), "up": (0.0, 0.0, 1.0), "fov": 17.0,
                 "near": 0.5, "far": 6.0}

ENTITY_NAMES = {
    1: "table", 2: "robot arm", 3: "gripper", 4: "red block", 5: "blue block", 6: "pink block", 7: "drawer",
    8: "drawer handle", 9: "slider", 10: "button", 11: "led", 12: "switch", 13: "lightbulb",
}


class SimulationError(RuntimeError):
    """The physics state became invalid (NaN or exploding); the episode cannot continue."""


class PlaytableEnv(gymnasium.Env):
    """CALVIN-style playtable: desk with drawer, sliding door, button + LED, switch + lightbulb, 3 blocks.

    ``reset(seed=, scene_obs=, robot_obs=, options=) -> (obs, info)``; ``step(action (7,)) -> (obs, reward,
    terminated, truncated, info)`` with reward 0 and no termination (tasks are judged by
    ``tasks.get_task_info_for_set``). ``action_mode`` "relative": deltas in (-1, 1) scaled by 1/50 m and
    1/20 rad, gripper > 0 open; "absolute": tcp xyz (m), euler xyz (rad), gripper.
    ``render`` puts the camera images into the observations; ``render_mode="rgb_array"`` makes ``render()``
    return the static camera's frame (gymnasium's convention), with or without them. Rendering only what
    is consumed (the TinyRenderer costs ~0.5 us a pixel): ``gripper_camera=False`` drops ``rgb_gripper``,
    ``segmentation=False`` drops ``seg_static``, ``segmentation="on_demand"`` leaves it out of the observations and
    renders it only when asked (`segment_static()`, which the multistep protocol calls at each subtask's first
    step, where a `sim` grounder re-grounds), ``static_size`` sets the static camera's side in pixels (the
    embedded encoder reads 128 px; the defaults give CALVIN's layout, bit-identical to earlier runs).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, scene: str = "D", render: bool = True, seed: int | None = None,
                 action_mode: str = "relative", depth: bool = False, max_episode_steps: int | None = None,
                 render_mode: str | None = None, static_size: int = 200, gripper_camera: bool = True,
                 segmentation: bool | str = True):
        import pybullet as p
        import pybullet_data

        if action_mode not in ("relative", "absolute"):
            raise ValueError(f"action_mode must be 'relative' or 'absolute', got {action_mode!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.scene_spec = S.get_scene(scene)
        self.entity_names: dict[int, str] = dict(ENTITY_NAMES)
        self.scene = self.scene_spec.name
        self.render_enabled = bool(render)
        self.render_mode = render_mode
        self.depth = bool(depth)
        if int(static_size) < 8:
            raise ValueError(f"static_size must be >= 8 px, got {static_size}")
        if segmentation not in (True, False, "on_demand"):
            raise ValueError(f"segmentation must be true, false or 'on_demand', got {segmentation!r}")
        self.static_size, self.gripper_camera, self.segmentation = int(static_size), bool(gripper_camera), segmentation
        self.action_mode = action_mode
        self.max_episode_steps = max_episode_steps
        self.observation_space = self._observation_space()
        self.action_space = spaces.relative_action() if action_mode == "relative" else _absolute_action_space()
        self._p = p
        self._cid = p.connect(p.DIRECT)
        self._tmp = tempfile.mkdtemp(prefix="visaflow_playtable_")
        if seed is not None:  # layouts drawn by reset() without a seed come from gymnasium's np_random
            self._np_random, self._np_random_seed = seeding.np_random(operator.index(seed))
        self._build(pybullet_data.getDataPath())
        self._steps = 0
        self._shown: tuple[int, int] | None = None
        self._led = 0
        self._button_down = False
        self._gripper_action = 1.0
        self._target_pos = np.array(NEUTRAL_TCP)
        self._target_euler = np.array(NEUTRAL_EULER)

    # ------------------------------------------------------------------ construction
    def _observation_space(self) -> gymnasium.spaces.Dict:
        """The spaces of exactly the keys `_obs()` returns with this env's render / depth options."""
        boxes = {"robot_obs": spaces.robot_obs(), "scene_obs": _scene_obs_space()}
        if self.render_enabled:
            size = self.static_size
            boxes["rgb_static"] = spaces.rgb(size)
            if self.gripper_camera:
                boxes["rgb_gripper"] = spaces.rgb(84)
            if self.segmentation is True:
                boxes["seg_static"] = spaces.segmentation(size, ENTITY_NAMES)
            if self.depth:
                boxes["depth_static"] = spaces.depth(size, STATIC_CAMERA["near"], STATIC_CAMERA["far"])
        return gymnasium.spaces.Dict(boxes)

    def _call(self, fn, *args, **kwargs):
        return fn(*args, physicsClientId=self._cid, **kwargs)

    def _load(self, name: str, text: str, pos=(0, 0, 0), fixed=True) -> int:
        path = S.write_urdf(self._tmp, name, text)
        return self._call(self._p.loadURDF, path, basePosition=pos, useFixedBase=fixed)

    def _build(self, data_path: str) -> None:
        p, spec = self._p, self.scene_spec
        self._call(p.setGravity, 0, 0, -9.81)
        self._call(p.setTimeStep, 1.0 / PHYSICS_HZ)
        self._call(p.setPhysicsEngineParameter, numSolverIterations=50, deterministicOverlappingPairs=1)
        self.floor = self._call(p.loadURDF, f"{data_path}/plane.urdf", basePosition=(0, 0, 0))
        self.desk = self._load("desk", S.desk_urdf(spec))
        self._texture_desk()
        self.plank = self._load("plank", S.plank_urdf(spec))
        self.drawer = self._load("drawer", S.drawer_urdf(spec))
        self.slider = self._load("slider", S.slider_urdf(spec))
        self.button = self._load("button", S.button_urdf(spec), pos=(spec.button_x, S.BUTTON_Y, 0))
        self.switch = self._load("switch", S.switch_urdf(spec), pos=(spec.switch_x, S.SWITCH_Y, 0))
        self.blocks = {}
        for name in S.BLOCKS:
            size = S.BLOCK_SIZES[spec.block_sizes[name]]
            uid = self._load(name, S.block_urdf(name, size), pos=(0, 0, 1.0), fixed=False)
            self._call(p.changeDynamics, uid, -1, lateralFriction=1.0, spinningFriction=0.002, rollingFriction=0.0,
                       restitution=0.0)
            self.blocks[name] = uid
        orn = p.getQuaternionFromEuler((0, 0, math.pi / 2))
        self.robot = self._call(p.loadURDF, self._lite_panda_urdf(data_path), basePosition=S.ROBOT_BASE,
                                baseOrientation=orn, useFixedBase=True)
        for j in FINGER_JOINTS:
            self._call(p.changeDynamics, self.robot, j, lateralFriction=2.0, spinningFriction=0.01)
        # articulated parts: joint friction as a velocity motor, the button sprung by a position motor
        for body, force in ((self.drawer, 6.0), (self.slider, 6.0), (self.switch, 2.0)):
            self._call(p.setJointMotorControl2, body, 0, p.VELOCITY_CONTROL, targetVelocity=0, force=force)
        self._call(p.setJointMotorControl2, self.button, 0, p.POSITION_CONTROL, targetPosition=0.0, force=4.0)
        self._joint_of = {"slider": self.slider, "drawer": self.drawer, "button": self.button, "switch": self.switch}
        self.body_names = {self.floor: "floor", self.desk: "table", self.plank: "plank", self.drawer: "drawer",
                           self.slider: "slider", self.button: "button", self.switch: "switch", self.robot: "robot"}
        self.body_names.update({uid: name for name, uid in self.blocks.items()})
        self._seg_lut = self._segmentation_lut()
        self.floor_visual = self._floor_drawn_last(data_path)

    def _floor_drawn_last(self, data_path: str) -> int:
        """Draw the floor after everything else -> the uid of the body that shows it.

        TinyRenderer draws bodies in the order they were made and shades every fragment that passes the depth test
        so far, so the floor, made first, was shaded under the whole scene before the desk covered it. A visual-only
        copy made last (no collision shape: physics is untouched) is shaded only where it shows, and the loaded
        floor keeps its collision box with its visual made transparent (TinyRenderer skips it). Frames and
        segmentation stay bit-identical (no two surfaces meet the floor at equal depth).
        """
        p = self._p
        self._call(p.changeVisualShape, self.floor, -1, rgbaColor=(1, 1, 1, 0))
        shape = self._call(p.createVisualShape, p.GEOM_MESH, fileName=f"{data_path}/plane100.obj", rgbaColor=(1, 1, 1, 1))
        return self._call(p.createMultiBody, baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=shape,
                          basePosition=(0, 0, 0))

    def _lite_panda_urdf(self, data_path: str) -> str:
        """pybullet_data's Panda with its collision meshes (~3.5k triangles) also used as visuals.

        The visual meshes have ~100k triangles and TinyRenderer's cost is dominated by them; physics
        and segmentation are unchanged (physics always used the collision meshes).
        """
        root = f"{data_path}/franka_panda"
        with open(f"{root}/panda.urdf") as f:
            text = f.read()
        text = text.replace("package://meshes/visual/", f"{root}/meshes/collision/")
        text = text.replace("package://meshes/", f"{root}/meshes/")
        return S.write_urdf(self._tmp, "panda_lite", text)

    def _texture_desk(self) -> None:
        """Put the scene's procedural wood texture on the desk and the drawer."""
        import struct

        path = f"{self._tmp}/wood_{self.scene}.tga"
        tex = S.wood_texture(self.scene_spec.desk_rgb, seed="ABCD".index(self.scene))
        header = struct.pack("<BBBHHBHHHHBB", 0, 0, 2, 0, 0, 0, 0, 0, tex.shape[1], tex.shape[0], 24, 0x20)
        with open(path, "wb") as f:  # uncompressed TGA (BGR, top-left origin): no imaging library needed
            f.write(header + np.ascontiguousarray(tex[..., ::-1]).tobytes())
        self._wood = self._call(self._p.loadTexture, path)
        self._call(self._p.changeVisualShape, self.desk, -1, textureUniqueId=self._wood, rgbaColor=(1, 1, 1, 1))

    def _segmentation_lut(self) -> dict[int, np.ndarray]:
        """body uid -> int16 lookup from (link index + 1) to entity id."""
        inv = {v: k for k, v in ENTITY_NAMES.items()}
        lut = {self.desk: [inv["table"]], self.plank: [inv["table"]],
               self.drawer: [inv["drawer"], inv["drawer"], inv["drawer handle"]],
               self.slider: [inv["slider"]] * 3, self.button: [inv["button"], inv["button"], inv["led"]],
               self.switch: [inv["switch"], inv["switch"], inv["lightbulb"]]}
        lut[self.robot] = [inv["robot arm"]] * 9 + [inv["gripper"]] * 4  # links -1..7 arm, 8..11 hand/fingers
        for name, uid in self.blocks.items():
            lut[uid] = [inv[name.replace("_", " ")]]
        return {k: np.asarray(v, dtype=np.int16) for k, v in lut.items()}

    def _ik(self, pos: np.ndarray, euler: np.ndarray, iterations: int = 30) -> list[float]:
        p = self._p
        orn = p.getQuaternionFromEuler(euler.tolist())
        sol = self._call(p.calculateInverseKinematics, self.robot, TCP_LINK, pos.tolist(), orn,
                         lowerLimits=LOWER + [0.0, 0.0], upperLimits=UPPER + [0.04, 0.04],
                         jointRanges=[u - lo for lo, u in zip(LOWER, UPPER)] + [0.04, 0.04],
                         restPoses=list(NEUTRAL_JOINTS) + [0.04, 0.04], maxNumIterations=iterations, residualThreshold=1e-5)
        return [float(np.clip(v, lo, u)) for v, lo, u in zip(sol[:7], LOWER, UPPER)]

    # ------------------------------------------------------------------ state
    def _joint(self, name: str) -> float:
        return float(self._call(self._p.getJointState, self._joint_of[name], 0)[0])

    def _lightbulb(self) -> int:
        return int(self._joint("switch") > SWITCH_ON)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Current tcp position (3,) and euler xyz (3,)."""
        ls = self._call(self._p.getLinkState, self.robot, TCP_LINK, computeForwardKinematics=True)
        return np.array(ls[4]), np.array(self._p.getEulerFromQuaternion(ls[5]))

    def robot_obs(self) -> np.ndarray:
        """(15,) tcp xyz, tcp euler, gripper width, 7 joints, gripper action."""
        pos, euler = self.tcp_pose()
        states = self._call(self._p.getJointStates, self.robot, ARM_JOINTS + FINGER_JOINTS)
        q = [s[0] for s in states]
        width = q[7] + q[8]
        return np.concatenate([pos, euler, [width], q[:7], [self._gripper_action]]).astype(np.float64)

    def scene_obs(self) -> np.ndarray:
        """(24,) slider, drawer, button, switch, lightbulb, led, then 3 blocks x (xyz, euler)."""
        out = [self._joint("slider"), self._joint("drawer"), self._joint("button"), self._joint("switch"),
               float(self._lightbulb()), float(self._led)]
        for name in S.BLOCKS:
            pos, orn = self._call(self._p.getBasePositionAndOrientation, self.blocks[name])
            out.extend(pos)
            out.extend(self._p.getEulerFromQuaternion(orn))
        return np.asarray(out, dtype=np.float64)

    def _contacts(self, uid: int) -> frozenset[str]:
        pts = self._call(self._p.getContactPoints, bodyA=uid)
        return frozenset(self.body_names.get(c[2], "other") for c in pts if c[8] < 0.002)

    def get_info(self) -> dict[str, Any]:
        """State the task oracle compares: joints, light states, block poses and contacts."""
        blocks = {}
        for name, uid in self.blocks.items():
            pos, orn = self._call(self._p.getBasePositionAndOrientation, uid)
            blocks[name] = {"pos": np.array(pos), "orn": np.array(orn), "contacts": self._contacts(uid)}
        return {
            "scene": self.scene,
            "robot_obs": self.robot_obs(),
            "scene_obs": self.scene_obs(),
            "joints": {k: self._joint(k) for k in self._joint_of},
            "lights": {"led": int(self._led), "lightbulb": self._lightbulb()},
            "blocks": blocks,
            "grasped": [n for n, b in blocks.items() if b["contacts"] == frozenset({"robot"})],
        }

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None, scene_obs=None, robot_obs=None, options: dict | None = None):
        """Reset to scene_obs (24,) / robot_obs (15,) if given, else a random valid scene; -> (obs, info).

        gymnasium-style ``options={"scene_obs": ..., "robot_obs": ...}`` are accepted too; a seed reseeds
        ``np_random``, which draws the random scenes.
        """
        from .state import random_scene_obs

        options = dict(options or {})
        scene_obs = options.pop("scene_obs", scene_obs)
        robot_obs = options.pop("robot_obs", robot_obs)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; accepted: scene_obs, robot_obs")
        super().reset(seed=None if seed is None else operator.index(seed))
        if scene_obs is None:
            scene_obs = random_scene_obs(self.scene_spec, self.np_random)
        scene_obs = np.asarray(scene_obs, dtype=np.float64)
        if scene_obs.shape != (24,) or not np.all(np.isfinite(scene_obs)):
            raise ValueError(f"scene_obs must be a finite (24,) CALVIN vector, got shape {scene_obs.shape}")
        p = self._p
        for i, name in enumerate(("slider", "drawer", "button", "switch")):
            lo, hi = S.JOINT_RANGES[name]
            self._call(p.resetJointState, self._joint_of[name], 0, float(np.clip(scene_obs[i], lo, hi)))
        self._led = int(scene_obs[5] > 0.5)
        self._button_down = self._joint("button") < BUTTON_PRESSED
        for k, name in enumerate(S.BLOCKS):
            xyz, euler = scene_obs[6 + 6 * k: 9 + 6 * k], scene_obs[9 + 6 * k: 12 + 6 * k]
            self._call(p.resetBasePositionAndOrientation, self.blocks[name], xyz.tolist(),
                       p.getQuaternionFromEuler(euler.tolist()))
            self._call(p.resetBaseVelocity, self.blocks[name], [0, 0, 0], [0, 0, 0])
        if robot_obs is None:
            joints, width, grip = list(NEUTRAL_JOINTS), 0.08, 1.0
        else:
            robot_obs = np.asarray(robot_obs, dtype=np.float64)
            if robot_obs.shape != (15,) or not np.all(np.isfinite(robot_obs)):
                raise ValueError(f"robot_obs must be a finite (15,) CALVIN vector, got shape {robot_obs.shape}")
            joints, width, grip = robot_obs[7:14].tolist(), float(robot_obs[6]), float(robot_obs[14])
        for j, q in zip(ARM_JOINTS, joints):
            self._call(p.resetJointState, self.robot, j, q)
        for j in FINGER_JOINTS:
            self._call(p.resetJointState, self.robot, j, float(np.clip(width / 2, 0, 0.04)))
        self._gripper_action = 1.0 if grip >= 0 else -1.0
        self._target_pos, self._target_euler = self.tcp_pose()
        self._arm_targets = list(joints)
        self._steps = 0
        for _ in range(2 * (PHYSICS_HZ // CONTROL_HZ)):  # let blocks settle under the held arm
            self._substep()
        self._light_colours(force=True)
        return self._obs(), self._step_info()

    # ------------------------------------------------------------------ step
    def step(self, action):
        """action (7,) -> (obs, reward 0.0, terminated False, truncated, info)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a finite (7,) vector, got {np.asarray(action).shape} {a}")
        if self.action_mode == "relative":
            a = np.clip(a, -1.0, 1.0)
            pos, euler = self._target_pos, self._target_euler
            actual, _ = self.tcp_pose()
            if np.linalg.norm(pos - actual) > 0.08:  # blocked: do not wind the target up
                pos = actual
            pos = pos + a[:3] * MAX_REL_POS
            euler = _wrap(euler + a[3:6] * MAX_REL_ORN)
        else:
            pos, euler = a[:3].copy(), _wrap(a[3:6])
        lo, hi = np.array([w[0] for w in WORKSPACE]), np.array([w[1] for w in WORKSPACE])
        self._target_pos, self._target_euler = np.clip(pos, lo, hi), euler
        self._gripper_action = 1.0 if a[6] >= 0 else -1.0
        self._arm_targets = self._ik(self._target_pos, self._target_euler)
        for _ in range(PHYSICS_HZ // CONTROL_HZ):
            self._substep()
        self._guard()
        self._steps += 1
        self._light_colours()
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        return self._obs(), 0.0, False, bool(truncated), self._step_info()

    def _substep(self) -> None:
        p = self._p
        self._call(p.setJointMotorControlArray, self.robot, ARM_JOINTS, p.POSITION_CONTROL,
                   targetPositions=self._arm_targets, forces=ARM_FORCES, positionGains=[0.2] * 7)
        finger = 0.04 if self._gripper_action > 0 else 0.0
        self._call(p.setJointMotorControlArray, self.robot, FINGER_JOINTS, p.POSITION_CONTROL,
                   targetPositions=[finger, finger], forces=[GRIPPER_FORCE] * 2, positionGains=[0.05] * 2)
        self._call(p.stepSimulation)
        q = self._joint("button")
        if not self._button_down and q < BUTTON_PRESSED:
            self._button_down = True
            self._led = 1 - self._led
        elif self._button_down and q > BUTTON_RELEASED:
            self._button_down = False

    def _guard(self) -> None:
        """Raise SimulationError on NaN or exploding robot / block state."""
        states = self._call(self._p.getJointStates, self.robot, ARM_JOINTS)
        q = np.array([s[0] for s in states])
        dq = np.array([s[1] for s in states])
        bad = []
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))) or np.abs(dq).max() > 50:
            bad.append(f"robot joints q={np.round(q, 3)} dq={np.round(dq, 3)}")
        for name, uid in self.blocks.items():
            pos, _ = self._call(self._p.getBasePositionAndOrientation, uid)
            vel, _ = self._call(self._p.getBaseVelocity, uid)
            if not np.all(np.isfinite(pos)) or np.abs(pos).max() > 5.0 or np.linalg.norm(vel) > 20.0:
                bad.append(f"{name} pos={np.round(pos, 3)} vel={np.round(vel, 3)}")
        if bad:
            raise SimulationError(f"playtable physics blew up after {self._steps} steps: {'; '.join(bad)}. "
                                  "Reset the env (reset(seed=...)) to continue; check the actions for huge values.")

    def _step_info(self) -> dict[str, Any]:
        return {"scene": self.scene, "steps": self._steps}

    # ------------------------------------------------------------------ observations
    def _light_colours(self, force: bool = False) -> None:
        if self.render_enabled:
            self._show_lights(force)

    def _show_lights(self, force: bool = False) -> None:
        """Colour the LED and the lightbulb by their states (if changed since last shown, or `force`)."""
        state = (self._led, self._lightbulb())
        if not force and state == self._shown:
            return
        self._shown = state
        led = (0.1, 1.0, 0.2, 1) if self._led else (0.1, 0.3, 0.1, 1)
        bulb = (1.0, 0.95, 0.2, 1) if state[1] else (0.45, 0.42, 0.2, 1)
        self._call(self._p.changeVisualShape, self.button, 1, rgbaColor=led)
        self._call(self._p.changeVisualShape, self.switch, 1, rgbaColor=bulb)

    def _obs(self) -> dict[str, Any]:
        obs = {"robot_obs": self.robot_obs(), "scene_obs": self.scene_obs()}
        if self.render_enabled:
            obs.update(self.render_static(segmentation=self.segmentation is True))
            if self.gripper_camera:
                obs["rgb_gripper"] = self.render_gripper()
        return obs

    def render_static(self, segmentation: bool = True) -> dict[str, np.ndarray]:
        """rgb_static uint8 (S, S, 3), seg_static int16 (S, S) (unless segmentation=False) and, with depth,
        depth_static float32 (S, S); S = static_size."""
        p, cam, size = self._p, STATIC_CAMERA, self.static_size
        near, far = cam["near"], cam["far"]
        view = p.computeViewMatrix(cam["eye"], cam["target"], cam["up"])
        proj = p.computeProjectionMatrixFOV(cam["fov"], 1.0, near, far)
        flags = p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgb, depth, seg = self._call(p.getCameraImage, size, size, view, proj, renderer=p.ER_TINY_RENDERER,
                                           flags=flags, shadow=0)
        out = {"rgb_static": np.asarray(rgb, dtype=np.uint8).reshape(size, size, 4)[..., :3].copy()}
        if segmentation:
            out["seg_static"] = self._entity_ids(np.asarray(seg).reshape(size, size))
        if self.depth:
            d = np.asarray(depth, dtype=np.float32).reshape(size, size)
            out["depth_static"] = far * near / (far - (far - near) * d)
        return out

    def segment_static(self) -> np.ndarray:
        """seg_static int16 (S, S) at the current state, for the step that reads it (an env made with
        segmentation="on_demand" leaves it out of its observations); the frame's rgb is the observation's."""
        return self.render_static(segmentation=True)["seg_static"]

    def render_gripper(self) -> np.ndarray:
        """rgb_gripper uint8 (84, 84, 3) from a camera on the hand looking along the fingers."""
        p = self._p
        ls = self._call(p.getLinkState, self.robot, HAND_LINK, computeForwardKinematics=True)
        rot = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        eye = np.array(ls[4]) + rot @ np.array([0.05, 0.0, 0.02])
        target = eye + rot @ np.array([0.0, 0.0, 0.3])
        view = p.computeViewMatrix(eye.tolist(), target.tolist(), (rot @ np.array([1.0, 0.0, 0.0])).tolist())
        proj = p.computeProjectionMatrixFOV(75.0, 1.0, 0.01, 2.0)
        _, _, rgb, _, _ = self._call(p.getCameraImage, 84, 84, view, proj, renderer=p.ER_TINY_RENDERER,
                                     flags=p.ER_NO_SEGMENTATION_MASK, shadow=0)
        return np.asarray(rgb, dtype=np.uint8).reshape(84, 84, 4)[..., :3].copy()

    def _entity_ids(self, seg: np.ndarray) -> np.ndarray:
        out = np.zeros(seg.shape, dtype=np.int16)
        valid = seg >= 0
        body = np.where(valid, seg & ((1 << 24) - 1), -1)
        link1 = np.where(valid, (seg >> 24), 0)  # link index + 1
        for uid, lut in self._seg_lut.items():
            m = body == uid
            if m.any():
                out[m] = lut[np.clip(link1[m], 0, len(lut) - 1)]
        return out

    def render(self) -> np.ndarray | None:
        """render_mode "rgb_array": the static camera's rgb uint8 (S, S, 3); None without a render_mode."""
        if self.render_mode is None:
            return None
        self._show_lights()  # an env without images in its observations has not coloured them
        return self.render_static(segmentation=False)["rgb_static"]

    def multistep_protocol(self):
        """CALVIN's multistep protocol on this env (symbolic reset, task oracle, validation instructions)."""
        from visaflow_envs.calvin.evaluate import PlaytableProtocol

        return PlaytableProtocol(self)

    @staticmethod
    def scripted_expert(**options):
        """This env's scripted expert (the `expert` policy plugin asks the env it is given for it)."""
        from visaflow_envs.playtable.expert import ExpertPolicy

        return ExpertPolicy(**options)

    def close(self) -> None:
        """Disconnect pybullet and delete the generated assets."""
        if getattr(self, "_cid", None) is not None:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            finally:
                self._cid = None
                shutil.rmtree(self._tmp, ignore_errors=True)

    def __del__(self):
        if getattr(self, "_cid", None) is not None and self._p.isConnected(physicsClientId=self._cid):
            self.close()


def _scene_obs_space() -> gymnasium.spaces.Box:
    """(24,): 4 joints, lightbulb and LED states in [0, 1], then 3 blocks x (xyz, euler xyz)."""
    block_low, block_high = (-spaces.INF,) * 3 + spaces.EULER_LOW, (spaces.INF,) * 3 + spaces.EULER_HIGH
    return spaces.box((-spaces.INF,) * 4 + (0.0, 0.0) + block_low * 3, (spaces.INF,) * 4 + (1.0, 1.0) + block_high * 3)


def _absolute_action_space() -> gymnasium.spaces.Box:
    """(7,) tcp xyz in the WORKSPACE box (m), euler xyz in [-pi, pi] (rad), gripper (>= 0 open) in [-1, 1]."""
    return gymnasium.spaces.Box(np.array([w[0] for w in WORKSPACE] + [-np.pi] * 3 + [-1.0]),
                                np.array([w[1] for w in WORKSPACE] + [np.pi] * 3 + [1.0]), dtype=np.float64)


def _wrap(angles: np.ndarray) -> np.ndarray:
    return (np.asarray(angles) + np.pi) % (2 * np.pi) - np.pi
