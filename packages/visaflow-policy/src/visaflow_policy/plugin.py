"""Built-in visaflow-policy plugins: language encoders `minilm`, `clip` and the policy `visaflow`.

Heavy libraries (torch, transformers) are imported inside the factories only.
"""

from __future__ import annotations

from typing import Any

from visaflow_core import hookimpl


def _minilm(**options: Any):
    from visaflow_policy.language import MiniLMEncoder

    return MiniLMEncoder(**options)


def _clip(**options: Any):
    from visaflow_policy.language import CLIPTextEncoder

    return CLIPTextEncoder(**options)


def _visaflow(run_dir: str, featurizer: Any = None, **options: Any):
    from visaflow_policy.agent import VisaFlowAgent

    return VisaFlowAgent.from_pretrained(run_dir, featurizer=featurizer, **options)


@hookimpl
def register_language_encoders(register) -> None:
    register("minilm", _minilm)
    register("clip", _clip)


@hookimpl
def register_policies(register) -> None:
    register("visaflow", _visaflow)
