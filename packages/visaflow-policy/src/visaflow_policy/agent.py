"""`VisaFlowAgent`: the closed-loop ViSA-Flow policy (registry kind "policy", name "visaflow").

Each `step(obs, instruction)`: a new instruction re-grounds (`featurizer.reset`) and clears the history;
otherwise the featurizer streams (`featurizer.step`). The rolling history of z (n_tokens, D) and state
(robot_obs tcp pose + gripper) is left-padded to the model's history exactly as training windows are;
the first action of the predicted chunk (CVAE prior mean) is converted from the end-effector frame to
CALVIN's world-frame relative action with the current robot_obs and returned. With `temporal_ensemble=m` (the
agent's option, else the model config's; ACT's temporal ensembling, Zhao et al. 2023) the action of step t is
instead the weighted mean of the entries that the last `chunk` predictions made for step t (in step t's
end-effector frame, as trained), weights exp(-m i) with i = 0 the oldest, and the gripper opens when their
weighted mean open probability is > 0.5. A model with the gripper stream also reads obs["rgb_gripper"], encoded
by `featurizer.encode_gripper` (visaflow-encode's StreamingFlow); one with flow tokens reads the featurizer's
last tracked points (`last_points`, `last_visible`, `info`).
"""

from __future__ import annotations

import os
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visaflow_policy.geometry import ee_to_world_action, flow_geometry, state_features
from visaflow_policy.language import create_language_encoder
from visaflow_policy.modeling import VisaFlowModel


def segmentation_context(obs: dict[str, Any], entity_names: Any = None) -> dict[str, Any]:
    """The featurizer's `segmentation=` (for `sim` grounding) from an observation's seg_static, if it has one."""
    names = obs.get("entity_names", entity_names)
    if names is None or "seg_static" not in obs:
        return {}
    from visaflow_core import EntitySegmentation

    return {"segmentation": EntitySegmentation(obs["seg_static"], names)}


