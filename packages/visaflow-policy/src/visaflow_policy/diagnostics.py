"""Predicted vs expert actions over whole clips: what the agent would execute at each step of a demo.

`predict_clip_actions` runs the model on every window of a clip exactly as the agent does (history
left-padded, CVAE prior, first action of the chunk at the last step) and returns it beside the expert's
action, both in the end-effector frame the model is trained in (arm 6 scaled as in geometry.py, gripper
as P(open) and the expert's 0/1 target). `r2_per_dim` scores them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from visaflow_policy.datasets import WindowDataset, clip_task
from visaflow_policy.modeling import VisaFlowModel

ACTION_DIMS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


@torch.no_grad()
def predict_clip_actions(model: VisaFlowModel, dataset: WindowDataset, clip: int, batch_size: int = 64,
                         device: str | torch.device = "cpu") -> dict[str, Any]:
    """Clip `clip` of a stage-2 `dataset` -> {"clip_id", "task", "instruction", "predicted" (T, 7), "expert" (T, 7)}.

    predicted[:, 6] is the sigmoid of the gripper logit (P(open)); expert[:, 6] its target (1 = open).
    """
    if dataset.stage != "finetune":
        raise ValueError("predict_clip_actions needs a stage-2 (finetune) dataset: videos have no actions")
    was_training = model.training
    model.eval()
    windows = [i for i, (c, _) in enumerate(dataset.index) if c == clip]
    predicted, expert = [], []
    for start in range(0, len(windows), batch_size):
        items = [dataset[i] for i in windows[start:start + batch_size]]
        batch = {k: v.to(device) for k, v in torch.utils.data.default_collate(items).items()}
        out = model(batch["z"], batch["lang"], state=batch["state"], valid=batch["valid"],
                    z_gripper=batch.get("z_gripper"), flow=batch.get("flow"), goal=batch.get("goal"))
        predicted.append(torch.cat([out["arm"][:, -1, 0], torch.sigmoid(out["gripper_logit"][:, -1, :1])], -1).cpu())
        target = batch["actions"][:, -1, 0].cpu().clone()
        target[:, 6] = (target[:, 6] > 0).float()
        expert.append(target)
    model.train(was_training)
    _, cid, info = dataset.clips[clip]
    return {"clip_id": cid, "task": clip_task(info), "instruction": info["instruction"],
            "predicted": torch.cat(predicted).numpy(), "expert": torch.cat(expert).numpy()}


def r2_per_dim(predicted: np.ndarray, expert: np.ndarray) -> dict[str, float]:
    """R^2 of predicted against expert (T, 7) per action dimension (nan where the expert is constant)."""
    out = {}
    for j, name in enumerate(ACTION_DIMS):
        var = float(np.var(expert[:, j]))
        out[name] = float("nan") if var < 1e-12 else 1.0 - float(np.mean((predicted[:, j] - expert[:, j]) ** 2)) / var
    return out
