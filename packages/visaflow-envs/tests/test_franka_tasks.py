"""Franka tasks: success checks (positive and negative), instructions, experts, check and evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_core import Policy
from visaflow_envs.franka import INSTRUCTIONS, SEQUENCE_NAME, TASKS, FrankaEnv, task_success
from visaflow_envs.franka.check import expert_check, run_sequence, run_subtask
from visaflow_envs.franka.evaluate import evaluate_franka
from visaflow_envs.franka.expert import FrankaExpert
from visaflow_envs.franka.tasks import (
    TARGET_XY,
    container_in_target,
    eggplant_in_container,
    initial_scenes,
    make_scene_obs,
    task_of_instruction,
)


@pytest.fixture(scope="module")
def env():
    e = FrankaEnv(render=False)
    yield e
    e.close()


def _info(env, container, eggplant_xyz=None, eggplant=(0.31, 0.0, 0.3)):
    """Reset to a layout (eggplant_xyz places the eggplant in 3-D, e.g. inside the tray) -> info after settling."""
    scene = make_scene_obs(container, eggplant)
    if eggplant_xyz is not None:
        scene[6:9] = eggplant_xyz
    return env.reset(scene_obs=scene)[1]


def test_move_container_success_check(env):
    away = _info(env, (0.54, -0.12, 0.1))
    there = _info(env, (TARGET_XY[0] + 0.02, TARGET_XY[1] - 0.02, 0.3))
    near_miss = _info(env, (TARGET_XY[0], TARGET_XY[1] - 0.07, 0.0))
    assert not container_in_target(away) and container_in_target(there) and not container_in_target(near_miss)
    assert task_success("move_container", away, there)
    assert not task_success("move_container", there, there)  # already there at the start
    assert not task_success("move_container", away, near_miss)
    flipped = dict(there, container_euler=np.array([np.pi, 0.0, 0.0]))
    assert not container_in_target(flipped)


def test_pick_eggplant_success_check(env):
    container = (TARGET_XY[0], TARGET_XY[1], 0.2)
    outside = _info(env, container)
    inside = _info(env, container, eggplant_xyz=(TARGET_XY[0] + 0.02, TARGET_XY[1], 0.05))
    assert not eggplant_in_container(outside) and eggplant_in_container(inside)
    assert inside["eggplant_pos"][2] < 0.05  # it fell onto the tray's floor
    assert task_success("pick_eggplant", outside, inside) and not task_success(
        "pick_eggplant", inside, inside
    )
    held = dict(inside, eggplant_grasped=True)
    hovering = dict(inside, eggplant_pos=inside["eggplant_pos"] + np.array([0, 0, 0.1]))
    beside = dict(inside, eggplant_pos=inside["eggplant_pos"] + np.array([0, 0.12, 0]))
    assert not any(eggplant_in_container(i) for i in (held, hovering, beside))
    # the sequence needs both
    away = _info(env, (0.54, -0.12, 0.0))
    assert task_success(SEQUENCE_NAME, away, inside)
    assert not task_success(SEQUENCE_NAME, away, dict(inside, container_pos=away["container_pos"]))


def test_instructions_and_unknown_tasks():
    for task in TASKS:
        assert task_of_instruction(INSTRUCTIONS[task]) == task
        assert task_of_instruction(f"  {INSTRUCTIONS[task].capitalize()}. ") == task
    with pytest.raises(ValueError, match="no franka task"):
        task_of_instruction("open the drawer")
    with pytest.raises(ValueError, match="unknown franka task"):
        task_success("stack_blocks", {}, {})


def test_fixed_initial_positions_are_distinct_and_valid(env):
    for task in (*TASKS, SEQUENCE_NAME):
        scenes = initial_scenes(task)
        assert len(scenes) == 12 and len({tuple(np.round(s, 4)) for s in scenes}) == 12
        for scene in scenes[:3]:
            info = env.reset(scene_obs=scene)[1]
            assert not container_in_target(info) or task == "pick_eggplant"
            assert not eggplant_in_container(info)
    assert all(container_in_target(env.reset(scene_obs=s)[1]) for s in initial_scenes("pick_eggplant")[:3])


def test_expert_solves_the_sequence(env):
    expert = FrankaExpert()
    assert isinstance(expert, Policy)
    env.reset(scene_obs=initial_scenes(SEQUENCE_NAME)[4], task=SEQUENCE_NAME)
    start = env.get_info()
    assert run_sequence(env, expert) == [True, True]
    assert task_success(SEQUENCE_NAME, start, env.get_info())


def test_idle_policy_fails_and_noisy_expert_still_picks(env):
    class Idle:
        def reset(self):
            pass

        def step(self, obs, instruction):
            return np.zeros(7, dtype=np.float32)

    env.reset(scene_obs=initial_scenes("pick_eggplant")[0])
    assert run_subtask(env, Idle(), "pick_eggplant", horizon=30) == (False, 30)
    env.reset(scene_obs=initial_scenes("pick_eggplant")[0])
    ok, steps = run_subtask(env, FrankaExpert(noise=0.1, seed=1), "pick_eggplant")
    assert ok and steps < 360


def test_expert_check_report():
    rates = expert_check(scene="D", episodes=1, seed=7, progress=False)
    assert rates == {"move_container": 1.0, "pick_eggplant": 1.0, SEQUENCE_NAME: 1.0}
    with pytest.raises(ValueError, match="single scene"):
        expert_check(scene="A", episodes=1, progress=False)


def test_evaluation_writes_json_and_chart(tmp_path):
    class Still:
        """Holds the arm where it is: fails every task."""

        def reset(self):
            pass

        def step(self, obs, instruction):
            return np.array([0, 0, 0, 0, 0, 0, 1.0], dtype=np.float32)

    settings = []
    results = evaluate_franka(
        lambda s: settings.append(s) or Still(), tmp_path, horizon=3, progress=False, render=False
    )
    assert settings == [*TASKS, SEQUENCE_NAME]
    assert results["move_container"]["success"] == [False] * 12 and results["pick_eggplant"]["rate"] == 0.0
    seq = results[SEQUENCE_NAME]
    assert (
        seq["sequence"]["rate"] == 0.0
        and seq["product"] == 0.0
        and len(seq["subtasks"]["pick_eggplant"]["success"]) == 12
    )
    assert json.loads((tmp_path / "franka_results.json").read_text()) == results
    assert (tmp_path / "franka_results.png").read_bytes()[:4] == b"\x89PNG"


def test_the_expert_plugin_asks_the_env_for_its_expert(env):
    from visaflow_core import registry
    from visaflow_envs.playtable.expert import ExpertPolicy

    assert isinstance(registry.create("policy", "expert", env=env), FrankaExpert)
    assert isinstance(registry.create("policy", "expert"), ExpertPolicy)  # no env: the playtable's


def test_evaluation_of_one_setting_writes_its_rollout_video(tmp_path):
    from visaflow_core.video import read_video

    class Still:
        def reset(self):
            pass

        def step(self, obs, instruction):
            return np.array([0, 0, 0, 0, 0, 0, 1.0], dtype=np.float32)

    results = evaluate_franka(lambda s: Still(), tmp_path, horizon=4, progress=False, settings=[SEQUENCE_NAME],
                              videos=True)
    assert "move_container" not in results and results[SEQUENCE_NAME]["sequence"]["rate"] == 0.0
    frames = read_video(results["videos"][SEQUENCE_NAME])
    assert frames.shape[0] == 8 and frames.shape[-1] == 3  # both subtasks of the first trial, 4 steps each
    assert (tmp_path / "franka_results.png").is_file()
