"""FrankaEnv: a MuJoCo Franka Panda at a table with a container, an eggplant and a target region.

Same contract as the playtable: ``reset(seed=None, scene_obs=None, robot_obs=None, task=None)`` and
``step(action)`` with a 7-d relative action in CALVIN scaling (world-frame TCP delta xyz * 50 (so 1.0 is
2 cm), euler delta * 20 (1.0 is 0.05 rad), gripper +1 open / -1 close), clipped to (-1, 1), 30 Hz control:
each step's TCP goal is the measured TCP pose plus the delta, solved to joint targets by damped
least-squares IK and tracked by the Panda's joint position servos (gravity compensated).

Observations: rgb_static uint8 (200, 200, 3) (front, eye-to-hand camera), rgb_gripper uint8 (84, 84, 3)
(wrist camera), robot_obs float64 (15,) in CALVIN's layout (tcp xyz, tcp euler, gripper width, 7 arm
joints, last gripper action), scene_obs float64 (24,) in :data:`SCENE_OBS_LAYOUT`, seg_static int16
(200, 200) entity ids named by ``env.entity_names``.

It is a ``gymnasium.Env`` (``observation_space`` a ``spaces.Dict`` of exactly those keys, ``action_space``
the (7,) relative action in [-1, 1]), registered as ``visaflow/Franka-v0``.
"""

from __future__ import annotations

import operator
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from visaflow_core.rotations import euler_to_matrix, matrix_to_euler

from visaflow_envs import spaces
from visaflow_envs.franka import scene, tasks
from visaflow_envs.franka.kinematics import PandaIK
from visaflow_envs.rendering import mujoco_backend

# choose the GL backend when this module is imported, before anyone imports mujoco; with no working
# backend, state-only use (render=False) still works and FrankaEnv(render=True) raises the install hint
try:
    mujoco_backend()
except RuntimeError:
    pass

#: scene_obs (24,) slices: the rest ([14:24]) is zero padding
SCENE_OBS_LAYOUT = {
    "container_pos": slice(0, 3),
    "container_euler": slice(3, 6),
    "eggplant_pos": slice(6, 9),
    "eggplant_euler": slice(9, 12),
    "target_xy": slice(12, 14),
}
SCENE_OBS_DIM = 24

#: entity id -> name in seg_static (0 is background)
ENTITY_NAMES = {1: "gripper", 2: "robot arm", 3: "container", 4: "eggplant", 5: "target region", 6: "table"}

#: relative-action scaling (CALVIN): metres and radians per unit action
MAX_REL_POS = 0.02
MAX_REL_ORN = 0.05
#: TCP workspace box (metres): goals are clipped into it
WORKSPACE = (np.array([0.25, -0.45, 0.02]), np.array([0.8, 0.45, 0.45]))
#: home: TCP at (0.45, 0, 0.30) pointing down, fingers open
HOME_JOINTS = np.array([0.0, -0.281, 0.0, -2.396, 0.0, 0.544, 0.0])
GRIPPER_OPEN = 0.04
CONTROL_HZ = 30


def _check_gl(backend: str) -> None:
    """Fail early, with the fix, when mujoco was imported before its GL backend was chosen."""
    from mujoco.rendering.classic import gl_context

    imported_with = getattr(gl_context, "_MUJOCO_GL", backend)
    if imported_with != backend:
        raise RuntimeError(
            f"mujoco was imported with MUJOCO_GL={imported_with!r} but headless rendering needs {backend!r}: "
            "import visaflow_envs.franka (or call visaflow_envs.rendering.mujoco_backend()) before importing "
            f"mujoco, or set MUJOCO_GL={backend} in the environment."
        )


