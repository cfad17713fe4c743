"""The baseline policy plugins `gr-mg` and `diffusion` on tiny configs: training, save/load, one closed-loop step."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from visaflow_policy.trainer import TrainConfig, finetune

# the synthetic stores of conftest.py
N_TOKENS, Z_DIM = 17, 32
INSTRUCTIONS = ["pull the handle to open the drawer", "lift the red block from the table"]


class FakeFeaturizer:
    """A featurizer returning a fixed z (N_TOKENS, Z_DIM) per frame; counts its calls."""

    def __init__(self):
        self.calls = []

    def reset(self, frame, instruction, **context):
        self.calls.append("reset")
        return np.full((N_TOKENS, Z_DIM), 0.1, np.float32)

    def step(self, frame, **context):
        self.calls.append("step")
        return np.full((N_TOKENS, Z_DIM), 0.2, np.float32)


def _obs():
    robot_obs = np.zeros(15)
    robot_obs[:3], robot_obs[3:6], robot_obs[14] = (0.0, 0.0, 0.5), (np.pi, 0.0, 0.0), 1.0
    return {"rgb_static": np.zeros((32, 32, 3), np.uint8), "robot_obs": robot_obs}


def test_both_baselines_are_registered_policies():
    from visaflow_core import registry

    assert {"gr-mg", "diffusion", "visaflow"} <= set(registry.names("policy"))


def test_goal_token_model_needs_the_goal_and_uses_it(tiny_config):
    from visaflow_policy import VisaFlowModel

    torch.manual_seed(0)
    model = VisaFlowModel(tiny_config.replace(z_dim=Z_DIM, lang_dim=32, goal_token=True)).eval()
    z, lang = torch.randn(1, 4, N_TOKENS, Z_DIM), torch.randn(1, 32)
    with pytest.raises(ValueError, match="goal"):
        model(z, lang)
    a = model(z, lang, goal=torch.zeros(1, N_TOKENS, Z_DIM))["arm"]
    b = model(z, lang, goal=torch.randn(1, N_TOKENS, Z_DIM))["arm"]
    assert not torch.allclose(a, b)


def test_grmg_trains_with_the_same_trainer_round_trips_and_steps(tmp_path, robot_store, tiny_config, tiny_language):
    from visaflow_core import registry
    from visaflow_policy import VisaFlowModel
    from visaflow_policy.baselines.grmg import load_goal_bank, write_goal_bank
    from visaflow_policy.datasets import open_stores

    out = tmp_path / "grmg"
    train = TrainConfig.for_stage("finetune", max_steps=3, batch_size=4, progress_bar=False, eval_windows=8)
    finetune([robot_store], out, config=tiny_config.replace(goal_token=True), train=train, language=tiny_language)
    bank = load_goal_bank(write_goal_bank(out, open_stores([robot_store])).parent)
    assert sorted(bank) == sorted(INSTRUCTIONS) and bank[INSTRUCTIONS[0]].shape == (N_TOKENS, Z_DIM)
    loaded = VisaFlowModel.from_pretrained(out)
    assert loaded.config.goal_token and hasattr(loaded, "goal_proj")
    featurizer = FakeFeaturizer()
    agent = registry.create("policy", "gr-mg", run_dir=str(out), featurizer=featurizer, language=tiny_language)
    for _ in range(2):
        action = agent.step(_obs(), INSTRUCTIONS[0])
    assert action.shape == (7,) and np.isfinite(action).all() and featurizer.calls == ["reset", "step"]
    assert agent.goal_input("an unseen instruction").shape == (1, N_TOKENS, Z_DIM)


def test_diffusion_policy_trains_round_trips_and_samples_with_ddim(tmp_path, robot_store, tiny_language):
    from diffusers import DDIMScheduler
    from visaflow_core import registry
    from visaflow_policy.baselines.diffusion import DiffusionConfig, DiffusionPolicy, train_diffusion

    out = tmp_path / "dp"
    config = DiffusionConfig(pred_horizon=8, action_horizon=4, cond_dim=32, down_dims=[16, 32], step_embed_dim=16,
                             inference_steps=3)
    train = TrainConfig.for_stage("finetune", max_steps=4, batch_size=4, log_every=2)
    info = train_diffusion([robot_store], out, config=config, train=train, language=tiny_language)
    assert info["steps"] == 4 and np.isfinite(info["loss_end"])
    model = DiffusionPolicy.from_pretrained(out)
    assert model.config.z_dim == Z_DIM and model.config.obs_horizon == 2 and model.config.state_mean is not None
    again = DiffusionPolicy.from_pretrained(out)
    for (name, a), b in zip(model.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), name
    featurizer = FakeFeaturizer()
    agent = registry.create("policy", "diffusion", run_dir=str(out), featurizer=featurizer, language=tiny_language)
    assert isinstance(agent.scheduler, DDIMScheduler)
    actions = [agent.step(_obs(), INSTRUCTIONS[1]) for _ in range(5)]
    assert all(a.shape == (7,) and np.isfinite(a).all() for a in actions)
    assert len(agent._queue) == 3  # a chunk of action_horizon 4 sampled twice, 5 steps executed
    agent.reset()
    assert not agent._queue and agent._instruction is None


def test_diffusion_policy_killed_and_resumed_ends_with_the_weights_of_an_uninterrupted_run(tmp_path, robot_store,
                                                                                          tiny_language):
    from safetensors.torch import load_file
    from visaflow_policy.baselines.diffusion import DiffusionConfig, train_diffusion

    config = DiffusionConfig(pred_horizon=8, action_horizon=4, cond_dim=32, down_dims=[16, 32], step_embed_dim=16)
    kw = {"max_steps": 8, "batch_size": 4, "log_every": 2, "checkpoint_every": 100}
    full = train_diffusion([robot_store], tmp_path / "full", config=config, language=tiny_language,
                           train=TrainConfig.for_stage("finetune", **kw))
    stopped = train_diffusion([robot_store], tmp_path / "resumed", config=config, language=tiny_language,
                              train=TrainConfig.for_stage("finetune", stop_after=3, **kw))
    assert stopped["stopped_at"] == 3 and not (tmp_path / "resumed" / "model.safetensors").exists()
    resumed = train_diffusion([robot_store], tmp_path / "resumed", config=config, language=tiny_language,
                              train=TrainConfig.for_stage("finetune", **kw))
    assert resumed["resumed_from"].endswith("0000003") and resumed["steps"] == 8
    assert resumed["loss_start"] == full["loss_start"]
    a, b = (load_file(str(tmp_path / run / "model.safetensors")) for run in ("full", "resumed"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    steps = [line.split(",")[0] for line in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [line.split(",")[0] for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
