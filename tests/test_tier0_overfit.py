"""Tier 0 (overfit first): two expert demos of open_drawer -> `visaflow finetune` with every default component
(embedded MAE, `sim` grounding, `lk` tracking, MiniLM) -> the trained agent must open the drawer in closed loop
from the demos' own initial states, with fresh action-noise seeds; and must NOT once the action conversion of
the agent is broken on purpose (the check that this test can fail).

This is the test that would have caught a policy that learned nothing: the demo's table alone could not.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

TASK = "open_drawer"
EPISODES = 5


def _cli(*args: str) -> str:
    from visaflow_cli.main import cli

    result = CliRunner().invoke(cli, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def overfit(tmp_path_factory):
    """Record 2 demos, fine-tune on them; -> (model folder, the demos' initial states)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("tier0")
    data, run = root / "demos", root / "run"
    _cli("data", "generate", "--env", "playtable", "--scenes", "D", "--tasks", TASK, "--per-task", "2",
         "--val-scenes", "", "--seed", "3", "--language", "none", "--out", str(data))
    out = _cli("finetune", "--robot", str(data), "--out", str(run), "--set", "threads=1",
               "--set", "finetune.epochs=300", "--set", "finetune.batch_size=16")
    model = Path(out.strip().splitlines()[-1].split("stage-2 model: ")[-1])
    episodes = json.loads((data / "training" / "recording.json").read_text())["episodes"]
    starts = []
    for e in episodes:
        with np.load(data / "training" / f"episode_{e['start']:07d}.npz") as frame:
            starts.append({"scene_obs": frame["scene_obs"], "robot_obs": frame["robot_obs"]})
    return model, starts


def _evaluate(model: Path, starts, episodes: int, ep_len: int = 360, seed: int = 11) -> dict:
    from visaflow_cli.commands.eval import visaflow_policy_factory
    from visaflow_core import registry
    from visaflow_envs.calvin.single import evaluate_single

    factory = visaflow_policy_factory("playtable", {"run_dir": str(model)}, "full")
    return evaluate_single(lambda render=True: registry.create("env", "playtable", scene="D", render=render), factory,
                           [TASK], episodes=episodes, seed=seed, ep_len=ep_len, action_noise=0.05,
                           initial_states=starts, progress=False)


def test_overfit_two_demos_then_succeed_in_closed_loop(overfit):
    model, starts = overfit
    run = json.loads((model / "run.json").read_text())
    end = run["eval_end"]
    # it learned the demos: far below always predicting the task's mean action
    assert end["arm"] < 0.5 * end["baseline_arm_task_mean"], end
    result = _evaluate(model, starts, EPISODES)
    assert result["per_task"][TASK]["successes"] >= 4, result["per_task"]


def test_broken_action_conversion_fails(overfit, monkeypatch):
    """The same policy with the EE -> world conversion's rotation dropped (a plausible frame bug) fails."""
    from visaflow_policy import agent
    from visaflow_policy.geometry import ee_to_world_action

    def broken(robot_obs, arm_ee, gripper_open):
        return ee_to_world_action(np.concatenate([robot_obs[:3], [0.0, 0.0, 0.0], robot_obs[6:]]), arm_ee, gripper_open)

    monkeypatch.setattr(agent, "ee_to_world_action", broken)
    model, starts = overfit
    result = _evaluate(model, starts, 2, ep_len=150)
    assert result["per_task"][TASK]["successes"] == 0, result["per_task"]
