"""LeRobotDataset v3.0 export / import of CALVIN-layout splits: the schema LeRobot reads, and the round trip.

Images go through H.264 (yuv444p, crf 0) and come back within the RGB <-> YUV rounding (<= 2 levels here,
measured 1); every other array and every side file of the split comes back exactly.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from visaflow_core.datasets.calvin import CalvinDataset
from visaflow_core.datasets.lerobot import export_lerobot, import_lerobot

EPISODES = [(100, 111), (112, 120)]  # CALVIN frame ids need not start at 0
WINDOWS = [(100, 107), (104, 111), (115, 120)]  # overlapping, and frames 112..114 are unannotated


def _image(rng, size, t):
    """A smooth picture with a moving square and a little noise (like a rendered frame)."""
    y, x = np.mgrid[0:size, 0:size]
    img = np.stack([x * 255 // size, y * 255 // size, np.full_like(x, 90)], -1)
    img[t % (size // 2): t % (size // 2) + size // 4, size // 3: size // 2] = (200, 30, 40)
    return np.clip(img + rng.integers(-3, 4, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def calvin_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("calvin")
    split = root / "training"
    (split / "lang_annotations").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for t, f in enumerate(range(EPISODES[0][0], EPISODES[-1][1] + 1)):
        np.savez_compressed(split / f"episode_{f:07d}.npz", rgb_static=_image(rng, 64, t), rgb_gripper=_image(rng, 32, t),
                            actions=rng.normal(size=7), rel_actions=rng.uniform(-1, 1, 7), robot_obs=rng.normal(size=15),
                            scene_obs=rng.normal(size=24), seg_static=rng.integers(0, 5, (64, 64)).astype(np.int16),
                            depth_static=rng.random((64, 64)).astype(np.float32))
    np.save(split / "ep_start_end_ids.npy", np.array(EPISODES))
    lang = {"language": {"ann": ["open the drawer", "push the button", "open the drawer"],
                         "task": ["open_drawer", "turn_on_led", "open_drawer"],
                         "emb": rng.normal(size=(3, 1, 8)).astype(np.float32)},
            "info": {"indx": WINDOWS, "episodes": []}}
    np.save(split / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
    (split / "entities.json").write_text(json.dumps({"names": {"1": "gripper"}}))
    return root


@pytest.fixture(scope="module")
def exported(calvin_split, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    return out, export_lerobot(calvin_split, out)


def test_export_writes_lerobots_v3_layout(exported):
    out, summary = exported
    assert summary["episodes"] == 2 and summary["frames"] == 21
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and info["total_frames"] == 21
    assert info["splits"] == {"train": "0:2"} and info["total_tasks"] == 3  # two instructions and '' (unannotated)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    ft = info["features"]
    assert ft["observation.images.rgb_static"]["dtype"] == "video" and ft["observation.images.rgb_static"]["shape"] == [64, 64, 3]
    assert ft["observation.images.rgb_gripper"]["info"]["video.codec"] == "h264"
    assert ft["observation.state"] == {"dtype": "float64", "shape": [15], "names": ft["observation.state"]["names"]}
    assert len(ft["observation.state"]["names"]) == 15 and ft["action"]["names"][-1] == "gripper"
    assert ft["calvin.seg_static"]["shape"] == [64, 64] and ft["calvin.actions"]["dtype"] == "float64"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(ft)

    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert set(data.column_names) == {k for k, v in ft.items() if v["dtype"] != "video"}
    state = data.schema.field("observation.state").type
    assert pa.types.is_fixed_size_list(state) and state.list_size == 15 and state.value_type == pa.float64()
    assert data.column("index").to_pylist() == list(range(21))
    assert data.column("timestamp").to_pylist()[12:14] == [0.0, pytest.approx(1 / 30)]
    assert json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]["calvin.seg_static"]["_type"] == "Array2D"

    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"], e["length"]) for e in episodes] == [(0, 12, 12), (12, 21, 9)]
    second = episodes[1]
    assert second["videos/observation.images.rgb_static/from_timestamp"] == pytest.approx(12 / 30)
    assert second["videos/observation.images.rgb_static/to_timestamp"] == pytest.approx(21 / 30)
    assert set(second["tasks"]) == {"", "open the drawer"} and len(second["stats/observation.state/mean"]) == 15

    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == ["open the drawer", "push the button", ""]
    # frames 104..107 lie in two windows: the first one's instruction; 112..114 in none
    assert data.column("task_index").to_pylist()[:12] == [0] * 8 + [1] * 4
    assert data.column("task_index").to_pylist()[12:15] == [2] * 3

    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert np.load(out / "meta" / "calvin" / "ep_start_end_ids.npy").tolist() == [list(e) for e in EPISODES]
    assert set(stats["observation.state"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert np.array(stats["observation.images.rgb_static"]["mean"]).shape == (3, 1, 1) and stats["action"]["count"] == [21]


def test_export_import_round_trip(calvin_split, exported, tmp_path):
    out, _ = exported
    summary = import_lerobot(out, tmp_path / "back")
    assert summary == {"episodes": 2, "frames": 21, "sidecar": True, "path": str(tmp_path / "back" / "training")}
    source, back = calvin_split / "training", tmp_path / "back" / "training"
    files = sorted(p.relative_to(source) for p in source.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(back) for p in back.rglob("*") if p.is_file())
    for name in files:
        if name.suffix != ".npz":
            assert (source / name).read_bytes() == (back / name).read_bytes(), name
            continue
        a, b = np.load(source / name), np.load(back / name)
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, (name, key)
            if key.startswith("rgb_"):
                assert np.abs(a[key].astype(int) - b[key].astype(int)).max() <= 2, (name, key)
            else:
                assert np.array_equal(a[key], b[key]), (name, key)
    assert [c.clip_id for c in CalvinDataset(tmp_path / "back").iter_clips()] == [c.clip_id for c in CalvinDataset(calvin_split).iter_clips()]


def test_import_without_the_calvin_files_derives_ids_and_windows(exported, tmp_path):
    import shutil

    out, _ = exported
    foreign = tmp_path / "foreign"
    shutil.copytree(out, foreign, ignore=shutil.ignore_patterns("calvin"))
    import_lerobot(foreign, tmp_path / "back")
    ds = CalvinDataset(tmp_path / "back")
    assert ds.episodes.tolist() == [[0, 11], [12, 20]]
    # one window per run of one task within an episode ('' is no window)
    assert [(a.start, a.end, a.instruction) for a in ds.annotations] == [
        (0, 7, "open the drawer"), (8, 11, "push the button"), (15, 20, "open the drawer")]
    frame = ds.load_frame(13)
    assert frame["robot_obs"].shape == (15,) and frame["rgb_static"].shape == (64, 64, 3)


def test_export_refuses_a_split_without_episodes_and_a_full_folder(calvin_split, exported, tmp_path):
    from visaflow_core.datasets.calvin import CalvinDatasetError

    with pytest.raises(FileExistsError, match="not empty"):
        export_lerobot(calvin_split, exported[0])
    bare = tmp_path / "bare" / "training"
    bare.mkdir(parents=True)
    (bare / "lang_annotations").mkdir()
    np.save(bare / "lang_annotations" / "auto_lang_ann.npy",
            {"language": {"ann": [], "task": []}, "info": {"indx": []}}, allow_pickle=True)
    with pytest.raises(CalvinDatasetError, match="ep_start_end_ids"):
        export_lerobot(tmp_path / "bare", tmp_path / "x")


def test_files_roll_over_at_the_size_limits(calvin_split, tmp_path, monkeypatch):
    from visaflow_core.datasets import lerobot

    monkeypatch.setattr(lerobot, "DATA_FILE_MB", 1e-6)
    monkeypatch.setattr(lerobot, "VIDEO_FILE_MB", 1e-6)
    export_lerobot(calvin_split, tmp_path / "ds")
    assert sorted(p.name for p in (tmp_path / "ds" / "data" / "chunk-000").iterdir()) == ["file-000.parquet", "file-001.parquet"]
    second = pq.read_table(tmp_path / "ds" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()[1]
    assert second["data/file_index"] == second["videos/observation.images.rgb_static/file_index"] == 1
    assert second["videos/observation.images.rgb_static/from_timestamp"] == 0.0
    import_lerobot(tmp_path / "ds", tmp_path / "back")
    for f in (111, 112, 120):
        a = np.load(calvin_split / "training" / f"episode_{f:07d}.npz")
        b = np.load(tmp_path / "back" / "training" / f"episode_{f:07d}.npz")
        assert np.array_equal(a["robot_obs"], b["robot_obs"]) and np.abs(a["rgb_static"].astype(int) - b["rgb_static"]).max() <= 2
