"""Demonstrations recorded in CALVIN's layout, read back (npz and packed), resumed after a crash."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from visaflow_cli.main import cli
from visaflow_core.datasets.calvin import CalvinDataset, PackedCalvinDataset
from visaflow_core.datasets.calvin_tasks import TRAIN_INSTRUCTIONS
from visaflow_envs.calvin.recording import RecordingError, _paraphrase, record_split, start_offset
from visaflow_envs.calvin.sequences import TASK_NAMES


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    result = CliRunner().invoke(cli, ["data", "generate", "--env", "playtable", "--scenes", "A", "--per-task", "1",
                                      "--tasks", "turn_on_led", "--val-scenes", "D", "--val-per-task", "1",
                                      "--language", "none", "--seed", "0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_layout_keys_and_shapes(recorded):
    split = recorded / "training"
    ids = np.load(split / "ep_start_end_ids.npy")
    lang = np.load(split / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert ids.shape == (1, 2) and ids[0, 0] == 0
    assert lang["language"]["task"] == ["turn_on_led"] and lang["language"]["emb"].shape == (1, 1, 384)
    (start, end), = lang["info"]["indx"]
    assert ids[0, 1] == end and 0 <= start < end
    with np.load(split / f"episode_{start:07d}.npz") as f:
        shapes = {k: (f[k].dtype, f[k].shape) for k in f.files}
    assert shapes == {
        "rgb_static": (np.uint8, (200, 200, 3)), "rgb_gripper": (np.uint8, (84, 84, 3)),
        "actions": (np.float64, (7,)), "rel_actions": (np.float64, (7,)), "robot_obs": (np.float64, (15,)),
        "scene_obs": (np.float64, (24,)), "seg_static": (np.int16, (200, 200)),
    }
    names = json.loads((split / "entities.json").read_text())["names"]
    assert {"gripper", "robot arm", "button", "led", "table"} <= set(names.values())
    assert np.load(split / "scene_info.npy", allow_pickle=True).item() == {"calvin_scene_A": [0, int(end)]}


def test_read_back_as_clips(recorded):
    ds = CalvinDataset(recorded, "training")
    (ann,) = ds.annotations
    assert ann.task == "turn_on_led" and ann.scene == "A" and ann.instruction == _paraphrase(0, "training", "turn_on_led", 0)
    clip = ds.clip(ann)
    # the sidecar lists every training paraphrase of the task; the clip carries them for per-window sampling
    sidecar = json.loads((recorded / "training" / "lang_annotations" / "paraphrases.json").read_text())
    assert sidecar == {"turn_on_led": TRAIN_INSTRUCTIONS["turn_on_led"]}
    assert clip.meta["instructions"] == sorted(TRAIN_INSTRUCTIONS["turn_on_led"])
    assert clip.frames.shape == (ann.length, 200, 200, 3) and clip.extras["robot_obs"].shape == (ann.length, 15)
    assert np.abs(clip.extras["rel_actions"]).max() <= 1.0
    # the LED turns on within the annotated window (scene_obs[5] is its logical state)
    assert clip.extras["scene_obs"][0, 5] == 0 and clip.extras["scene_obs"][-1, 5] == 1
    seg = clip.segmentation.frame(0)
    assert seg.mask("gripper").any() and seg.mask("button").any()
    (val,) = CalvinDataset(recorded, "validation").annotations
    assert val.scene == "D"


def test_resume_after_a_crash_and_pack(recorded, tmp_path):
    split = recorded / "training"
    end = int(np.load(split / "ep_start_end_ids.npy")[-1, 1])
    first_frame = (split / "episode_0000000.npz").read_bytes()
    # a crash mid-episode leaves frames past the last listed episode; they are not listed and get overwritten
    np.savez(split / f"episode_{end + 1:07d}.npz", junk=np.zeros(1))
    assert len(CalvinDataset(recorded, "training")) == 1
    summary = record_split(recorded, "training", scenes=("A",), per_task=2, tasks=["turn_on_led"], language=None, progress=False)
    assert summary["episodes"] == 2
    assert (split / "episode_0000000.npz").read_bytes() == first_frame
    with np.load(split / f"episode_{end + 1:07d}.npz") as f:
        assert "rgb_static" in f.files
    ds = CalvinDataset(recorded, "training")
    assert [a.task for a in ds.annotations] == ["turn_on_led"] * 2 and ds.episodes.tolist()[1][0] == end + 1
    assert [a.instruction for a in ds.annotations] == [_paraphrase(0, "training", "turn_on_led", k) for k in (0, 1)]
    # nothing left to do: a rerun records nothing
    assert record_split(recorded, "training", scenes=("A",), per_task=2, tasks=["turn_on_led"], language=None, progress=False)["episodes"] == 2

    result = CliRunner().invoke(cli, ["data", "pack", "--root", str(recorded), "--out", str(tmp_path / "packed")])
    assert result.exit_code == 0, result.output
    packed = PackedCalvinDataset(tmp_path / "packed", "training")
    for ann in ds.annotations:
        a, b = ds.clip(ann), packed.clip(ann)
        np.testing.assert_array_equal(a.frames, b.frames)
        for key in a.extras:
            np.testing.assert_array_equal(a.extras[key], b.extras[key])
        np.testing.assert_array_equal(a.segmentation.ids, b.segmentation.ids)
    info = CliRunner().invoke(cli, ["data", "info", "--root", str(tmp_path / "packed"), "--packed"])
    assert info.exit_code == 0 and "scene A: 2 windows over 1 tasks" in info.output


def test_demonstrations_cover_the_paraphrases():
    """Demonstration k of a task gets paraphrase k mod n of a seeded shuffle: n demonstrations see all n."""
    for task in TASK_NAMES:
        n = len(TRAIN_INSTRUCTIONS[task])
        assert sorted(_paraphrase(0, "training", task, k) for k in range(n)) == sorted(TRAIN_INSTRUCTIONS[task])
        assert _paraphrase(0, "training", task, n + 2) == _paraphrase(0, "training", task, 2)
    firsts = [_paraphrase(s, "training", "open_drawer", 0) for s in range(20)]
    assert len(set(firsts)) > 1  # the order depends on the seed


class _WordsEncoder:
    """Bag-of-words 'language encoder' (B, V) over a fixed vocabulary: fast and deterministic."""

    def __init__(self):
        words = {w for texts in TRAIN_INSTRUCTIONS.values() for t in texts for w in t.replace(",", "").split()}
        self.vocab = {w: i for i, w in enumerate(sorted(words))}

    def encode(self, texts):
        out = np.zeros((len(texts), len(self.vocab) + 1), np.float32)
        for row, text in zip(out, texts):
            for w in text.lower().replace(",", "").split():
                row[self.vocab.get(w, len(self.vocab))] += 1
        return out


def test_data_language_reports_the_confusion(recorded, tmp_path):
    from visaflow_core import registry
    from visaflow_core.hookspecs import hookimpl

    class Plugin:
        @hookimpl
        def register_language_encoders(self, register):
            register("words-test", _WordsEncoder)

    name = registry.register_plugin(Plugin(), name="words-test-plugin")
    try:
        out = tmp_path / "lang.json"
        result = CliRunner().invoke(cli, ["data", "language", "--language", "words-test", "--json", str(out)])
        assert result.exit_code == 0, result.output
        report = json.loads(out.read_text())["paraphrases"]
        assert len(report["tasks"]) == 34 and report["summary"]["tasks"] == 34
        row = report["tasks"]["open_drawer"]
        assert row["paraphrase_margin"] == pytest.approx(row["paraphrase_own"] - row["paraphrase_other"])
        assert row["nearest_other"]["task"] != "open_drawer"
        wrong = sum(r["paraphrase_margin"] <= 0 for r in report["tasks"].values())
        assert f"{wrong} of 34 validation instructions are nearer another task's training sentence" in result.output
        # the recording holds one task only: comparing with its annotations needs all 34
        result = CliRunner().invoke(cli, ["data", "language", "--language", "words-test", "--root", str(recorded)])
        assert result.exit_code != 0 and "annotate no window of" in result.output
    finally:
        registry.unregister_plugin(name)


def test_start_noise_varies_the_first_robot_pose(recorded, tmp_path):
    """--start-noise: the demonstration starts at a seeded tcp offset (<= CM cm), and the setting cannot be mixed."""
    noisy = tmp_path / "noisy"
    record_split(noisy, "training", scenes=("A",), per_task=1, tasks=["turn_on_led"], language=None, progress=False,
                 start_noise_cm=4.0)
    plain = CalvinDataset(recorded, "training").clip(CalvinDataset(recorded, "training").annotations[0])
    moved = CalvinDataset(noisy, "training").clip(CalvinDataset(noisy, "training").annotations[0])
    # the same seed draws the same layout, so the first tcp differs by the offset only (0 < |d| <= 4 cm + tolerance)
    offset = np.linalg.norm(moved.extras["robot_obs"][0, :3] - plain.extras["robot_obs"][0, :3])
    assert 0.0 < offset <= 0.041
    assert json.loads((noisy / "training" / "recording.json").read_text())["start_noise_cm"] == 4.0
    with pytest.raises(RecordingError, match="start noise 4 cm"):
        record_split(noisy, "training", scenes=("A",), per_task=2, tasks=["turn_on_led"], language=None, progress=False)
    assert 0.0 < np.linalg.norm(start_offset(np.random.default_rng(0), 4.0)) <= 0.04


def test_record_chains_writes_one_annotated_episode_per_chained_task(tmp_path):
    from visaflow_envs.calvin.recording import CHAIN_SEED_OFFSET, record_chains
    from visaflow_envs.calvin.sequences import get_sequences, is_valid_sequence

    tasks = ["open_drawer", "turn_on_led", "turn_off_led", "close_drawer"]
    options = {"static_size": 64, "gripper_camera": False, "segmentation": "on_demand"}  # the demo's env
    first = record_chains(tmp_path / "c", 2, tasks, 2, language=None, env_options=options, progress=False,
                          shard=(0, 2))
    assert first["chains"] == 1 and first["episodes"] == 2 and first["failed_attempts"] <= 2
    ds = CalvinDataset(tmp_path / "c", "training")
    assert len(ds) == 2 and {a.task for a in ds.annotations} <= set(tasks)
    a, b = ds.clip(ds.annotations[0]), ds.clip(ds.annotations[1])
    assert a.frames.shape[1:] == (64, 64, 3) and "rgb_gripper" not in a.extras
    assert a.segmentation.ids.shape == a.frames.shape[:3]  # recorded at every frame, on demand or not
    # the second task starts where the first ended: same robot pose and scene
    np.testing.assert_allclose(b.extras["robot_obs"][0], a.extras["robot_obs"][-1])
    np.testing.assert_allclose(b.extras["scene_obs"][0], a.extras["scene_obs"][-1])
    manifest = json.loads((tmp_path / "c" / "training" / "recording.json").read_text())
    assert [e["position"] for e in manifest["episodes"]] == [0, 1]
    state, seq = get_sequences(2, CHAIN_SEED_OFFSET, 2, tasks)[0]
    assert [e["task"] for e in manifest["episodes"]] == list(seq) and is_valid_sequence(state, seq)
    again = record_chains(tmp_path / "c", 2, tasks, 2, language=None, env_options=options, progress=False, shard=(0, 2))
    assert again["episodes"] == 2 and again["frames"] == first["frames"]  # resumed: nothing recorded twice
    with pytest.raises(RecordingError, match="other settings"):
        record_chains(tmp_path / "c", 3, tasks, 2, language=None, env_options=options, progress=False, shard=(0, 2))
