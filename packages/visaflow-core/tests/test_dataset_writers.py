"""The format writers beside their readers: what write_* puts on disk, SthV2Dataset / CalvinDataset read back."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_core.datasets import calvin, sthv2
from visaflow_core.video import write_video

TEMPLATES = ["Pushing [something] from left to right", "Putting [something] into [something]"]


def test_sthv2_index_and_sidecar_round_trip(tmp_path):
    entries = [
        {"id": "1", "label": "Pushing cup from left to right", "template": TEMPLATES[0], "placeholders": ["cup"]},
        {"id": "2", "label": "Putting pen into mug", "template": TEMPLATES[1], "placeholders": ["pen", "mug"]},
    ]
    sthv2.write_index(tmp_path, {"train": entries[:1], "validation": entries[1:]}, TEMPLATES)
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 3, (6, 32, 40)).astype(np.int16)
    for entry in entries:
        video = tmp_path / f"{entry['id']}.webm"
        write_video(video, rng.integers(0, 255, (6, 32, 40, 3), dtype=np.uint8), fps=12)
        sthv2.write_sidecar(sthv2.sidecar_path(video), ids, {1: "hand", 2: entry["placeholders"][0]}, meta={"seed": 0})
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "1.seg.npz", "1.webm", "2.seg.npz", "2.webm", "labels.json", "train.json", "validation.json"]

    train, val = sthv2.SthV2Dataset(tmp_path, "train"), sthv2.SthV2Dataset(tmp_path, "validation")
    assert [(e.id, e.label, e.template, list(e.placeholders)) for e in train.entries + val.entries] == [
        (e["id"], e["label"], e["template"], e["placeholders"]) for e in entries]
    assert [e.class_index for e in train.entries + val.entries] == [0, 1]
    clip = val.clip("2")
    assert clip.frames.shape == (6, 32, 40, 3)
    assert np.array_equal(clip.segmentation.ids, ids) and clip.segmentation.names == {1: "hand", 2: "pen"}
    with np.load(tmp_path / "2.seg.npz") as data:
        assert json.loads(str(data["meta"])) == {"seed": 0}


def test_sthv2_write_index_rejects_an_unknown_split(tmp_path):
    with pytest.raises(ValueError, match="'test'"):
        sthv2.write_index(tmp_path, {"test": []}, TEMPLATES)


def _frame(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {"rgb_static": rng.integers(0, 255, (200, 200, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8),
            "actions": rng.normal(size=7), "rel_actions": rng.uniform(-1, 1, 7),
            "robot_obs": rng.normal(size=15), "scene_obs": rng.normal(size=24),
            "seg_static": rng.integers(0, 3, (200, 200)).astype(np.int16)}


def test_calvin_writers_round_trip(tmp_path):
    split = tmp_path / "training"
    split.mkdir()
    rng = np.random.default_rng(0)
    frames = [_frame(rng) for _ in range(12)]
    for i, frame in enumerate(frames):
        calvin.write_frame(split, i, frame)
    # three episodes: A 0-3, B 4-7, A again 8-11 (a resumed run going back to a scene)
    episodes = [("A", 0, 3), ("B", 4, 7), ("A", 8, 11)]
    calvin.write_episode_ids(split, [[a, b] for _, a, b in episodes])
    calvin.write_scene_info(split, episodes)
    emb = rng.normal(size=(3, 1, 384)).astype(np.float32)
    calvin.write_language_annotations(split, ["open the drawer", "turn on the led", "pull the drawer"],
                                      ["open_drawer", "turn_on_led", "open_drawer"], emb, [(1, 3), (4, 7), (9, 11)])
    calvin.write_paraphrases(split, {"open_drawer": ["open the drawer", "pull the drawer", "go open the drawer"]})
    calvin.write_entity_names(split, {1: "gripper", 2: "drawer"})
    assert not list(split.rglob("*.tmp"))

    ds = calvin.CalvinDataset(tmp_path, "training")
    assert np.array_equal(ds.episodes, [[0, 3], [4, 7], [8, 11]])
    assert [(a.start, a.end, a.task, a.instruction, a.scene) for a in ds.annotations] == [
        (1, 3, "open_drawer", "open the drawer", "A"), (4, 7, "turn_on_led", "turn on the led", "B"),
        (9, 11, "open_drawer", "pull the drawer", "A")]
    assert np.array_equal(ds.embeddings, emb.reshape(3, -1))
    clip = ds.clip(ds.annotations[2])
    for key in ("actions", "rel_actions", "robot_obs", "scene_obs", "rgb_gripper"):
        assert np.array_equal(clip.extras[key], np.stack([f[key] for f in frames[9:12]])), key
    assert np.array_equal(clip.frames, np.stack([f["rgb_static"] for f in frames[9:12]]))
    assert clip.segmentation.names == {1: "gripper", 2: "drawer"}
    assert clip.meta["instructions"] == ["go open the drawer", "open the drawer", "pull the drawer"]
    assert ds.instructions(ds.annotations[1]) == ["turn on the led"]  # no sidecar entry: its own annotation


def test_calvin_scene_info_is_calvins_form_for_contiguous_scenes(tmp_path):
    calvin.write_scene_info(tmp_path, [("A", 0, 3), ("A", 4, 9), ("B", 10, 12)])
    info = np.load(tmp_path / "scene_info.npy", allow_pickle=True).item()
    assert info == {"calvin_scene_A": [0, 9], "calvin_scene_B": [10, 12]}
