"""The `visaflow` agent's temporal ensemble (ACT): the action of step t is the weighted mean of what the last
`chunk` predictions said for step t, the same model's outputs read through a forward hook as the reference."""

from __future__ import annotations

import numpy as np
import pytest
from visaflow_policy.geometry import ee_to_world_action
from visaflow_policy.trainer import TrainConfig, finetune

N_TOKENS, Z_DIM = 17, 32  # the synthetic stores of conftest.py
INSTRUCTIONS = ["pull the handle to open the drawer", "lift the red block from the table"]


class SeededFeaturizer:
    """z (N_TOKENS, Z_DIM) drawn from a per-call seed, so that two agents fed the same frames see the same z and
    successive steps differ (the chunks they predict then differ too)."""

    def __init__(self):
        self.n = 0

    def _z(self):
        self.n += 1
        return np.random.default_rng(self.n).normal(0, 1, (N_TOKENS, Z_DIM)).astype(np.float32)

    def reset(self, frame, instruction, **context):
        return self._z()

    def step(self, frame, **context):
        return self._z()


def _obs(t: int):
    robot_obs = np.zeros(15)
    robot_obs[:3], robot_obs[3:6], robot_obs[14] = (0.01 * t, 0.0, 0.5), (np.pi, 0.0, 0.1 * t), 1.0
    return {"rgb_static": np.zeros((32, 32, 3), np.uint8), "robot_obs": robot_obs}


@pytest.fixture
def model_dir(tmp_path, robot_store, tiny_config, tiny_language):
    train = TrainConfig.for_stage("finetune", max_steps=3, batch_size=4, progress_bar=False, eval_windows=8)
    finetune([robot_store], tmp_path / "run", config=tiny_config, train=train, language=tiny_language)
    return tmp_path / "run"


def test_temporal_ensemble_averages_what_the_last_chunks_predicted_for_this_step(model_dir, tiny_language):
    from visaflow_core import registry

    def agent(**options):
        return registry.create("policy", "visaflow", run_dir=str(model_dir), featurizer=SeededFeaturizer(),
                               language=tiny_language, **options)

    plain, m = agent(), 0.5
    ensembled = agent(temporal_ensemble=m)
    k = ensembled.model.config.chunk
    assert k == 3
    outputs = []  # the ensembled agent's own model outputs, step by step: arm (k, 6), gripper logit (k,)
    ensembled.model.register_forward_hook(lambda module, args, out: outputs.append(
        (out["arm"][0, -1].float().numpy(), out["gripper_logit"][0, -1].float().numpy())))
    texts, differs = [INSTRUCTIONS[0]] * 5 + [INSTRUCTIONS[1]] * 2, []
    for t, text in enumerate(texts):
        obs = _obs(t)
        a, b = plain.step(obs, text), ensembled.step(obs, text)
        since = t if t < 5 else t - 5  # steps since the instruction began: the ensemble restarts with it
        n = min(since + 1, k)
        arms = np.stack([outputs[t - j][0][j] for j in range(n - 1, -1, -1)])  # oldest first: entry j of t-j
        opens = np.array([1 / (1 + np.exp(-outputs[t - j][1][j])) for j in range(n - 1, -1, -1)])
        w = np.exp(-m * np.arange(n))
        w /= w.sum()
        want = ee_to_world_action(obs["robot_obs"], w @ arms, bool(w @ opens > 0.5))
        np.testing.assert_allclose(b, want, atol=1e-6)
        assert b.shape == (7,) and b.dtype == np.float32 and b[6] in (-1.0, 1.0)
        if n == 1:  # one prediction so far: the ensemble is the chunk's first action, as without it
            np.testing.assert_allclose(a, b, atol=1e-6)
        else:
            differs.append(not np.allclose(a, b, atol=1e-4))
    assert any(differs)  # with older chunks in the mean it is not the plain agent's action
    assert len(ensembled._chunks) == 2  # two steps of the second instruction


def test_temporal_ensemble_rejects_a_negative_weight(model_dir, tiny_language):
    from visaflow_core import registry

    with pytest.raises(ValueError, match="temporal_ensemble must be a number >= 0"):
        registry.create("policy", "visaflow", run_dir=str(model_dir), featurizer=SeededFeaturizer(),
                        language=tiny_language, temporal_ensemble=-1)
