"""Franka expert recordings in CALVIN's layout: windows per subtask, read back by CalvinDataset, resumable."""

import json

import numpy as np
import pytest
from visaflow_core.datasets.calvin import CalvinDataset
from visaflow_envs.calvin.recording import RecordingError
from visaflow_envs.franka import recording
from visaflow_envs.franka.env import FrankaEnv
from visaflow_envs.franka.recording import PUSH_MIN_Z, PUSH_PHASES, Pushes, check_setting, record_franka
from visaflow_envs.franka.tasks import INSTRUCTIONS


def test_check_setting_spellings():
    assert check_setting("move_container+pick_eggplant") == "move_container->pick_eggplant"
    with pytest.raises(ValueError, match="settings"):
        check_setting("open_drawer")


def test_two_stage_demo_gives_one_window_per_subtask_and_resumes(tmp_path):
    summary = record_franka(tmp_path, ["move_container+pick_eggplant"], per_task=1, language=None, progress=False)
    assert summary["episodes"] == 1 and summary["windows"] == 2
    ds = CalvinDataset(tmp_path, "training")
    first, second = ds.annotations
    assert (first.task, second.task) == ("move_container", "pick_eggplant")
    assert first.start == 0 and second.start == first.end + 1 and second.end == summary["frames"] - 1
    assert second.instruction == INSTRUCTIONS["pick_eggplant"] and first.scene == "franka"
    ids = np.load(tmp_path / "training" / "ep_start_end_ids.npy")
    assert ids.tolist() == [[0, summary["frames"] - 1]]
    clip = ds.clip(second)
    assert clip.frames.shape == (second.length, 200, 200, 3) and clip.extras["rgb_gripper"].shape[1:] == (84, 84, 3)
    assert {"container", "eggplant", "gripper"} <= set(clip.segmentation.names.values())
    # the relative actions are what the env executed; the absolute ones the tcp targets they imply
    robot, rel, act = clip.extras["robot_obs"], clip.extras["rel_actions"], clip.extras["actions"]
    np.testing.assert_allclose(act[:, :3], robot[:, :3] + rel[:, :3] * 0.02)
    again = record_franka(tmp_path, ["move_container+pick_eggplant"], per_task=1, language=None, progress=False)
    assert again["frames"] == summary["frames"]
    manifest = json.loads((tmp_path / "training" / "recording.json").read_text())
    assert [e["setting"] for e in manifest["episodes"]] == ["move_container->pick_eggplant"]
    assert manifest["pushes"] == 0.0
    with pytest.raises(RecordingError, match="pushes 0.0"):
        record_franka(tmp_path, ["move_container+pick_eggplant"], per_task=1, pushes=0.1, language=None, progress=False)


def test_pushes_start_only_on_the_way_to_a_grasp_and_last_their_steps():
    assert not Pushes(0.0, seed=3)("approach", 0.2).any()
    with pytest.raises(ValueError, match="probability"):
        Pushes(1.5, seed=3)
    push = Pushes(1.0, seed=3, magnitude=(0.4, 0.8), steps=4)
    assert not push("close", 0.2).any() and not push("approach", PUSH_MIN_Z - 0.01).any()
    offsets = [push(PUSH_PHASES[0], 0.2) for _ in range(4)]
    assert all(np.array_equal(o, offsets[0]) for o in offsets) and push.count == 1
    assert 0.4 <= np.linalg.norm(offsets[0][:2]) <= 0.8 and not offsets[0][2:].any()
    assert push("descend", 0.2).any() and push.count == 2  # a new push once the last one ran its steps


def test_pushed_demo_records_the_experts_corrections(monkeypatch):
    """The executed path leaves the unpushed one at the first push; the recorded actions stay the expert's."""
    monkeypatch.setattr(recording, "_frame", lambda obs, rel: {"robot_obs": obs["robot_obs"].copy(), "rel_actions": rel})
    env = FrankaEnv(render=False)
    try:
        plain, _ = recording.record_episode(env, "pick_eggplant", seed=5, noise=0.05)
        pushed, windows = recording.record_episode(env, "pick_eggplant", seed=5, noise=0.05, pushes=0.3)
    finally:
        env.close()
    assert windows[0][0] == "pick_eggplant"  # the expert still finished the task
    tcp = lambda frames: np.array([f["robot_obs"][:3] for f in frames[:30]])
    moved = np.linalg.norm(tcp(plain) - tcp(pushed), axis=1)
    first = int(np.argmax(moved > 1e-9))
    assert 0 < first and moved.max() > 0.005  # identical until the first push, then up to >= 5 mm off
    # the expert reacts to the push: its recorded action differs right after it, pointing back toward its path
    rel = lambda frames, t: frames[t]["rel_actions"][:2]
    assert not np.allclose(rel(plain, first + 1), rel(pushed, first + 1))
