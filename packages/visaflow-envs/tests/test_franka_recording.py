"""Franka expert recordings in CALVIN's layout: windows per subtask, read back by CalvinDataset, resumable."""

import json

import numpy as np
import pytest
from visaflow_core.datasets.calvin import CalvinDataset
from visaflow_envs.franka.recording import check_setting, record_franka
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
