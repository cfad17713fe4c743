"""Single-task evaluation on the playtable with the scripted expert: rates, outputs, seeds, start / action noise."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_core import registry
from visaflow_core.video import video_info
from visaflow_envs.calvin.single import episode_seed, evaluate_single
from visaflow_envs.playtable import PlaytableEnv
from visaflow_envs.playtable.state import scene_obs_for_symbolic_state

TASKS = ["open_drawer", "turn_on_led"]
HOLD = np.array([0, 0, 0, 0, 0, 0, 1.0])


def make_env(render: bool):
    return PlaytableEnv(scene="D", render=render)


def expert(env, seed: int):
    return registry.create("policy", "expert", env=env, seed=seed)


class Recording:
    """policy_factory wrapping the expert that keeps the first observation of every episode."""

    def __init__(self):
        self.first: list[dict] = []

    def __call__(self, env, seed: int):
        policy, first = expert(env, seed), self.first

        class Policy:
            def reset(self):
                policy.reset()
                self.started = False

            def step(self, obs, instruction):
                if not self.started:
                    first.append(obs)
                    self.started = True
                return policy.step(obs, instruction)

        return Policy()


class DoNothing:
    """Holds still with the gripper open (no reset method)."""

    def step(self, obs, instruction):
        return HOLD


def _outcome(results):
    return [(r["task"], r["seed"], r["success"], r["steps"]) for r in results["episodes"]]


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    return out, evaluate_single(make_env, expert, TASKS, episodes=2, seed=0, ep_len=360, out_dir=out, videos=1,
                                progress=False, render=False, label="expert")


def test_expert_succeeds_and_outputs_are_written(expert_run):
    out, res = expert_run
    assert res["mode"] == "single" and res["label"] == "expert" and res["ep_len"] == 360 and res["seed"] == 0
    assert res["start_noise_cm"] == 0.0 and res["action_noise"] == 0.0
    assert list(res["per_task"]) == TASKS
    for counts in [*res["per_task"].values(), res["overall"]]:
        assert set(counts) == {"successes", "episodes", "rate", "ci95"}
        assert counts["rate"] == 1.0 and counts["ci95"][1] == 1.0 and 0.0 < counts["ci95"][0] < 1.0
    assert res["overall"]["successes"] == res["overall"]["episodes"] == 4
    assert [(r["task"], r["episode"]) for r in res["episodes"]] == [(t, e) for t in TASKS for e in range(2)]
    for r in res["episodes"]:
        assert r["success"] and 0 < r["steps"] < 360 and r["error"] is None and r["last_frame"] is None
        assert r["prep"] == [] and r["start_noise"] is None and r["initial_state"]["grasped"] == 0
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(res))
    md = (out / "results.md").read_text()
    assert "| task | successes/episodes | rate | 95% CI |" in md and "| open_drawer | 2/2 | 100.0% | 34.2-100.0% |" in md
    assert "| **overall** | 4/4 | 100.0% |" in md
    assert (out / "per_task.png").stat().st_size > 1000
    first = res["episodes"][0]
    assert first["video"] == "videos/single_open_drawer_0.mp4" and res["episodes"][1]["video"] is None
    info = video_info(out / first["video"])
    assert info["frames"] == first["steps"] + 1 and (info["width"], info["height"]) == (200, 200)
    assert not (out / "failures").exists()


def test_same_seed_same_episodes_other_seed_other_layouts(expert_run):
    _, res = expert_run
    again = evaluate_single(make_env, expert, TASKS, episodes=2, seed=0, progress=False, render=False)
    assert _outcome(again) == _outcome(res)
    assert [r["initial_state"] for r in again["episodes"]] == [r["initial_state"] for r in res["episodes"]]
    assert [r["seed"] for r in res["episodes"]] == [episode_seed(0, t, e) for t in TASKS for e in range(2)]
    alone = evaluate_single(make_env, expert, TASKS[1:], episodes=1, seed=0, progress=False, render=False)
    assert _outcome(alone) == _outcome(res)[2:3]  # an episode does not depend on the others
    other = evaluate_single(make_env, expert, TASKS[:1], episodes=2, seed=1, progress=False, render=False)
    assert not {r["seed"] for r in other["episodes"]} & {r["seed"] for r in res["episodes"]}


def test_start_noise_moves_the_start_tcp_by_the_requested_distance():
    clean, noisy = Recording(), Recording()
    evaluate_single(make_env, clean, ["turn_on_led"], episodes=2, seed=4, progress=False, render=False)
    res = evaluate_single(make_env, noisy, ["turn_on_led"], episodes=2, seed=4, start_noise_cm=3.0, progress=False,
                          render=False)
    assert res["per_task"]["turn_on_led"]["rate"] == 1.0 and res["start_noise_cm"] == 3.0
    offsets = []
    for a, b, r in zip(clean.first, noisy.first, res["episodes"]):
        moved = b["robot_obs"][:3] - a["robot_obs"][:3]
        assert np.linalg.norm(moved) == pytest.approx(0.03, abs=1.5e-3)  # within 1.5 mm of 3 cm
        assert np.allclose(moved, r["start_noise"]["offset_m"], atol=1.5e-3)
        assert r["start_noise"]["achieved_cm"] == pytest.approx(3.0, abs=0.15)
        assert np.allclose(b["robot_obs"][3:6], a["robot_obs"][3:6], atol=1e-2)  # orientation kept
        offsets.append(moved)
    assert np.linalg.norm(offsets[0] - offsets[1]) > 1e-2  # a new direction per episode


def test_preparatory_tasks_run_before_the_policy_starts():
    res = evaluate_single(make_env, expert, ["place_in_drawer"], episodes=1, seed=0, progress=False, render=False)
    (r,) = res["episodes"]
    assert r["prep"] and r["prep"][0].startswith("lift_") and r["success"]


def test_initial_states_are_used_in_turn():
    env = make_env(render=False)
    given = []
    for seed, drawer in ((5, "closed"), (6, "open")):  # like recorded demos' first frames
        state = {"led": 0, "lightbulb": 1, "slider": "left", "drawer": drawer, "red_block": "table",
                 "blue_block": "slider_right", "pink_block": "table", "grasped": 0}
        obs, _ = env.reset(scene_obs=scene_obs_for_symbolic_state(state, "D", np.random.default_rng(seed)))
        given.append({"scene_obs": obs["scene_obs"], "robot_obs": obs["robot_obs"]})
    env.close()
    policy = Recording()
    res = evaluate_single(make_env, policy, ["turn_on_led"], episodes=3, seed=0, initial_states=given, progress=False,
                          render=False)
    assert [r["initial_state"] for r in res["episodes"]] == [0, 1, 0] and res["overall"]["rate"] == 1.0
    for obs, k in zip(policy.first, [0, 1, 0]):
        assert np.allclose(obs["scene_obs"], given[k]["scene_obs"], atol=1e-2)
        assert np.allclose(obs["robot_obs"][:3], given[k]["robot_obs"][:3], atol=2e-3)


def test_action_noise_is_seeded():
    runs = [evaluate_single(make_env, expert, ["open_drawer"], episodes=1, seed=2, action_noise=0.5, progress=False,
                            render=False) for _ in range(2)]
    assert runs[0]["action_noise"] == 0.5 and _outcome(runs[0]) == _outcome(runs[1])
    clean = evaluate_single(make_env, expert, ["open_drawer"], episodes=1, seed=2, progress=False, render=False)
    assert runs[0]["episodes"][0]["steps"] != clean["episodes"][0]["steps"]


def test_do_nothing_fails_and_saves_the_last_frames(tmp_path):
    res = evaluate_single(make_env, lambda env, seed: DoNothing(), TASKS, episodes=2, ep_len=5, out_dir=tmp_path,
                          progress=False, render=True, label="idle")
    assert res["overall"]["rate"] == 0.0 and res["overall"]["ci95"][0] == 0.0
    assert all(r["steps"] == 5 and not r["success"] for r in res["episodes"])
    frames = sorted(p.name for p in (tmp_path / "failures").glob("*.png"))
    assert frames == ["open_drawer_0.png", "open_drawer_1.png", "turn_on_led_0.png", "turn_on_led_1.png"]
    assert res["episodes"][0]["last_frame"] == "failures/open_drawer_0.png"
    assert "| turn_on_led | 0/2 | 0.0% | 0.0-65.8% |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "per_task.png").is_file()


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="unknown tasks.*open_drawer"):
        evaluate_single(make_env, expert, ["open_the_fridge"], progress=False)
    with pytest.raises(ValueError, match="episodes"):
        evaluate_single(make_env, expert, TASKS, episodes=0, progress=False)
