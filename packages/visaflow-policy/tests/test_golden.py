"""Backward compatibility (as LeRobot's test_backward_compatibility): a small VisaFlowPolicy saved once with
`save_pretrained` (tests/golden/tiny-policy: config.json + model.safetensors, 120 KB) must keep loading with
`from_pretrained` and give the outputs recorded beside it (inputs.safetensors -> outputs.safetensors), to 1e-5.

A change that alters the network's function on purpose regenerates them, and says so in its commit:
    VISAFLOW_REGENERATE_GOLDEN=1 uv run pytest packages/visaflow-policy/tests/test_golden.py
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from visaflow_policy import VisaFlowConfig, VisaFlowPolicy

GOLDEN = Path(__file__).parent / "golden" / "tiny-policy"
CONFIG = {"z_tokens": 5, "z_dim": 8, "lang_dim": 8, "hidden": 32, "heads": 2, "layers": 1, "cvae_dim": 16,
          "cvae_heads": 2, "resampler_dim_head": 16, "state_mean": [0.1 * i for i in range(9)],
          "state_std": [1.0 + 0.1 * i for i in range(9)]}
OUTPUTS = ("obs", "arm", "gripper_logit", "progress")


def _inputs(cfg: VisaFlowConfig) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    valid = torch.ones(2, cfg.history, dtype=torch.bool)
    valid[1, :2] = False  # a left-padded history
    return {"z": torch.randn(2, cfg.history, cfg.z_tokens, cfg.z_dim, generator=g),
            "lang": torch.randn(2, cfg.lang_dim, generator=g),
            "state": torch.randn(2, cfg.history, cfg.state_dim, generator=g), "valid": valid}


def _regenerate() -> None:
    torch.manual_seed(0)
    model = VisaFlowPolicy(VisaFlowConfig.preset("tiny", **CONFIG)).eval()
    model.save_pretrained(GOLDEN)
    inputs = _inputs(model.config)
    with torch.no_grad():
        out = model(**inputs)
    save_file({k: v.contiguous() for k, v in inputs.items()}, str(GOLDEN / "inputs.safetensors"))
    save_file({k: out[k].contiguous() for k in OUTPUTS}, str(GOLDEN / "outputs.safetensors"))


def test_the_saved_tiny_policy_loads_and_gives_its_recorded_outputs():
    if os.environ.get("VISAFLOW_REGENERATE_GOLDEN"):
        _regenerate()
    model = VisaFlowPolicy.from_pretrained(GOLDEN).eval()
    assert model.config == VisaFlowConfig.preset("tiny", **CONFIG)
    inputs = load_file(str(GOLDEN / "inputs.safetensors"))
    expected = load_file(str(GOLDEN / "outputs.safetensors"))
    with torch.no_grad():
        out = model(**inputs)
    for key in OUTPUTS:
        assert torch.allclose(out[key], expected[key], atol=1e-5), (key, (out[key] - expected[key]).abs().max())
