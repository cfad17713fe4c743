"""`gr-mg`: GR-MG-style goal conditioning on the no-flow arm (raw frames through the same frozen encoder).

Training: `VisaFlowConfig(goal_token=True)`, trained by the same trainer on the same windows; each window's goal
is z of its demo's last frame (`datasets.WindowDataset`), GR-MG's goal image at training time. Evaluation: GR-MG
generates the goal image with an instruction-conditioned image-editing diffusion model, which is not trained here;
what stands in for it is the mean final-frame z of the training demos of the same instruction (`goals.safetensors`
beside the model, written by `write_goal_bank`), i.e. the average goal image of the task, the best goal a
policy can know without seeing the outcome of the rollout it is in.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visaflow_policy.agent import VisaFlowAgent

GOALS_NAME = "goals.safetensors"


def write_goal_bank(model_dir: str | os.PathLike, stores, per_task: int | None = None) -> Path:
    """MODEL_DIR/goals.safetensors: {instruction: mean z (z_tokens, z_dim) of the last frame of its clips}."""
    from safetensors.torch import save_file

    from visaflow_policy.datasets import collect_clips

    sums: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for store, cid, info in collect_clips(stores, "finetune", per_task=per_task):
        z = np.asarray(store.load(cid, keys=["z"])["z"][-1], np.float64)
        sums[info["instruction"]] = sums.get(info["instruction"], 0.0) + z
        counts[info["instruction"]] = counts.get(info["instruction"], 0) + 1
    names = sorted(sums)
    tensors = {f"goal_{i}": torch.from_numpy((sums[n] / counts[n]).astype(np.float32)) for i, n in enumerate(names)}
    path = Path(model_dir) / GOALS_NAME
    save_file(tensors, str(path), metadata={"instructions": json.dumps(names), "clips": json.dumps(counts)})
    return path


def load_goal_bank(model_dir: str | os.PathLike) -> dict[str, torch.Tensor]:
    """{instruction: goal z (z_tokens, z_dim)} from MODEL_DIR/goals.safetensors."""
    from safetensors import safe_open

    path = Path(model_dir) / GOALS_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: a gr-mg model folder holds its goal bank "
                                "(visaflow_policy.baselines.grmg.write_goal_bank)")
    with safe_open(str(path), "pt") as f:
        names = json.loads(f.metadata()["instructions"])
        return {n: f.get_tensor(f"goal_{i}") for i, n in enumerate(names)}


class GoalConditionedAgent(VisaFlowAgent):
    """The `visaflow` closed-loop agent over a goal_token model; the goal is the bank's entry for the instruction
    (the mean over every instruction when it is not in the bank)."""

    def __init__(self, run_dir: str | os.PathLike, featurizer: Any, **options: Any):
        super().__init__(run_dir, featurizer, **options)
        if not self.model.config.goal_token:
            raise ValueError(f"{run_dir} holds a model without goal_token: train it with goal_token=True for gr-mg")
        self.goals = load_goal_bank(run_dir)
        self._fallback = torch.stack(list(self.goals.values())).mean(0)

    def goal_input(self, instruction: str) -> torch.Tensor:
        return self.goals.get(instruction, self._fallback)[None].to(self.device)
