"""visaflow-policy: the transformer g_psi, stage-1 pretraining (Eq. 3), stage-2 finetuning (Eq. 4), the agent.

Public API (imported lazily so that loading the plugin stays fast):
`pretrain`, `finetune`, `TrainConfig`, `VisaFlowConfig`, `VisaFlowModel`, `VisaFlowAgent`, `LossWeights`.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "pretrain": "visaflow_policy.trainer",
    "finetune": "visaflow_policy.trainer",
    "run_training": "visaflow_policy.trainer",
    "TrainConfig": "visaflow_policy.trainer",
    "NonFiniteLossError": "visaflow_policy.trainer",
    "CheckpointMismatchError": "visaflow_policy.checkpoint",
    "VisaFlowConfig": "visaflow_policy.configuration",
    "VisaFlowModel": "visaflow_policy.modeling",
    "VisaFlowPolicy": "visaflow_policy.modeling",  # deprecated name of VisaFlowModel, warns
    "VisaFlowAgent": "visaflow_policy.agent",
    "LossWeights": "visaflow_policy.losses",
}

__all__ = [name for name in _EXPORTS if name != "VisaFlowPolicy"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'visaflow_policy' has no attribute {name!r}")
