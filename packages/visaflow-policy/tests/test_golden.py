"""Backward compatibility (as LeRobot's test_backward_compatibility): a small VisaFlowModel saved once with
`save_pretrained` (tests/golden/tiny-policy: config.json + model.safetensors, 120 KB) must keep loading with
`from_pretrained` and give the outputs recorded beside it (inputs.safetensors -> outputs.safetensors), and the
stage-2 training loss recorded beside it (every term of `finetune_loss`, GR-MG weights, of one training-mode
forward seeded with 0, on those inputs against the fixed targets.safetensors -> loss.safetensors), to 1e-5.

A change that alters the network's function or the loss on purpose regenerates them, and says so in its commit:
    VISAFLOW_REGENERATE_GOLDEN=1 uv run pytest packages/visaflow-policy/tests/test_golden.py
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from visaflow_policy import LossWeights, VisaFlowConfig, VisaFlowModel
from visaflow_policy.losses import finetune_loss

GOLDEN = Path(__file__).parent / "golden" / "tiny-policy"
CONFIG = {"z_tokens": 5, "z_dim": 8, "lang_dim": 8, "hidden": 32, "heads": 2, "layers": 1, "cvae_dim": 16,
          "cvae_heads": 2, "resampler_dim_head": 16, "state_mean": [0.1 * i for i in range(9)],
          "state_std": [1.0 + 0.1 * i for i in range(9)],
          "obs_residual": False}  # the recorded files are of version 0.1's [OBS] head (test_obs_residual: the new one)
OUTPUTS = ("obs", "arm", "gripper_logit", "progress")


def _inputs(cfg: VisaFlowConfig) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    valid = torch.ones(2, cfg.history, dtype=torch.bool)
    valid[1, :2] = False  # a left-padded history
    return {"z": torch.randn(2, cfg.history, cfg.z_tokens, cfg.z_dim, generator=g),
            "lang": torch.randn(2, cfg.lang_dim, generator=g),
            "state": torch.randn(2, cfg.history, cfg.state_dim, generator=g), "valid": valid}


def _targets(cfg: VisaFlowConfig, valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """Stage-2 targets for `_inputs`, masked like a window ending at its clip's last step (valid (B, h))."""
    g = torch.Generator().manual_seed(2)
    b, h = valid.shape
    arm = torch.rand(b, h, cfg.chunk, cfg.arm_dim, generator=g) * 2 - 1
    gripper = (torch.rand(b, h, cfg.chunk, 1, generator=g) > 0.5).float()
    action_mask = valid[..., None].repeat(1, 1, cfg.chunk)
    action_mask[:, -1, 1:] = False  # the chunk runs past the clip's end
    obs_mask = valid[..., None].repeat(1, 1, cfg.fwd_n)
    obs_mask[:, -1] = False  # no future after the last step
    return {"actions": torch.cat([arm, gripper], -1), "action_mask": action_mask,
            "obs_target": torch.randn(b, h, cfg.fwd_n, cfg.obs_targets, cfg.z_dim, generator=g),
            "obs_mask": obs_mask, "progress": torch.rand(b, h, generator=g)}


def _loss(model: VisaFlowModel, inputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """finetune_loss's terms (0-d) of a training-mode forward (CVAE posterior sampled after seeding with 0)."""
    model.train()
    torch.manual_seed(0)
    with torch.no_grad():
        out = model(**inputs, actions=targets["actions"], action_mask=targets["action_mask"])
    model.eval()
    return finetune_loss(out, {**inputs, **targets}, LossWeights())


def _regenerate() -> None:
    torch.manual_seed(0)
    model = VisaFlowModel(VisaFlowConfig.preset("tiny", **CONFIG)).eval()
    model.save_pretrained(GOLDEN)
    inputs = _inputs(model.config)
    with torch.no_grad():
        out = model(**inputs)
    save_file({k: v.contiguous() for k, v in inputs.items()}, str(GOLDEN / "inputs.safetensors"))
    save_file({k: out[k].contiguous() for k in OUTPUTS}, str(GOLDEN / "outputs.safetensors"))
    targets = _targets(model.config, inputs["valid"])
    save_file({k: v.contiguous() for k, v in targets.items()}, str(GOLDEN / "targets.safetensors"))
    save_file(_loss(model, inputs, targets), str(GOLDEN / "loss.safetensors"))


def test_the_saved_tiny_policy_loads_and_gives_its_recorded_outputs_and_loss():
    if os.environ.get("VISAFLOW_REGENERATE_GOLDEN"):
        _regenerate()
    model = VisaFlowModel.from_pretrained(GOLDEN).eval()
    assert model.config == VisaFlowConfig.preset("tiny", **CONFIG)
    inputs = load_file(str(GOLDEN / "inputs.safetensors"))
    expected = load_file(str(GOLDEN / "outputs.safetensors"))
    with torch.no_grad():
        out = model(**inputs)
    for key in OUTPUTS:
        assert torch.allclose(out[key], expected[key], atol=1e-5), (key, (out[key] - expected[key]).abs().max())
    loss = _loss(model, inputs, load_file(str(GOLDEN / "targets.safetensors")))
    expected_loss = load_file(str(GOLDEN / "loss.safetensors"))
    assert loss.keys() == expected_loss.keys()
    for key, value in loss.items():
        assert torch.allclose(value, expected_loss[key], atol=1e-5), (key, value, expected_loss[key])
