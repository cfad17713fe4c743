"""FrankaEnv: observation contract, segmentation, relative control and determinism."""

from __future__ import annotations

import numpy as np
import pytest
from visaflow_core import EntitySegmentation
from visaflow_envs.franka import ENTITY_NAMES, FrankaEnv
from visaflow_envs.franka.tasks import initial_scenes


@pytest.fixture(scope="module")
def env():
    e = FrankaEnv()
    yield e
    e.close()


def test_missing_gymnasium_robotics_names_the_extra(monkeypatch):
    import sys

    from visaflow_envs.franka import scene

    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)  # find_spec: not installed
    with pytest.raises(ImportError, match=r"pip install 'visaflow-envs\[franka\]'"):
        scene.franka_assets_dir()


def test_observation_shapes_and_dtypes(env):
    obs, info = env.reset(seed=0, task="move_container")
    assert obs["rgb_static"].shape == (200, 200, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (84, 84, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["seg_static"].shape == (200, 200) and obs["seg_static"].dtype == np.int16
    assert obs["robot_obs"].shape == (15,) and obs["scene_obs"].shape == (24,)
    assert np.all(obs["scene_obs"][14:] == 0)
    # pointing down from home, fingers open, last action "open"
    assert (
        abs(abs(obs["robot_obs"][3]) - np.pi) < 0.05
        and obs["robot_obs"][6] > 0.07
        and obs["robot_obs"][14] == 1.0
    )
    assert obs["rgb_static"].std() > 10 and obs["rgb_gripper"].std() > 5
    assert set(info) >= {
        "robot_obs",
        "scene_obs",
        "container_pos",
        "eggplant_pos",
        "target_xy",
        "eggplant_grasped",
    }


def test_segmentation_names_the_entities(env):
    obs, _ = env.reset(seed=1, task="move_container")
    assert env.entity_names == ENTITY_NAMES
    seg = EntitySegmentation(obs["seg_static"], env.entity_names)
    for name in ("gripper", "robot arm", "container", "eggplant", "target region", "table"):
        assert seg.mask(name).sum() > 20, name
    rgb = obs["rgb_static"].astype(int)
    container = rgb[seg.mask("container")].mean(0)
    target = rgb[seg.mask("target region")].mean(0)
    assert container[2] > container[0] + 40  # blue tray
    assert target[0] > 150 and target[1] > 130 and target[2] < 120  # yellow disk


def test_relative_actions_move_the_tcp_and_gripper(env):
    obs, _ = env.reset(seed=0, task="move_container")
    start = obs["robot_obs"].copy()
    for _ in range(10):
        obs, reward, terminated, truncated, _ = env.step(np.array([1.0, 0, 0, 0, 0, 0, -1.0]))
    moved = obs["robot_obs"][:3] - start[:3]
    assert 0.08 < moved[0] < 0.21 and abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01
    assert obs["robot_obs"][6] < start[6] - 0.03 and obs["robot_obs"][14] == -1.0
    assert reward == 0.0 and not terminated and not truncated
    for _ in range(5):
        obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 1.0, 1.0]))
    assert 0.12 < obs["robot_obs"][5] - start[5] < 0.26  # 5 x 0.05 rad, minus servo lag


def test_bad_inputs_are_rejected(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="7-d"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="7-d"):
        env.step(np.array([np.nan] * 7))
    with pytest.raises(ValueError, match="scene_obs"):
        env.reset(scene_obs=np.zeros(10))
    with pytest.raises(ValueError, match="unknown franka task"):
        env.reset(task="open_drawer")
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"scne_obs": None})


def test_same_seed_and_actions_give_the_same_rollout(env):
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 7))

    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        for a in actions:
            frames.append(env.step(a)[0])
        return frames

    first, second, other = rollout(3), rollout(3), rollout(4)
    for a, b in zip(first, second):
        for key in ("robot_obs", "scene_obs", "rgb_static", "rgb_gripper", "seg_static"):
            np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(first[0]["scene_obs"], other[0]["scene_obs"])


def test_scene_obs_round_trips(env):
    scene = initial_scenes("pick_eggplant")[5]
    obs, _ = env.reset(scene_obs=scene, options={"task": "pick_eggplant"})
    np.testing.assert_allclose(
        obs["scene_obs"][[0, 1, 5, 6, 7, 12, 13]], scene[[0, 1, 5, 6, 7, 12, 13]], atol=2e-3
    )
    assert env.task == "pick_eggplant"
    robot = obs["robot_obs"].copy()
    robot[7] += 0.2  # turn the base joint: the TCP swings to +y
    obs2, _ = env.reset(scene_obs=scene, robot_obs=robot)
    assert abs(obs2["robot_obs"][7] - robot[7]) < 1e-3 and obs2["robot_obs"][1] > obs["robot_obs"][1] + 0.05
