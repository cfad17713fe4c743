"""The gymnasium ids: make, spaces that match the observations, the env checker, render modes, vector envs."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import visaflow_envs  # noqa: F401  (registers the ids)
from gymnasium.utils.env_checker import check_env
from visaflow_envs.franka import FrankaEnv
from visaflow_envs.playtable import PlaytableEnv

#: what check_env may say: infinite bounds where physics bounds a value only loosely, and (for the env that
#: gymnasium.make wrapped) that it is wrapped
EXPECTED_WARNINGS = ("infinity", "different from the unwrapped version")


def _checked(env) -> list[str]:
    """Run gymnasium's env checker -> the warnings it gave that are not EXPECTED_WARNINGS."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)]


@pytest.mark.parametrize(("env_id", "kwargs", "cls"), [("visaflow/Playtable-v0", {"scene": "D"}, PlaytableEnv),
                                                        ("visaflow/Franka-v0", {}, FrankaEnv)])
def test_ids_make_envs_that_pass_the_env_checker(env_id, kwargs, cls):
    env = gymnasium.make(env_id, **kwargs)
    try:
        assert isinstance(env.unwrapped, cls) and env.spec.max_episode_steps == 360
        assert _checked(env.unwrapped) == []
        assert _checked(env) == []
    finally:
        env.close()


def test_observation_space_holds_exactly_the_keys_each_option_gives():
    with PlaytableEnv(render=False) as env:
        obs, _ = env.reset(seed=0)
        assert set(env.observation_space) == set(obs) == {"robot_obs", "scene_obs"} and obs in env.observation_space
    with PlaytableEnv(depth=True, action_mode="absolute") as env:
        obs, _ = env.reset(seed=0)
        assert set(env.observation_space) == set(obs) and "depth_static" in obs and obs in env.observation_space
        assert env.observation_space["seg_static"].dtype == np.int16 and env.observation_space["seg_static"].high.max() == 13
        tcp, euler = env.tcp_pose()
        assert np.concatenate([tcp, euler, [1.0]]) in env.action_space  # the current pose is an absolute action
    with FrankaEnv(render=False) as env:
        obs, _ = env.reset(seed=0, task="move_container")
        assert set(env.observation_space) == set(obs) == {"robot_obs", "scene_obs"} and obs in env.observation_space
    with FrankaEnv(image_size=64, gripper_size=32) as env:
        obs, _ = env.reset(seed=0)
        assert env.observation_space["rgb_static"].shape == obs["rgb_static"].shape == (64, 64, 3)
        assert env.observation_space["rgb_gripper"].shape == obs["rgb_gripper"].shape == (32, 32, 3)
        assert obs in env.observation_space


def test_seeded_resets_draw_layouts_from_np_random():
    env = gymnasium.make("visaflow/Playtable-v0", render=False)
    try:
        first, _ = env.reset(seed=7)
        other, _ = env.reset(seed=8)
        again, _ = env.reset(seed=7)
        assert np.array_equal(first["scene_obs"], again["scene_obs"]) and not np.array_equal(first["scene_obs"], other["scene_obs"])
        given = first["scene_obs"].copy()
        obs, _ = env.reset(options={"scene_obs": given})
        assert np.allclose(obs["scene_obs"][6:9], given[6:9], atol=0.01)  # blocks settle under gravity
    finally:
        env.close()


def test_render_rgb_array_without_images_in_the_observations():
    """render() of an env that renders no observations shows the current lights, as the rendering env's images do."""
    scene_obs = None
    with PlaytableEnv(scene="B") as env:
        obs, _ = env.reset(seed=2)
        scene_obs = obs["scene_obs"].copy()
        scene_obs[5] = 1.0 - scene_obs[5]  # flip the LED
        obs, _ = env.reset(scene_obs=scene_obs)
        assert env.render() is None  # no render_mode
    env = gymnasium.make("visaflow/Playtable-v0", scene="B", render=False, render_mode="rgb_array")
    try:
        env.reset(options={"scene_obs": scene_obs})
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape == (200, 200, 3)
        assert np.array_equal(frame, obs["rgb_static"])
    finally:
        env.close()
    env = gymnasium.make("visaflow/Franka-v0", render=False, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape == (200, 200, 3) and frame.std() > 10
    finally:
        env.close()
    with pytest.raises(ValueError, match="render_mode"):
        PlaytableEnv(render=False, render_mode="human")


def test_a_sync_vector_env_batches_the_observations():
    envs = gymnasium.make_vec("visaflow/Playtable-v0", num_envs=2, vectorization_mode="sync", render=False)
    try:
        obs, _ = envs.reset(seed=0)
        assert obs["scene_obs"].shape == (2, 24) and obs["robot_obs"].shape == (2, 15)
        assert not np.array_equal(obs["scene_obs"][0], obs["scene_obs"][1])  # seeds 0 and 1
        obs, reward, terminated, truncated, _ = envs.step(np.zeros((2, 7)))
        assert obs["robot_obs"].shape == (2, 15) and reward.shape == terminated.shape == truncated.shape == (2,)
    finally:
        envs.close()
