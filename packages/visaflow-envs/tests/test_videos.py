"""Hand-video generator: SthV2 layout and schema, PyAV and reader round trip, masks, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_envs.videos import TEMPLATES, fill_template, generate_videos

N = 6


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("hand_videos")
    summary = generate_videos(root, N, seed=3, val_fraction=0.34, frames=(24, 26), progress=False)
    assert summary["n"] == N and summary["rendered"] == N
    return root


def _entries(root):
    return json.loads((root / "train.json").read_text()) + json.loads((root / "validation.json").read_text())


def test_layout_and_sthv2_schema(out):
    train = json.loads((out / "train.json").read_text())
    val = json.loads((out / "validation.json").read_text())
    assert len(train) + len(val) == N and len(val) == round(N * 0.34)
    labels = json.loads((out / "labels.json").read_text())
    assert sorted(int(v) for v in labels.values()) == list(range(len(TEMPLATES)))
    ids = set()
    for e in train + val:
        assert set(e) == {"id", "label", "template", "placeholders"}
        assert e["id"].isdigit() and e["id"] not in ids
        ids.add(e["id"])
        assert e["label"] == fill_template(e["template"], e["placeholders"])
        assert e["template"].replace("[", "").replace("]", "") in labels
        assert (out / f"{e['id']}.webm").is_file() and (out / f"{e['id']}.seg.npz").is_file()
    assert len(list(out.glob("*.webm"))) == N


def test_plain_pyav_and_the_reader_read_it_back(out):
    import av
    from visaflow_core.datasets.sthv2 import SthV2Dataset

    for e in _entries(out):
        with av.open(str(out / f"{e['id']}.webm")) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.name in ("vp9", "libvpx-vp9")
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        with np.load(out / f"{e['id']}.seg.npz") as data:
            assert data["ids"].shape == (len(frames), 200, 200)
        assert 24 <= len(frames) <= 26 and frames[0].shape == (200, 200, 3)
        assert np.std(frames[0]) > 10  # a rendered scene, not a blank frame

    clips = {}
    for split in ("train", "validation"):
        ds = SthV2Dataset(out, split)
        clips.update({c.clip_id: c for c in ds.iter_clips()})
        assert ds.skipped == []
    assert len(clips) == N
    for e in _entries(out):
        clip = clips[e["id"]]
        assert clip.instruction == e["label"] and clip.domain == "human"
        assert clip.segmentation.ids.shape == clip.frames.shape[:3]
        assert set(clip.segmentation.names.values()) == {"hand", *e["placeholders"]}


def _centroids(mask):
    return np.array([np.argwhere(m).mean(0) for m in mask if m.sum() >= 20])


def test_hand_and_object_are_visible_and_move_in_every_clip(out):
    for e in _entries(out):
        with np.load(out / f"{e['id']}.seg.npz") as data:
            ids, names = data["ids"], json.loads(str(data["names"]))
        by_name = {v: int(k) for k, v in names.items()}
        for name in ("hand", e["placeholders"][0]):
            mask = ids == by_name[name]
            area = mask.reshape(len(ids), -1).sum(1)
            assert (area >= 20).mean() >= 0.5, f"clip {e['id']}: {name} hidden in most frames"
            seen = np.flatnonzero(area >= 20)
            first, last = mask[seen[0]], mask[seen[-1]]
            change = 1 - (first & last).sum() / (first | last).sum()
            shift = np.linalg.norm(_centroids(mask) - _centroids(mask)[0], axis=1).max()
            assert shift >= 3 or change >= 0.2, f"clip {e['id']} ({e['label']}): {name} does not move"


def test_hand_pixels_look_like_skin(out):
    from visaflow_core.video import read_video

    for e in _entries(out):
        video = read_video(out / f"{e['id']}.webm").astype(float)
        with np.load(out / f"{e['id']}.seg.npz") as data:
            hand = data["ids"] == 1
        # erode by one pixel so codec blur at the silhouette does not mix in the background
        core = hand & np.roll(hand, 1, 1) & np.roll(hand, -1, 1) & np.roll(hand, 1, 2) & np.roll(hand, -1, 2)
        rgb = video[core]
        assert len(rgb) > 50
        assert np.median(rgb[:, 0] - rgb[:, 2]) > 5, f"clip {e['id']}: hand pixels are not skin-toned"


def test_deterministic_and_resumable(out, tmp_path):
    again = generate_videos(tmp_path, 2, seed=3, val_fraction=0.34, frames=(24, 26), progress=False, workers=2)
    assert again["rendered"] == 2
    for clip_id in ("1", "2"):
        a, b = np.load(out / f"{clip_id}.seg.npz"), np.load(tmp_path / f"{clip_id}.seg.npz")
        assert np.array_equal(a["ids"], b["ids"]) and str(a["meta"]) == str(b["meta"])
    rerun = generate_videos(tmp_path, 2, seed=3, val_fraction=0.34, frames=(24, 26), progress=False)
    assert rerun["reused"] == 2 and rerun["rendered"] == 0
    other = generate_videos(tmp_path / "other", 1, seed=4, frames=(24, 26), progress=False)
    assert other["rendered"] == 1
    assert not np.array_equal(np.load(tmp_path / "other" / "1.seg.npz")["ids"], np.load(out / "1.seg.npz")["ids"])


def test_bad_arguments_are_explained(tmp_path):
    with pytest.raises(ValueError, match="n must be >= 1"):
        generate_videos(tmp_path, 0)
    with pytest.raises(ValueError, match="val_fraction"):
        generate_videos(tmp_path, 2, val_fraction=1.0)
    with pytest.raises(ValueError, match="clip length range"):
        generate_videos(tmp_path, 2, frames=(30, 20))
    with pytest.raises(ValueError, match="template"):
        fill_template("Putting [something] into [something]", ["cup"])
