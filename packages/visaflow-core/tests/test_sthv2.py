"""SthV2 reader on a small on-disk dataset in the layout SthV2 ships (written here with PyAV)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from visaflow_core.datasets.sthv2 import SthV2Dataset, SthV2Error, debracket
from visaflow_core.video import write_video

TEMPLATES = ["Pushing [something] from left to right", "Putting [something] into [something]"]


def _video(t: int, h: int = 48, w: int = 64) -> np.ndarray:
    """A bright square moving right over a gradient: uint8 (T, H, W, 3)."""
    frames = np.tile(np.linspace(0, 120, w, dtype=np.uint8)[None, None, :, None], (t, h, 1, 3))
    for i in range(t):
        frames[i, 10:26, 4 + 2 * i: 20 + 2 * i] = 250
    return frames


def _write(root, labels_dir=".", video_dir=".", sidecar=True):
    (root / labels_dir).mkdir(parents=True, exist_ok=True)
    (root / video_dir).mkdir(parents=True, exist_ok=True)
    entries = [
        {"id": "11", "label": "Pushing cup from left to right", "template": TEMPLATES[0], "placeholders": ["cup"]},
        {"id": "12", "label": "Putting pen into mug", "template": TEMPLATES[1], "placeholders": ["pen", "mug"]},
        {"id": "13", "label": "Pushing box from left to right", "template": TEMPLATES[0], "placeholders": ["box"]},
        {"id": "14", "label": "Pushing ball from left to right", "template": TEMPLATES[0], "placeholders": ["ball"]},
    ]
    (root / labels_dir / "train.json").write_text(json.dumps(entries))
    (root / labels_dir / "validation.json").write_text(json.dumps(entries[:1]))
    (root / labels_dir / "labels.json").write_text(json.dumps({debracket(t): str(i) for i, t in enumerate(TEMPLATES)}))
    write_video(root / video_dir / "11.webm", _video(12), fps=12)
    write_video(root / video_dir / "12.webm", _video(10), fps=12)
    (root / video_dir / "13.webm").write_bytes(b"\x1aE\xdf\xa3 this is not a webm" * 20)  # corrupt
    # 14.webm is missing
    if sidecar:
        ids = np.zeros((12, 48, 64), np.int16)
        ids[:, 30:40, 0:10] = 1
        for i in range(12):
            ids[i, 10:26, 4 + 2 * i: 20 + 2 * i] = 2
        np.savez_compressed(root / video_dir / "11.seg.npz", ids=ids, names=np.array(json.dumps({"1": "hand", "2": "cup"})))
    return entries


def test_entries_labels_and_lazy_clip(tmp_path):
    entries = _write(tmp_path)
    ds = SthV2Dataset(tmp_path, "train")
    assert len(ds) == 4 and [e.id for e in ds.entries] == [e["id"] for e in entries]
    assert ds.entries[1].placeholders == ("pen", "mug") and ds.entries[1].class_index == 1
    clip = ds.clip(ds.entries[0])
    assert clip.frames.shape == (12, 48, 64, 3) and clip.frames.dtype == np.uint8
    assert clip.instruction == "Pushing cup from left to right" and clip.domain == "human"
    assert clip.task == TEMPLATES[0] and clip.meta["class_index"] == 0
    assert clip.segmentation.ids.shape == (12, 48, 64)
    cup = clip.segmentation.mask("cup")
    # the mask follows the bright square that the video shows
    assert clip.frames[5][cup[5]].mean() > 200 and cup[0].sum() > 100
    assert ds.clip("12").segmentation is None and len(SthV2Dataset(tmp_path, "validation")) == 1


def test_stride_max_frames_and_resize_apply_to_masks(tmp_path):
    _write(tmp_path)
    ds = SthV2Dataset(tmp_path, "train", stride=2, max_frames=4, size=(24, 32))
    clip = ds.clip("11")
    assert clip.frames.shape == (4, 24, 32, 3)
    assert clip.segmentation.ids.shape == (4, 24, 32)
    # frame 3 after stride 2 is source frame 6: the square starts at x = 16 px, i.e. 8 px after resizing
    cols = np.flatnonzero(clip.segmentation.mask("cup")[3].any(0))
    assert cols.min() == 8
    assert SthV2Dataset(tmp_path, "train", size=16).clip("12").frames.shape == (10, 16, 16, 3)


def test_iter_clips_skips_missing_and_corrupt_with_a_warning(tmp_path):
    _write(tmp_path)
    ds = SthV2Dataset(tmp_path, "train")
    with pytest.warns(RuntimeWarning, match="skipped 2 of 4 clips"):
        clips = list(ds.iter_clips())
    assert [c.clip_id for c in clips] == ["11", "12"]
    reasons = dict(ds.skipped)
    assert reasons["13"].startswith("corrupt") and reasons["14"].startswith("missing")


def test_shipped_folder_layout(tmp_path):
    _write(tmp_path, labels_dir="labels", video_dir="20bn-something-something-v2", sidecar=False)
    ds = SthV2Dataset(tmp_path, "train")
    assert ds.video_dir.name == "20bn-something-something-v2"
    assert ds.clip("11").frames.shape[0] == 12


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        SthV2Dataset(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no train.json"):
        SthV2Dataset(tmp_path)
    with pytest.raises(ValueError, match="split must be one of"):
        SthV2Dataset(tmp_path, "test")
    (tmp_path / "train.json").write_text(json.dumps([{"id": "1", "label": "x"}]))
    with pytest.raises(SthV2Error, match="lacks"):
        SthV2Dataset(tmp_path)
    _write(tmp_path)
    (tmp_path / "11.seg.npz").write_bytes(b"broken")
    with pytest.raises(SthV2Error, match="unreadable mask sidecar"):
        SthV2Dataset(tmp_path).clip("11")
    with pytest.raises(KeyError, match="not in train.json"):
        SthV2Dataset(tmp_path).clip("999")
