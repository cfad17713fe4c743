"""PlaytableEnv: observations, determinism, reset from states, the blow-up guard, no-op steps."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from visaflow_core import EntitySegmentation, registry
from visaflow_envs.playtable import PlaytableEnv, SimulationError
from visaflow_envs.playtable import scene as S
from visaflow_envs.playtable.state import (
    BLOCK_PLACES,
    DEFAULT_ROBOT_OBS,
    scene_obs_for_symbolic_state,
    symbolic_state_of,
)
from visaflow_envs.playtable.tasks import get_task_info


@pytest.fixture(scope="module")
def fast_env():
    env = PlaytableEnv(scene="D", render=False)
    yield env
    env.close()


def test_observation_layout_and_segmentation():
    env = registry.create("env", "playtable", scene="A", render=True, depth=True)
    try:
        obs, info = env.reset(seed=3)
        assert env.scene == "A" and info["scene"] == "A"
        assert obs["rgb_static"].shape == (200, 200, 3) and obs["rgb_static"].dtype == np.uint8
        assert obs["rgb_gripper"].shape == (84, 84, 3) and obs["rgb_gripper"].dtype == np.uint8
        assert obs["robot_obs"].shape == (15,) and obs["scene_obs"].shape == (24,)
        assert obs["depth_static"].shape == (200, 200) and 1.0 < float(np.median(obs["depth_static"])) < 6.0
        assert obs["seg_static"].dtype == np.int16
        seg = EntitySegmentation(obs["seg_static"], env.entity_names)
        for name in ("gripper", "robot arm", "red block", "blue block", "pink block", "drawer", "drawer handle",
                     "slider", "button", "switch", "led", "lightbulb", "table"):
            assert seg.mask(name).any(), f"{name} not visible in the static camera"
        # the segmentation names the pixels of the coloured blocks
        red = obs["rgb_static"][seg.mask("red block")].astype(int)
        assert (red[:, 0] > red[:, 2] + 40).mean() > 0.8
        assert obs["robot_obs"][14] == 1.0 and abs(obs["robot_obs"][6] - 0.08) < 0.005
    finally:
        env.close()


def test_same_seed_same_observations():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(3, 7))
    runs = []
    for _ in range(2):
        with PlaytableEnv(scene="D", render=True) as env:
            obs, _ = env.reset(seed=11)
            frames = [obs["rgb_static"]]
            for a in actions:
                obs, *_ = env.step(a)
                frames.append(obs["rgb_static"])
            runs.append((np.stack(frames), obs["robot_obs"], obs["scene_obs"], obs["rgb_gripper"]))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    with PlaytableEnv(scene="D", render=False) as env:
        other, _ = env.reset(seed=12)
    assert not np.allclose(other["scene_obs"], runs[0][2])


def test_render_only_what_is_consumed_keeps_the_images_the_same():
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, size=(2, 7))
    with PlaytableEnv(scene="D") as full, PlaytableEnv(scene="D", gripper_camera=False, segmentation=False) as lean:
        a, _ = full.reset(seed=5)
        b, _ = lean.reset(seed=5)
        for action in actions:
            a, *_ = full.step(action)
            b, *_ = lean.step(action)
        assert set(b) == set(lean.observation_space.spaces) == {"rgb_static", "robot_obs", "scene_obs"}
        for key in b:
            np.testing.assert_array_equal(a[key], b[key])
        np.testing.assert_array_equal(full.render_static(segmentation=False)["rgb_static"], a["rgb_static"])
    with PlaytableEnv(scene="D", static_size=128, depth=True) as small:
        obs, _ = small.reset(seed=5)
        assert obs["rgb_static"].shape == (128, 128, 3) and obs["seg_static"].shape == obs["depth_static"].shape == (128, 128)
        assert small.observation_space.contains(obs)
    with pytest.raises(ValueError, match="static_size"):
        PlaytableEnv(static_size=4)


@pytest.mark.parametrize("scene", ["A", "D"])
def test_floor_drawn_last_renders_the_frames_of_the_floor_drawn_first(scene):
    """The visual-only floor made last (shaded only where it shows) gives the images of pybullet's own floor."""
    with PlaytableEnv(scene=scene, static_size=96) as env:
        env.reset(seed=2)
        env.step(np.array([0.6, 0.4, -0.5, 0.0, 0.0, 0.3, 1.0]))
        p, cid = env._p, env._cid
        last = env.render_static(), env.render_gripper()
        assert p.getVisualShapeData(env.floor, physicsClientId=cid)[0][7][3] == 0.0  # the collision floor is hidden
        assert p.getNumJoints(env.floor_visual, physicsClientId=cid) == 0
        assert p.getCollisionShapeData(env.floor_visual, -1, physicsClientId=cid) == ()  # nothing to collide with
        p.changeVisualShape(env.floor_visual, -1, rgbaColor=(1, 1, 1, 0), physicsClientId=cid)
        p.changeVisualShape(env.floor, -1, rgbaColor=(1, 1, 1, 1), physicsClientId=cid)
        first = env.render_static(), env.render_gripper()
    for key in ("rgb_static", "seg_static"):
        np.testing.assert_array_equal(last[0][key], first[0][key])
    np.testing.assert_array_equal(last[1], first[1])
    assert (last[0]["rgb_static"] != last[0]["rgb_static"][0, 0]).any()


