"""CALVIN reader, split rule and packed format on a small folder in CALVIN's exact on-disk layout."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_core.datasets.calvin import (
    CalvinAnnotation,
    CalvinDataset,
    CalvinDatasetError,
    PackedCalvinDataset,
    pack_calvin,
    per_task_for_percent,
    select_split,
)

TASKS = ["open_drawer", "turn_on_led", "lift_red_block_table"]


def _write_split(split_dir, n_frames=60, windows=((0, 9), (5, 14), (20, 29), (30, 41), (42, 50), (51, 59)), seg=True):
    """Real CALVIN layout: per-frame npz, ep_start_end_ids.npy, lang_annotations/auto_lang_ann.npy (pickled dict);
    seg=True adds visaflow's sidecars (seg_static per frame, entities.json) and scene_info.npy."""
    rng = np.random.default_rng(0)
    split_dir.mkdir(parents=True)
    for i in range(n_frames):
        frame = {
            "rgb_static": rng.integers(0, 255, (200, 200, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8),
            "actions": rng.normal(size=7), "rel_actions": rng.uniform(-1, 1, 7),
            "robot_obs": rng.normal(size=15), "scene_obs": rng.normal(size=24),
            "depth_static": rng.random((200, 200)).astype(np.float32),
        }
        if seg:
            frame["seg_static"] = rng.integers(0, 4, (200, 200)).astype(np.int16)
        np.savez_compressed(split_dir / f"episode_{i:07d}.npz", **frame)
    np.save(split_dir / "ep_start_end_ids.npy", np.array([[0, 29], [30, n_frames - 1]]))
    tasks = [TASKS[i % len(TASKS)] for i in range(len(windows))]
    lang = {
        "language": {"ann": [f"do {t} ({i})" for i, t in enumerate(tasks)], "task": tasks,
                     "emb": rng.normal(size=(len(windows), 1, 384)).astype(np.float32)},
        "info": {"episodes": [], "indx": list(windows)},
    }
    (split_dir / "lang_annotations").mkdir()
    np.save(split_dir / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
    if seg:
        np.save(split_dir / "scene_info.npy", {"calvin_scene_A": [0, 29], "calvin_scene_B": [30, n_frames - 1]}, allow_pickle=True)
        (split_dir / "entities.json").write_text(json.dumps({"names": {"1": "gripper", "2": "red block", "3": "table"}}))
    return lang


@pytest.fixture(scope="module")
def calvin_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("calvin")
    _write_split(root / "training")
    _write_split(root / "validation", n_frames=30, windows=((0, 9), (10, 29)), seg=False)
    return root


def test_reader_annotations_and_clip_shapes(calvin_root):
    ds = CalvinDataset(calvin_root, "training")
    assert len(ds) == 6
    first = ds.annotations[0]
    assert (first.index, first.start, first.end, first.task, first.scene) == (0, 0, 9, "open_drawer", "A")
    assert ds.annotations[3].scene == "B"
    clip = ds.clip(ds.annotations[1])
    assert clip.clip_id == "training_0000005_0000014"
    assert clip.frames.shape == (10, 200, 200, 3) and clip.frames.dtype == np.uint8
    assert clip.instruction == "do turn_on_led (1)" and clip.task == "turn_on_led" and clip.domain == "robot"
    shapes = {k: v.shape for k, v in clip.extras.items()}
    assert shapes == {"actions": (10, 7), "rel_actions": (10, 7), "robot_obs": (10, 15), "scene_obs": (10, 24), "rgb_gripper": (10, 84, 84, 3)}
    # frames come from the npz files of the window, in order
    with np.load(calvin_root / "training" / "episode_0000005.npz") as f:
        np.testing.assert_array_equal(clip.frames[0], f["rgb_static"])
        np.testing.assert_array_equal(clip.extras["rel_actions"][0], f["rel_actions"])
    assert clip.segmentation is not None and clip.segmentation.ids.shape == (10, 200, 200)
    assert clip.segmentation.frame(0).mask("red block").shape == (200, 200)
    assert clip.meta["lang_emb"].shape == (384,)


def test_reader_without_sidecar_has_no_segmentation(calvin_root):
    ds = CalvinDataset(calvin_root, "validation")
    clip = ds.clip(ds.annotations[1])
    assert clip.segmentation is None and len(clip.frames) == 20 and clip.meta["scene"] is None


def test_missing_split_and_lang_give_clear_errors(tmp_path, calvin_root):
    with pytest.raises(CalvinDatasetError, match="is not a folder"):
        CalvinDataset(calvin_root, "test")
    (tmp_path / "training").mkdir()
    with pytest.raises(CalvinDatasetError, match="auto_lang_ann.npy"):
        CalvinDataset(tmp_path, "training")


def test_split_rule_first_k_per_task():
    anns = [CalvinAnnotation(i, 10 * i, 10 * i + 9, f"task{i % 3}", "x") for i in range(12)]
    chosen = select_split(anns, per_task=2)
    assert [a.index for a in chosen] == [0, 1, 2, 3, 4, 5]
    assert select_split(anns) == anns
    # CALVIN ABC's 17870 annotations over 34 tasks: 5% -> 26, 10% -> 52 (1768 in all), 50% -> 262, 100% -> all
    assert [per_task_for_percent(p) for p in (5, 10, 50, 100)] == [26, 52, 262, None]
    assert 34 * per_task_for_percent(10) == 1768
    with pytest.raises(ValueError, match="percent"):
        per_task_for_percent(0)
    with pytest.raises(ValueError, match="not both"):
        select_split(anns, percent=10, per_task=2)


def test_iter_clips_applies_the_split(calvin_root):
    ds = CalvinDataset(calvin_root, "training")
    clips = list(ds.iter_clips(per_task=1))
    assert [c.task for c in clips] == TASKS
    assert len(list(ds.iter_clips(percent=100))) == 6


def test_packed_reader_returns_the_npz_windows(calvin_root, tmp_path):
    calls = []
    out = pack_calvin(calvin_root, tmp_path / "packed", "training", shard_frames=25, progress=calls.append)
    assert len(calls) == 6 and len(list((out / "shards").glob("*.safetensors"))) >= 2
    npz, packed = CalvinDataset(calvin_root, "training"), PackedCalvinDataset(tmp_path / "packed", "training")
    assert packed.annotations == npz.annotations
    np.testing.assert_array_equal(packed.embeddings, npz.embeddings)
    for ann in npz.annotations:
        a, b = npz.clip(ann), packed.clip(ann)
        assert a.clip_id == b.clip_id and a.instruction == b.instruction and a.task == b.task
        np.testing.assert_array_equal(a.frames, b.frames)
        assert a.extras.keys() == b.extras.keys()
        for key in a.extras:
            np.testing.assert_array_equal(a.extras[key], b.extras[key])
            assert a.extras[key].dtype == b.extras[key].dtype
        np.testing.assert_array_equal(a.segmentation.ids, b.segmentation.ids)
        assert a.segmentation.names == b.segmentation.names
        assert a.meta["instructions"] == b.meta["instructions"]


def test_instructions_are_every_paraphrase_of_the_task(calvin_root, tmp_path):
    """Without the sidecar: the task's distinct annotations in the split, sorted, the clip's own among them."""
    ds = CalvinDataset(calvin_root, "training")
    for ann in ds.annotations:
        instructions = ds.clip(ann).meta["instructions"]
        assert instructions == sorted({a.instruction for a in ds.annotations if a.task == ann.task})
        assert ann.instruction in instructions and len(instructions) == 2
    # with the sidecar: its list per task, plus an annotation it lacks; tasks it lacks fall back
    _write_split(tmp_path / "training", n_frames=30, windows=((0, 9), (10, 19), (20, 29)))
    sidecar = {"open_drawer": ["open the drawer", "pull the drawer"], "stack_block": ["stack the blocks"]}
    (tmp_path / "training" / "lang_annotations" / "paraphrases.json").write_text(json.dumps(sidecar))
    ds = CalvinDataset(tmp_path, "training")
    first, second = ds.annotations[:2]
    assert ds.clip(first).meta["instructions"] == ["do open_drawer (0)", "open the drawer", "pull the drawer"]
    assert ds.clip(second).meta["instructions"] == ["do turn_on_led (1)"]
    assert ds.paraphrases["stack_block"] == ["stack the blocks"]
    # a packed subset keeps the whole split's table
    pack_calvin(tmp_path, tmp_path / "p", "training", per_task=1)
    assert PackedCalvinDataset(tmp_path / "p", "training").paraphrases == ds.paraphrases
    (tmp_path / "training" / "lang_annotations" / "paraphrases.json").write_text(json.dumps({"open_drawer": []}))
    with pytest.raises(CalvinDatasetError, match="non-empty list"):
        CalvinDataset(tmp_path, "training")


def test_packed_subset_and_errors(calvin_root, tmp_path):
    pack_calvin(calvin_root, tmp_path / "p", "training", per_task=1)
    packed = PackedCalvinDataset(tmp_path / "p", "training")
    assert [a.task for a in packed.annotations] == TASKS
    assert packed.clip(packed.annotations[0]).meta["instructions"] == ["do open_drawer (0)", "do open_drawer (3)"]
    missing = CalvinDataset(calvin_root, "training").annotations[5]
    with pytest.raises(CalvinDatasetError, match="was not packed"):
        packed.load_window(missing)
    with pytest.raises(CalvinDatasetError, match="visaflow data pack"):
        PackedCalvinDataset(tmp_path / "nothing", "training")


def test_scene_info_with_several_ranges_per_scene(tmp_path):
    _write_split(tmp_path / "training", n_frames=30, windows=((0, 9), (10, 19), (20, 29)))
    np.save(tmp_path / "training" / "scene_info.npy", {"calvin_scene_A": [[0, 9], [20, 29]], "calvin_scene_B": [10, 19]},
            allow_pickle=True)
    assert [a.scene for a in CalvinDataset(tmp_path, "training").annotations] == ["A", "B", "A"]


def test_a_wrong_shaped_or_corrupt_frame_names_the_file(tmp_path):
    _write_split(tmp_path / "training", n_frames=30, windows=((0, 9), (10, 19)), seg=False)
    ds = CalvinDataset(tmp_path, "training")
    bad = tmp_path / "training" / "episode_0000004.npz"
    with np.load(bad) as data:
        frame = {k: data[k] for k in data.files}
    np.savez_compressed(bad, **{**frame, "rgb_static": frame["rgb_static"][:100]})  # (100, 200, 3)
    with pytest.raises(CalvinDatasetError, match=r"episode_0000004.npz: rgb_static has shape \(100, 200, 3\)"):
        ds.clip(ds.annotations[0])
    bad.write_bytes(bad.read_bytes()[:500])  # truncated by a crash or a copy
    with pytest.raises(CalvinDatasetError, match="episode_0000004.npz is not a readable npz"):
        ds.clip(ds.annotations[0])
    assert ds.clip(ds.annotations[1]).frames.shape == (10, 200, 200, 3)  # the other windows still read
