"""The baselines' plugin module (entry point `policy-baselines` of the `visaflow` group): policies `gr-mg`, `diffusion`.

Heavy libraries (torch, diffusers) are imported inside the factories only.
"""

from __future__ import annotations

from typing import Any

from visaflow_core import hookimpl


def _grmg(run_dir: str, featurizer: Any = None, **options: Any):
    from visaflow_policy.baselines.grmg import GoalConditionedAgent

    return GoalConditionedAgent.from_pretrained(run_dir, featurizer=featurizer, **options)


def _diffusion(run_dir: str, featurizer: Any = None, **options: Any):
    from visaflow_policy.baselines.diffusion import DiffusionAgent

    return DiffusionAgent.from_pretrained(run_dir, featurizer=featurizer, **options)


@hookimpl
def register_policies(register) -> None:
    register("gr-mg", _grmg)
    register("diffusion", _diffusion)