class FeaturizedAgent:
    """What every agent over a featurizer shares: `_observe` steps the featurizer on each frame, and a new
    instruction resets the agent, re-grounds and encodes the language once (into `self._lang`).

    Subclasses set featurizer, entity_names, language, device, run_dir, model (config.z_tokens / z_dim) and
    `_instruction`, and define reset().
    """

    def _observe(self, frame: np.ndarray, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """frame (H, W, 3) of obs -> z (z_tokens, z_dim) float32, checked against the model's input shape."""
        context = segmentation_context(obs, self.entity_names)
        if instruction != self._instruction:
            self.reset()
            z = self.featurizer.reset(frame, instruction, **context)
            self._instruction = instruction
            self._lang = torch.from_numpy(np.asarray(self.language.encode([instruction]), np.float32)).to(self.device)
        else:
            z = self.featurizer.step(frame, **context)
        cfg = self.model.config
        z = np.asarray(z, np.float32)
        if z.shape != (cfg.z_tokens, cfg.z_dim):
            raise ValueError(f"featurizer returned z of shape {z.shape}; the policy in {self.run_dir} was trained on "
                             f"({cfg.z_tokens}, {cfg.z_dim}): use the encoder the features were extracted with")
        return z


class VisaFlowAgent(FeaturizedAgent):
    """Closed-loop agent over a trained run folder (or checkpoint folder) and a `visaflow_core.Featurizer`.

    entity_names ({id: name}) lets the agent hand `segmentation=EntitySegmentation(obs["seg_static"], ...)`
    to the featurizer (the `sim` grounder reads it); an `entity_names` key in obs works as well.
    """

    def __init__(self, run_dir: str | os.PathLike, featurizer: Any, language: Any = None, device: str = "cpu",
                 entity_names: dict[int, str] | None = None, temporal_ensemble: float | None = None):
        if featurizer is None or not all(hasattr(featurizer, m) for m in ("reset", "step")):
            raise TypeError(
                "VisaFlowAgent needs a featurizer with reset(frame, instruction, **context) and step(frame, **context) "
                "(visaflow_core.Featurizer, e.g. visaflow-encode's streaming pipeline; `visaflow eval` builds one)"
            )
        self.run_dir = Path(run_dir)
        self.device = torch.device(device)
        self.model = VisaFlowModel.from_pretrained(self.run_dir, map_location=self.device).eval()
        cfg = self.model.config
        self.featurizer = featurizer
        self.language = language if language is not None else create_language_encoder(cfg.language, **cfg.language_options)
        self.entity_names = entity_names
        self._z: deque[np.ndarray] = deque(maxlen=cfg.history)
        self._state: deque[np.ndarray] = deque(maxlen=cfg.history)
        self._gripper: deque[np.ndarray] = deque(maxlen=cfg.history)
        self._flow: deque[np.ndarray] = deque(maxlen=cfg.history)
        if temporal_ensemble is not None:  # checked by the config, as a trained model's own value is
            cfg = cfg.replace(temporal_ensemble=temporal_ensemble)
        self.temporal_ensemble = None if cfg.temporal_ensemble is None else float(cfg.temporal_ensemble)
        # EE-frame arm chunks (chunk, 6) and open probabilities (chunk,) of the last `chunk` steps, oldest first
        self._chunks: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=cfg.chunk)
        if cfg.flow_tokens and not all(hasattr(featurizer, a) for a in ("last_points", "last_visible", "info")):
            raise TypeError(f"the policy in {self.run_dir} uses flow tokens; its featurizer needs last_points, "
                            f"last_visible and info (visaflow-encode's StreamingFlow has them)")
        if cfg.gripper_stream and not hasattr(featurizer, "encode_gripper"):
            raise TypeError(f"the policy in {self.run_dir} uses the gripper camera; its featurizer needs "
                            f"encode_gripper(frame) (visaflow-encode's StreamingFlow has it)")
        self._instruction: str | None = None
        self._lang: torch.Tensor | None = None

    @classmethod
    def from_pretrained(cls, run_dir: str | os.PathLike, featurizer: Any = None, language: Any = None,
                        **options: Any) -> VisaFlowAgent:
        """Load `run_dir` (a finished run folder or a `checkpoints/STEP` folder)."""
        return cls(run_dir, featurizer, language=language, **options)

    def reset(self) -> None:
        """Forget the history; the next step re-grounds whatever its instruction is."""
        self._z.clear()
        self._state.clear()
        self._gripper.clear()
        self._flow.clear()
        self._chunks.clear()
        self._instruction = None

    def _padded(self, history: deque[np.ndarray]) -> torch.Tensor:
        """The last `history` items (each (...)), left-padded with zeros to the model's history -> (1, h, ...)."""
        h = self.model.config.history
        out = np.zeros((h, *history[0].shape), np.float32)
        out[h - len(history):] = np.stack(history)
        return torch.from_numpy(out)[None].to(self.device)

    def goal_input(self, instruction: str) -> torch.Tensor | None:
        """The goal z (1, z_tokens, z_dim) of a goal-conditioned model (None here; the `gr-mg` agent overrides it)."""
        return None

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """obs with rgb_static uint8 (H, W, 3) and robot_obs (15,) -> CALVIN relative action float32 (7,)."""
        cfg = self.model.config
        for key in ("rgb_static", "robot_obs") + (("rgb_gripper",) if cfg.gripper_stream else ()):
            if key not in obs:
                raise KeyError(f"VisaFlowAgent.step needs obs[{key!r}]; got keys {sorted(obs)}")
        frame, robot_obs = np.asarray(obs["rgb_static"]), np.asarray(obs["robot_obs"], np.float64)
        self._z.append(self._observe(frame, obs, instruction))
        self._state.append(state_features(robot_obs))
        if cfg.gripper_stream:
            self._gripper.append(np.asarray(self.featurizer.encode_gripper(np.asarray(obs["rgb_gripper"])), np.float32))
        if cfg.flow_tokens:
            f = self.featurizer
            self._flow.append(flow_geometry(f.last_points[None], f.last_visible[None], f.info["points_per_entity"],
                                            frame.shape[:2], cfg.flow_slots, cfg.flow_correlation,
                                            cfg.flow_axis)[0])
        n, h = len(self._z), cfg.history
        valid = torch.arange(h, device=self.device) >= h - n
        with torch.no_grad():
            out = self.model(self._padded(self._z), self._lang, state=self._padded(self._state), valid=valid[None],
                             z_gripper=self._padded(self._gripper) if cfg.gripper_stream else None,
                             flow=self._padded(self._flow) if cfg.flow_tokens else None,
                             goal=self.goal_input(instruction))
        arm = out["arm"][0, -1].float().cpu().numpy()  # (chunk, 6), EE frame
        logit = out["gripper_logit"][0, -1].float().cpu().numpy()  # (chunk,)
        if self.temporal_ensemble is None:
            return ee_to_world_action(robot_obs, arm[0], bool(logit[0] > 0))
        return self._ensembled(robot_obs, arm, logit)

    def _ensembled(self, robot_obs: np.ndarray, arm: np.ndarray, logit: np.ndarray) -> np.ndarray:
        """ACT's temporal ensemble: this step's chunk (arm (chunk, 6), logit (chunk,)) joins the last ones and the
        entries that each predicted for this step are averaged -> CALVIN rel action (7,). A chunk's entry j is in
        the end-effector frame of the step it is for (as the training targets are), so the mean is converted with
        this step's robot_obs."""
        self._chunks.append((arm, 1.0 / (1.0 + np.exp(-logit))))
        n = len(self._chunks)  # the k-th oldest chunk was predicted n-1-k steps ago: its entry n-1-k is for now
        arms = np.stack([c[0][n - 1 - k] for k, c in enumerate(self._chunks)])
        opens = np.array([c[1][n - 1 - k] for k, c in enumerate(self._chunks)])
        w = np.exp(-self.temporal_ensemble * np.arange(n))
        w /= w.sum()
        return ee_to_world_action(robot_obs, w @ arms, bool(w @ opens > 0.5))
