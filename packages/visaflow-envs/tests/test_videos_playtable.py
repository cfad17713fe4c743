"""Playtable hand videos: SthV2 layout read back, template labels, hand + object masks, no robot, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_envs.videos import TEMPLATES, fill_template, generate_videos
from visaflow_envs.videos.playtable import (
    DEFAULT_TASKS,
    TASK_LABELS,
    TEMPLATE_ORDER,
    entity_names,
    hide_robot,
)

N, SIZE = 3, 64


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("playtable_videos")
    summary = generate_videos(root, N, seed=2, val_fraction=0.34, size=(SIZE, SIZE), kind="playtable", progress=False)
    assert summary["rendered"] == N and summary["kind"] == "playtable" and summary["fps"] == 30.0
    return root


def _entries(root):
    return json.loads((root / "train.json").read_text()) + json.loads((root / "validation.json").read_text())


def _sidecar(root, clip_id):
    with np.load(root / f"{clip_id}.seg.npz") as data:
        return data["ids"], {int(k): v for k, v in json.loads(str(data["names"])).items()}, json.loads(str(data["meta"]))


def test_labels_are_the_tasks_sthv2_templates(out):
    labels = json.loads((out / "labels.json").read_text())
    assert list(labels) == [t.replace("[", "").replace("]", "") for t in TEMPLATE_ORDER]
    assert list(labels)[: len(TEMPLATES)] == [t.replace("[", "").replace("]", "") for t in TEMPLATES]
    for e in _entries(out):
        assert set(e) == {"id", "label", "template", "placeholders", "task"} and e["task"] in DEFAULT_TASKS
        template, placeholders = TASK_LABELS[e["task"]]
        assert e["template"] == template and e["placeholders"] == list(placeholders)
        assert e["label"] == fill_template(template, e["placeholders"])


def test_the_sthv2_reader_reads_clips_and_masks(out):
    from visaflow_core.datasets.sthv2 import SthV2Dataset
    from visaflow_core.video import video_info

    clips = {}
    for split in ("train", "validation"):
        ds = SthV2Dataset(out, split)
        clips.update({c.clip_id: c for c in ds.iter_clips()})
        assert ds.skipped == []
    assert len(clips) == N
    for e in _entries(out):
        clip = clips[e["id"]]
        assert clip.instruction == e["label"] and clip.domain == "human"
        assert clip.frames.shape[1:] == (SIZE, SIZE, 3) and 10 <= len(clip.frames) <= 120
        assert clip.segmentation.ids.shape == clip.frames.shape[:3]
        assert set(clip.segmentation.names.values()) == {"hand", *entity_names(e["placeholders"])}
        assert round(video_info(out / f"{e['id']}.webm")["fps"]) == 30


def test_masks_show_the_hand_and_the_task_object_and_no_robot(out):
    for e in _entries(out):
        ids, names, meta = _sidecar(out, e["id"])
        assert names[1] == "hand" and names[2] == entity_names(e["placeholders"])[0]
        assert (ids == 1).reshape(len(ids), -1).sum(1).min() > 0, f"clip {e['id']}: hand missing in a frame"
        assert (ids == 2).any(axis=(1, 2)).mean() > 0.5, f"clip {e['id']}: {names[2]} hidden in most frames"
        assert meta["robot_pixels"] == 0 and meta["entry"] == e


def test_transparent_robot_is_neither_drawn_nor_segmented():
    import pybullet as p
    from visaflow_envs.playtable.env import PlaytableEnv

    env = PlaytableEnv(render=True, gripper_camera=False, static_size=SIZE)
    try:
        env.reset(seed=0)

        def robot_pixels():
            _, _, _, _, seg = p.getCameraImage(SIZE, SIZE, *_static_matrices(p), renderer=p.ER_TINY_RENDERER,
                                               flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                                               physicsClientId=env._cid)
            seg = np.asarray(seg).reshape(SIZE, SIZE)
            return int(((seg >= 0) & ((seg & 0xFFFFFF) == env.robot)).sum())

        before = robot_pixels()
        rgb_before = env.render_static(segmentation=False)["rgb_static"]
        hide_robot(env)
        assert before > 50 and robot_pixels() == 0
        assert (env.render_static(segmentation=False)["rgb_static"] != rgb_before).any(axis=-1).sum() > 50
    finally:
        env.close()


def _static_matrices(p):
    from visaflow_envs.playtable.env import STATIC_CAMERA as cam

    return (p.computeViewMatrix(cam["eye"], cam["target"], cam["up"]),
            p.computeProjectionMatrixFOV(cam["fov"], 1.0, cam["near"], cam["far"]))


def test_block_tasks_name_the_moved_block(tmp_path):
    generate_videos(tmp_path, 1, seed=0, size=(SIZE, SIZE), kind="playtable", tasks=["place_in_drawer"], progress=False)
    (e,) = _entries(tmp_path)
    ids, names, meta = _sidecar(tmp_path, e["id"])
    assert e["template"] == "Putting [something] into [something]" and e["placeholders"][1] == "drawer"
    assert e["placeholders"][0] in ("red block", "blue block", "pink block") and names[2] == e["placeholders"][0]
    assert meta["prefix"] and (ids == 2).any()


def test_deterministic_across_workers_and_resumable(out, tmp_path):
    again = generate_videos(tmp_path, 2, seed=2, val_fraction=0.34, size=(SIZE, SIZE), kind="playtable",
                            progress=False, workers=2)
    assert again["rendered"] == 2
    for clip_id in ("1", "2"):
        a, b = np.load(out / f"{clip_id}.seg.npz"), np.load(tmp_path / f"{clip_id}.seg.npz")
        assert np.array_equal(a["ids"], b["ids"]) and str(a["meta"]) == str(b["meta"])
    rerun = generate_videos(tmp_path, 2, seed=2, val_fraction=0.34, size=(SIZE, SIZE), kind="playtable",
                            progress=False)
    assert rerun["reused"] == 2 and rerun["rendered"] == 0


def test_bad_arguments_are_explained(tmp_path):
    with pytest.raises(ValueError, match="unknown"):
        generate_videos(tmp_path, 1, kind="playtable", tasks=["open_the_fridge"])
    with pytest.raises(ValueError, match="stride and max_frames"):
        generate_videos(tmp_path, 1, kind="playtable", fps=12.0)
    with pytest.raises(ValueError, match="options of kind 'playtable'"):
        generate_videos(tmp_path, 1, stride=2)
    with pytest.raises(ValueError, match="kind must be"):
        generate_videos(tmp_path, 1, kind="robot")
