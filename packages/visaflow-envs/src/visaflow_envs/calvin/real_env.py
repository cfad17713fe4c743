"""`CalvinEnv`: the real CALVIN simulator (mees/calvin_env) behind visaflow's Env contract.

calvin_env and calvin_agent are not on PyPI; install them from the CALVIN repository (see the error
message). The env is built like CALVIN's evaluate_policy.py builds it (`get_env(<dataset>/validation)`),
the task oracle and validation instructions come from calvin_models' configs, and initial states from
`get_env_state_for_initial_condition`, so `visaflow eval --env calvin` runs CALVIN's own protocol.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

INSTALL_HINT = (
    "The `calvin` env wraps the real CALVIN simulator, which is not on PyPI. Install it with\n"
    "  git clone --recurse-submodules https://github.com/mees/calvin.git && cd calvin && sh install.sh\n"
    "(this installs calvin_env and calvin_agent), download a dataset (e.g. task_ABC_D or the debug set) and pass\n"
    "  -o dataset_path=/path/to/task_ABC_D   (or set VISAFLOW_CALVIN_DATASET).\n"
    "Without it, use the built-in CALVIN-style env: --env playtable."
)


class CalvinNotInstalledError(ImportError):
    """calvin_env / calvin_agent are not importable."""


def _import_calvin():
    try:
        import calvin_agent
        from calvin_agent.evaluation.utils import get_env_state_for_initial_condition
        from calvin_env.envs.play_table_env import get_env
    except ImportError as exc:
        raise CalvinNotInstalledError(f"{exc}.\n{INSTALL_HINT}") from exc
    return get_env, Path(calvin_agent.__file__).resolve().parent.parent / "conf", get_env_state_for_initial_condition


class _CalvinProtocol:
    """Multistep-protocol adapter over the real env (see visaflow_envs.calvin.evaluate.protocol_for)."""

    recoverable: tuple[type[BaseException], ...] = ()

    def __init__(self, env: CalvinEnv):
        self.env = env

    def reset(self, state: dict, seed: int):
        robot_obs, scene_obs = self.env._initial_condition(state)
        return self.env.reset(seed=seed, robot_obs=robot_obs, scene_obs=scene_obs)

    def info(self) -> dict:
        return self.env.get_info()

    def success(self, start_info: dict, info: dict, task: str) -> bool:
        return task in self.env.task_oracle.get_task_info_for_set(start_info, info, {task})

    def instruction(self, task: str) -> str:
        return self.env.validation_instructions[task][0]


class CalvinEnv:
    """The real CALVIN env; observations in visaflow's layout (rgb_static, rgb_gripper, robot_obs, scene_obs).

    dataset_path: a CALVIN dataset root (its validation/ folder configures the scene, as in CALVIN's
    evaluation). `scene` is recorded for reference: the scene is the dataset's (D for task_ABC_D).
    CALVIN's renderer always draws images, so `render` is accepted for interface parity only.
    """

    entity_names: ClassVar[dict[int, str]] = {}  # CALVIN renders no entity segmentation

    def __init__(self, dataset_path: str | os.PathLike | None = None, scene: str = "D", render: bool = True, show_gui: bool = False):
        get_env, self._conf_dir, self._initial_condition = _import_calvin()
        dataset_path = dataset_path or os.environ.get("VISAFLOW_CALVIN_DATASET")
        if not dataset_path:
            raise ValueError(f"CalvinEnv needs dataset_path (a CALVIN dataset root with validation/).\n{INSTALL_HINT}")
        validation = Path(dataset_path) / "validation"
        if not validation.is_dir():
            raise FileNotFoundError(f"{validation} not found: dataset_path must be a CALVIN dataset root (task_ABC_D, debug)")
        import hydra
        from omegaconf import OmegaConf

        self.scene, self.render = scene, render
        self._env = get_env(validation, show_gui=show_gui)
        self.task_oracle = hydra.utils.instantiate(OmegaConf.load(self._conf_dir / "callbacks/rollout/tasks/new_playtable_tasks.yaml"))
        self.validation_instructions = OmegaConf.load(self._conf_dir / "annotations/new_playtable_validation.yaml")

    @staticmethod
    def _convert(obs: dict) -> dict[str, Any]:
        out = {"robot_obs": np.asarray(obs["robot_obs"]), "scene_obs": np.asarray(obs["scene_obs"])}
        for key, value in obs.get("rgb_obs", {}).items():
            out[key] = np.asarray(value)
        for key, value in obs.get("depth_obs", {}).items():
            out[key] = np.asarray(value)
        return out

    def reset(self, seed: int | None = None, robot_obs=None, scene_obs=None, **options: Any):
        """-> (obs, info); robot_obs (15,) / scene_obs (24,) set the state as in CALVIN."""
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; accepted: seed, robot_obs, scene_obs")
        if seed is not None:
            np.random.seed(seed % 2**32)
        obs = self._env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        return self._convert(obs), self._env.get_info()

    def step(self, action):
        """action (7,) relative CALVIN action -> (obs, reward, terminated, truncated, info)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise ValueError(f"action must be (7,), got {np.asarray(action).shape}")
        a[6] = 1.0 if a[6] >= 0 else -1.0
        obs, reward, done, info = self._env.step(a)
        return self._convert(obs), float(reward), bool(done), False, info

    def get_info(self) -> dict:
        return self._env.get_info()

    def multistep_protocol(self) -> _CalvinProtocol:
        return _CalvinProtocol(self)

    def close(self) -> None:
        self._env.close()