class FrankaEnv(gymnasium.Env):
    """The Franka tabletop scene (see the module docstring for the observation/action contract).

    Options: ``render`` (False skips the cameras: observations then hold robot_obs and scene_obs only,
    for fast expert checks), ``image_size`` (front camera, default 200), ``gripper_size`` (wrist, 84),
    ``task`` (default task for reset), ``seed`` (layouts drawn when reset gets no seed),
    ``max_episode_steps`` (steps after which ``truncated`` is True), ``render_mode`` ("rgb_array":
    ``render()`` returns the front camera's frame, gymnasium's convention).
    """

    entity_names: ClassVar[dict[int, str]] = dict(ENTITY_NAMES)
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    @staticmethod
    def scripted_expert(**options):
        """This env's scripted expert (the `expert` policy plugin asks the env it is given for it)."""
        from visaflow_envs.franka.expert import FrankaExpert

        return FrankaExpert(**options)

    def __init__(
        self,
        render: bool = True,
        image_size: int = 200,
        gripper_size: int = 84,
        task: str | None = None,
        seed: int | None = None,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        import mujoco

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if render or render_mode is not None:
            _check_gl(mujoco_backend())
        if image_size <= 0 or gripper_size <= 0:
            raise ValueError(f"image sizes must be positive, got {image_size} and {gripper_size}")
        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(scene.scene_xml())
        self.data = mujoco.MjData(self.model)
        self.render_enabled = bool(render)
        self.render_mode = render_mode
        self.image_size, self.gripper_size = int(image_size), int(gripper_size)
        self.default_task = tasks.check_task(task) if task is not None else None
        self.max_episode_steps = max_episode_steps
        self.observation_space = self._observation_space()
        self.action_space = spaces.relative_action()
        if seed is not None:  # layouts drawn by reset() without a seed come from gymnasium's np_random
            self._np_random, self._np_random_seed = seeding.np_random(operator.index(seed))
        self.task: str | None = None
        self.n_substeps = scene.N_SUBSTEPS
        self.ik = PandaIK(self.model, "tcp", HOME_JOINTS)
        self._tcp = self.model.site("tcp").id
        self._target_geom = self.model.geom("target_region").id
        self._container_q = self.model.joint("container").qposadr[0]
        self._eggplant_q = self.model.joint("eggplant").qposadr[0]
        self._container_v = self.model.joint("container").dofadr[0]
        self._eggplant_v = self.model.joint("eggplant").dofadr[0]
        self._geom_entity = self._entity_of_geoms()
        self._renderers: dict[str, Any] = {}
        self._steps = 0
        self._gripper_action = 1.0
        self._q_cmd = HOME_JOINTS.copy()
        self.start_info: dict[str, Any] = {}

    # ------------------------------------------------------------------ scene
    def _observation_space(self) -> gymnasium.spaces.Dict:
        """The spaces of exactly the keys `observe()` returns with this env's render option."""
        # positions, target and the zero padding [14:24] unbounded (gymnasium warns at every make about a
        # Box whose low equals its high), the euler angles bounded
        L = SCENE_OBS_LAYOUT
        low, high = np.full(SCENE_OBS_DIM, -spaces.INF), np.full(SCENE_OBS_DIM, spaces.INF)
        for name in ("container", "eggplant"):
            low[L[f"{name}_euler"]], high[L[f"{name}_euler"]] = spaces.EULER_LOW, spaces.EULER_HIGH
        boxes = {"robot_obs": spaces.robot_obs(), "scene_obs": spaces.box(low, high)}
        if self.render_enabled:
            boxes.update(rgb_static=spaces.rgb(self.image_size), rgb_gripper=spaces.rgb(self.gripper_size),
                         seg_static=spaces.segmentation(self.image_size, ENTITY_NAMES))
        return gymnasium.spaces.Dict(boxes)

    def _entity_of_geoms(self) -> np.ndarray:
        """geom id -> entity id (ENTITY_NAMES), 0 for geoms outside every entity (floor)."""
        m = self._mj
        gripper_meshes = {
            m.mj_name2id(self.model, m.mjtObj.mjOBJ_MESH, n)
            for n in ("hand_viz", "hand_col", "finger_viz", "finger_col")
        }
        finger_bodies = {self.model.body(n).id for n in ("panda0_leftfinger", "panda0_rightfinger")}
        robot_bodies = {i for i in range(self.model.nbody) if self.model.body(i).name.startswith("panda0_")}
        by_name = {v: k for k, v in ENTITY_NAMES.items()}
        out = np.zeros(self.model.ngeom, dtype=np.int16)
        for g in range(self.model.ngeom):
            body = int(self.model.geom_bodyid[g])
            name = self.model.body(body).name
            if body in finger_bodies or (
                self.model.geom_type[g] == m.mjtGeom.mjGEOM_MESH
                and self.model.geom_dataid[g] in gripper_meshes
            ):
                out[g] = by_name["gripper"]
            elif body in robot_bodies:
                out[g] = by_name["robot arm"]
            elif name in ("container", "eggplant"):
                out[g] = by_name[name]
            elif self.model.geom(g).name == "target_region":
                out[g] = by_name["target region"]
            elif self.model.geom(g).name == "table":
                out[g] = by_name["table"]
        return out

    def _set_free(self, qadr: int, vadr: int, pos: np.ndarray, euler: np.ndarray) -> None:
        quat = np.zeros(4)
        self._mj.mju_mat2Quat(quat, euler_to_matrix(euler).reshape(-1))
        self.data.qpos[qadr : qadr + 3] = pos
        self.data.qpos[qadr + 3 : qadr + 7] = quat
        self.data.qvel[vadr : vadr + 6] = 0.0

    def _free_pose(self, qadr: int) -> tuple[np.ndarray, np.ndarray]:
        mat = np.zeros(9)
        self._mj.mju_quat2Mat(mat, self.data.qpos[qadr + 3 : qadr + 7])
        return self.data.qpos[qadr : qadr + 3].copy(), matrix_to_euler(mat)

    # ------------------------------------------------------------------ API
    def reset(
        self,
        seed: int | None = None,
        scene_obs: np.ndarray | None = None,
        robot_obs: np.ndarray | None = None,
        task: str | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Place the scene (sampled for `task` from `seed`, or given by scene_obs (24,)) and the robot
        (home, or robot_obs (15,) whose joints [7:14], gripper width [6] and action [14] are used) -> (obs, info).

        gymnasium-style ``options={"scene_obs": ..., "robot_obs": ..., "task": ...}`` are accepted too; a
        seed reseeds ``np_random``, which draws the layouts.
        """
        options = dict(options or {})
        scene_obs = options.pop("scene_obs", scene_obs)
        robot_obs = options.pop("robot_obs", robot_obs)
        task = options.pop("task", task)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; accepted: scene_obs, robot_obs, task")
        task = task if task is not None else self.default_task
        self.task = tasks.check_task(task) if task is not None else None
        super().reset(seed=None if seed is None else operator.index(seed))
        if scene_obs is None:
            scene_obs = tasks.sample_scene(self.np_random, task)
        scene_obs = np.asarray(scene_obs, dtype=float)
        if scene_obs.shape != (SCENE_OBS_DIM,) or not np.isfinite(scene_obs).all():
            raise ValueError(
                f"scene_obs must be finite ({SCENE_OBS_DIM},) in SCENE_OBS_LAYOUT, got {scene_obs.shape}"
            )
        joints, width, grip = HOME_JOINTS.copy(), 2 * GRIPPER_OPEN, 1.0
        if robot_obs is not None:
            robot_obs = np.asarray(robot_obs, dtype=float)
            if robot_obs.shape != (15,) or not np.isfinite(robot_obs).all():
                raise ValueError(f"robot_obs must be finite (15,) in CALVIN's layout, got {robot_obs.shape}")
            joints, width, grip = (
                robot_obs[7:14].copy(),
                float(np.clip(robot_obs[6], 0.0, 2 * GRIPPER_OPEN)),
                float(robot_obs[14]),
            )
        self._mj.mj_resetData(self.model, self.data)
        self.data.qpos[:7] = joints
        self.data.qpos[7:9] = width / 2
        L = SCENE_OBS_LAYOUT
        self._set_free(
            self._container_q,
            self._container_v,
            scene_obs[L["container_pos"]],
            scene_obs[L["container_euler"]],
        )
        self._set_free(
            self._eggplant_q, self._eggplant_v, scene_obs[L["eggplant_pos"]], scene_obs[L["eggplant_euler"]]
        )
        self.model.geom_pos[self._target_geom, :2] = scene_obs[L["target_xy"]]
        self._q_cmd = joints.copy()
        self.data.ctrl[:7] = joints
        self._gripper_action = 1.0 if grip >= 0 else -1.0
        self.data.ctrl[7:9] = GRIPPER_OPEN if grip >= 0 else 0.0
        self._mj.mj_forward(self.model, self.data)
        for _ in range(60):  # let the objects settle on the table (1/8 s)
            self._mj.mj_step(self.model, self.data)
        self._steps = 0
        info = self.get_info()
        self.start_info = info
        return self.observe(), info

    def begin_subtask(self, task: str) -> dict[str, Any]:
        """Switch to `task` without moving anything (chained subtasks) -> the new start info."""
        self.task = tasks.check_task(task)
        self._steps = 0
        self.start_info = self.get_info()
        return self.start_info

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """action (7,) relative (CALVIN scaling, clipped to (-1, 1)) -> (obs, reward, terminated, truncated, info).

        With a task set at reset, reward is 1.0 and terminated is True once the task's success check
        holds against the reset state; otherwise reward is 0.0 and terminated False.
        """
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.shape != (7,) or not np.isfinite(action).all():
            raise ValueError(
                f"action must be a finite 7-d relative action (dx, dy, dz, droll, dpitch, dyaw, gripper), got {action.shape}"
            )
        action = np.clip(action, -1.0, 1.0)
        # CALVIN's relative control: the new TCP goal is the measured pose plus the scaled delta
        pos = np.clip(self.data.site_xpos[self._tcp] + action[:3] * MAX_REL_POS, *WORKSPACE)
        euler = matrix_to_euler(self.data.site_xmat[self._tcp]) + action[3:6] * MAX_REL_ORN
        self._q_cmd = self.ik.solve(self.data.qpos[:7], pos, euler_to_matrix(euler))
        self._gripper_action = 1.0 if action[6] >= 0 else -1.0
        self.data.ctrl[:7] = self._q_cmd
        self.data.ctrl[7:9] = GRIPPER_OPEN if self._gripper_action > 0 else 0.0
        for _ in range(self.n_substeps):
            self._mj.mj_step(self.model, self.data)
        self._steps += 1
        info = self.get_info()
        success = self.task is not None and tasks.task_success(self.task, self.start_info, info)
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        info["success"] = bool(success)
        return self.observe(), float(success), bool(success), bool(truncated), info

    def robot_obs(self) -> np.ndarray:
        """(15,) CALVIN layout: tcp xyz, tcp euler, gripper width, 7 arm joints, last gripper action."""
        return np.concatenate(
            [
                self.data.site_xpos[self._tcp],
                matrix_to_euler(self.data.site_xmat[self._tcp]),
                [self.data.qpos[7] + self.data.qpos[8]],
                self.data.qpos[:7],
                [self._gripper_action],
            ]
        )

    def scene_obs(self) -> np.ndarray:
        """(24,) in SCENE_OBS_LAYOUT."""
        out = np.zeros(SCENE_OBS_DIM)
        L = SCENE_OBS_LAYOUT
        out[L["container_pos"]], out[L["container_euler"]] = self._free_pose(self._container_q)
        out[L["eggplant_pos"]], out[L["eggplant_euler"]] = self._free_pose(self._eggplant_q)
        out[L["target_xy"]] = self.model.geom_pos[self._target_geom, :2]
        return out

    def _touching(self, body: str) -> bool:
        """Whether both fingers touch `body`."""
        fingers = {
            self.model.body("panda0_leftfinger").id: "l",
            self.model.body("panda0_rightfinger").id: "r",
        }
        target = self.model.body(body).id
        seen = set()
        for c in self.data.contact[: self.data.ncon]:
            b1, b2 = self.model.geom_bodyid[c.geom1], self.model.geom_bodyid[c.geom2]
            if b1 == target and b2 in fingers:
                seen.add(fingers[b2])
            elif b2 == target and b1 in fingers:
                seen.add(fingers[b1])
        return len(seen) == 2

    def get_info(self) -> dict[str, Any]:
        """State dict: robot_obs (15,), scene_obs (24,), and named copies the success checks read."""
        robot, scene_ = self.robot_obs(), self.scene_obs()
        L = SCENE_OBS_LAYOUT
        return {
            "robot_obs": robot,
            "scene_obs": scene_,
            "tcp_pos": robot[:3].copy(),
            "gripper_width": float(robot[6]),
            "container_pos": scene_[L["container_pos"]].copy(),
            "container_euler": scene_[L["container_euler"]].copy(),
            "eggplant_pos": scene_[L["eggplant_pos"]].copy(),
            "eggplant_euler": scene_[L["eggplant_euler"]].copy(),
            "target_xy": scene_[L["target_xy"]].copy(),
            "eggplant_grasped": self._touching("eggplant"),
            "steps": self._steps,
        }

    # ------------------------------------------------------------------ rendering
    def _renderer(self, key: str, size: int):
        if key not in self._renderers:
            r = self._mj.Renderer(self.model, size, size)
            flags = r.scene.flags
            for flag in (
                self._mj.mjtRndFlag.mjRND_SHADOW,
                self._mj.mjtRndFlag.mjRND_REFLECTION,
                self._mj.mjtRndFlag.mjRND_SKYBOX,
            ):
                flags[flag] = 0
            if key == "seg":
                r.enable_segmentation_rendering()
            self._renderers[key] = r
        return self._renderers[key]

    def _camera(self, key: str, size: int, camera: str) -> np.ndarray:
        """The frame of `camera` from the renderer `key` (rgb (size, size, 3); seg (size, size, 2))."""
        renderer = self._renderer(key, size)
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    def render_cameras(self) -> dict[str, np.ndarray]:
        """-> rgb_static uint8 (S, S, 3), rgb_gripper uint8 (G, G, 3), seg_static int16 (S, S)."""
        rgb_static = self._camera("static", self.image_size, "front").copy()
        rgb_gripper = self._camera("gripper", self.gripper_size, "wrist").copy()
        raw = self._camera("seg", self.image_size, "front")  # (S, S, 2): object id, object type
        geom = (raw[..., 1] == self._mj.mjtObj.mjOBJ_GEOM) & (raw[..., 0] >= 0)
        ids = np.zeros(raw.shape[:2], dtype=np.int16)
        ids[geom] = self._geom_entity[raw[..., 0][geom]]
        return {"rgb_static": rgb_static, "rgb_gripper": rgb_gripper, "seg_static": ids}

    def observe(self) -> dict[str, Any]:
        """The current observation dict (see the module docstring)."""
        obs: dict[str, Any] = {"robot_obs": self.robot_obs(), "scene_obs": self.scene_obs()}
        if self.render_enabled:
            obs.update(self.render_cameras())
        return obs

    def render(self) -> np.ndarray | None:
        """render_mode "rgb_array": the front camera's rgb uint8 (S, S, 3); None without a render_mode."""
        if self.render_mode is None:
            return None
        return self._camera("static", self.image_size, "front").copy()

    def close(self) -> None:
        """Free the renderers' GL contexts."""
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
