"""ExpertPolicy in the real simulator: one task per primitive, a chained sequence, action noise."""

from __future__ import annotations

import numpy as np
import pytest
from visaflow_core import registry
from visaflow_core.datasets.calvin_tasks import TRAIN_INSTRUCTIONS, VALIDATION_INSTRUCTION
from visaflow_envs.playtable import PlaytableEnv
from visaflow_envs.playtable.check import expert_check, initial_scene_obs, run_task
from visaflow_envs.playtable.expert import ExpertPolicy
from visaflow_envs.playtable.tasks import TASK_NAMES, get_task_info_for_set


@pytest.fixture(scope="module")
def env():
    e = PlaytableEnv(scene="D", render=False)
    yield e
    e.close()


def test_expert_is_a_registered_policy(env):
    policy = registry.create("policy", "expert", env=env)
    obs, _ = env.reset(seed=0)
    a = policy.step(obs, VALIDATION_INSTRUCTION["open_drawer"])
    assert a.shape == (7,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
    with pytest.raises(ValueError, match="unknown CALVIN instruction"):
        policy.step(obs, "juggle the blocks")


@pytest.mark.parametrize("task", ["rotate_pink_block_left", "push_red_block_right", "move_slider_left",
                                  "close_drawer", "lift_blue_block_slider", "place_in_drawer", "unstack_block",
                                  "turn_off_lightbulb", "turn_on_led"])
def test_expert_solves_each_primitive(env, task):
    expert = ExpertPolicy(env=env)
    scene_obs = initial_scene_obs(task, "D", np.random.default_rng(TASK_NAMES.index(task)))
    assert run_task(env, expert, task, scene_obs, seed=1)


@pytest.mark.parametrize("chain", [
    ("open_drawer", "lift_red_block_table", "place_in_drawer", "turn_on_lightbulb", "move_slider_left"),
    ("lift_pink_block_table", "stack_block", "unstack_block", "rotate_blue_block_right", "turn_on_led"),
])
def test_expert_chains_tasks_from_where_the_last_ended(env, chain):
    """Five subtasks in a row, each from the previous end state, with CALVIN's 360-step budget each."""
    state = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
             "blue_block": "table", "pink_block": "table", "grasped": 0}
    from visaflow_envs.playtable.state import scene_obs_for_symbolic_state

    obs, _ = env.reset(scene_obs=scene_obs_for_symbolic_state(state, "D", np.random.default_rng(5)))
    expert = ExpertPolicy(env=env, noise=0.05, seed=3)
    for task in chain:
        start, solved = env.get_info(), False
        expert.reset()
        instruction = TRAIN_INSTRUCTIONS[task][0]
        for _ in range(360):
            obs, *_ = env.step(expert.step(obs, instruction))
            if get_task_info_for_set(start, env.get_info(), {task}):
                solved = True
                break
        assert solved, f"{task} failed in the chain {chain}"


def test_expert_check_reports_rates():
    rates = expert_check(scene="A", episodes=1, tasks=["turn_on_led", "push_blue_block_left"])
    assert rates == {"turn_on_led": 1.0, "push_blue_block_left": 1.0}
    with pytest.raises(ValueError, match="unknown playtable tasks"):
        expert_check(scene="A", episodes=1, tasks=["fly"])