def test_on_demand_segmentation_is_rendered_only_when_asked():
    action = np.array([0.5, -0.3, 0.2, 0.0, 0.0, 0.0, 1.0])
    with PlaytableEnv(scene="D", static_size=64) as full, PlaytableEnv(scene="D", static_size=64,
                                                                      segmentation="on_demand") as lean:
        for env in (full, lean):
            env.reset(seed=5)
        a, *_ = full.step(action)
        b, *_ = lean.step(action)
        assert "seg_static" not in b and set(b) == set(lean.observation_space.spaces)
        np.testing.assert_array_equal(a["rgb_static"], b["rgb_static"])
        np.testing.assert_array_equal(lean.segment_static(), a["seg_static"])
    with pytest.raises(ValueError, match="on_demand"):
        PlaytableEnv(segmentation="sometimes")


def test_relative_actions_move_the_tcp_in_calvin_scaling(fast_env):
    obs, _ = fast_env.reset(seed=0)
    p0 = obs["robot_obs"][:3]
    for _ in range(10):
        obs, *_ = fast_env.step(np.array([1.0, 0, 0, 0, 0, 0, 1.0]))
    dx = obs["robot_obs"][0] - p0[0]
    assert 0.15 < dx <= 0.2 + 1e-3, dx  # 10 steps x 1/50 m
    assert np.allclose(obs["robot_obs"][1:3], p0[1:3], atol=0.01)
    for _ in range(12):
        obs, *_ = fast_env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert obs["robot_obs"][14] == -1.0 and obs["robot_obs"][6] < 0.01  # gripper closed


def test_absolute_actions_reach_the_pose():
    with PlaytableEnv(scene="B", render=False, action_mode="absolute") as env:
        env.reset(seed=1)
        goal = np.array([0.1, -0.1, 0.65, np.pi, 0.0, 1.2, 1.0])
        for _ in range(30):
            obs, *_ = env.step(goal)
        assert np.allclose(obs["robot_obs"][:3], goal[:3], atol=0.01)
        assert abs(((obs["robot_obs"][5] - 1.2) + np.pi) % (2 * np.pi) - np.pi) < 0.05


def test_reset_to_scene_and_robot_obs_round_trips(fast_env):
    obs, _ = fast_env.reset(seed=4)
    for _ in range(5):
        obs, *_ = fast_env.step(np.array([0.3, -0.2, -0.4, 0, 0, 0.5, -1]))
    robot, scene_obs = obs["robot_obs"], obs["scene_obs"]
    again, _ = fast_env.reset(scene_obs=scene_obs, robot_obs=robot)
    np.testing.assert_allclose(again["scene_obs"][:6], scene_obs[:6], atol=2e-3)
    np.testing.assert_allclose(again["scene_obs"][6:], scene_obs[6:], atol=5e-3)
    np.testing.assert_allclose(again["robot_obs"][7:14], robot[7:14], atol=5e-3)
    np.testing.assert_allclose(again["robot_obs"][:3], robot[:3], atol=5e-3)
    neutral, _ = fast_env.reset(seed=0)
    np.testing.assert_allclose(neutral["robot_obs"][:6], DEFAULT_ROBOT_OBS[:6], atol=5e-3)


def test_every_symbolic_state_is_reachable(fast_env):
    rng = np.random.default_rng(0)
    combos = [("left", "closed", 0, 1), ("right", "open", 1, 0), ("left", "open", 1, 1), ("right", "closed", 0, 0)]
    placements = [("table", "slider_left", "slider_right"), ("slider_right", "table", "table"),
                  ("table", "table", "slider_left"), ("slider_left", "slider_right", "table")]
    for (slider, drawer, led, bulb), places in itertools.product(combos, placements):
        state = {"slider": slider, "drawer": drawer, "led": led, "lightbulb": bulb, "grasped": 0,
                 **dict(zip(S.BLOCKS, places))}
        fast_env.reset(scene_obs=scene_obs_for_symbolic_state(state, "D", rng))
        assert symbolic_state_of(fast_env.get_info()) == state
    assert set(BLOCK_PLACES) == {"table", "slider_left", "slider_right"}
    with pytest.raises(ValueError, match="at most one block per slider side"):
        scene_obs_for_symbolic_state({"red_block": "slider_left", "blue_block": "slider_left"}, "D", rng)
    with pytest.raises(ValueError, match="unknown symbolic state"):
        scene_obs_for_symbolic_state({"banana": "table"}, "D", rng)


@pytest.mark.parametrize("scene", ["A", "D"])
def test_no_task_succeeds_after_50_noop_steps(scene):
    with PlaytableEnv(scene=scene, render=False) as env:
        for seed in range(4):
            env.reset(seed=seed)
            start = env.get_info()
            for _ in range(50):
                env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
            assert get_task_info(start, env.get_info()) == set()


def test_blow_up_guard_raises_a_clear_error(fast_env):
    fast_env.reset(seed=0)
    fast_env._p.resetBaseVelocity(fast_env.blocks["red_block"], [400.0, 0, 0], [0, 0, 0],
                                  physicsClientId=fast_env._cid)
    with pytest.raises(SimulationError, match="blew up"):
        fast_env.step(np.zeros(7))
    obs, _ = fast_env.reset(seed=0)  # recovers after a reset
    assert np.all(np.isfinite(obs["scene_obs"]))
    with pytest.raises(ValueError, match="finite"):
        fast_env.step(np.array([np.nan, 0, 0, 0, 0, 0, 1]))
    with pytest.raises(ValueError, match=r"\(7,\)"):
        fast_env.step(np.zeros(6))


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="unknown playtable scene"):
        PlaytableEnv(scene="E", render=False)
    with pytest.raises(ValueError, match="action_mode"):
        PlaytableEnv(scene="D", render=False, action_mode="joint")
    with PlaytableEnv(scene="C", render=False) as env, pytest.raises(ValueError, match=r"scene_obs must be a finite"):
        env.reset(scene_obs=np.zeros(10))
