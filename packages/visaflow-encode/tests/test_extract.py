"""`extract` / `visaflow extract`: feature-store shapes, resume, kill -9 midway, the Ray engine."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from visaflow_core.featurestore import FeatureStore, FeatureStoreError
from visaflow_encode.extract import extract


def spec(weights, tracker="lk", **kw):
    return {"grounder": "sim", "segmenter": "sim", "tracker": tracker, "encoder": "mae",
            "encoder_options": {"weights": str(weights), "bf16": False}, "radius": 3.0, "alpha": 1.0,
            "num_points": 32, **kw}


def store_files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.iterdir()) if not p.name.startswith(".")}


@pytest.fixture
def clips(calvin_dir, plugin):
    from visaflow_core.datasets.calvin import CalvinDataset

    plugin("grounder", "sim"), plugin("tracker", "lk")
    return list(CalvinDataset(calvin_dir, "training").iter_clips())


def test_extract_writes_documented_shapes_and_resumes(tmp_path, clips, tiny_mae):
    out = tmp_path / "feats"
    summary = extract(clips, out, spec(tiny_mae), clips_per_shard=3, progress=False)
    assert summary["written"] == 4 and summary["skipped"] == 0
    store = FeatureStore(out)
    assert store.clip_ids == [c.clip_id for c in clips]
    assert store.meta["n_tokens"] == 17 and store.meta["D"] == 32 and store.meta["z_dtype"] == "float16"
    assert store.meta["radius"] == 3.0 and store.meta["spec"]["tracker"] == "lk"
    arrays = store.load(clips[0].clip_id)
    assert arrays["z"].shape == (8, 17, 32) and arrays["z"].dtype == np.float32
    assert store.load(clips[0].clip_id, upcast=False)["z"].dtype == np.float16
    assert arrays["points"].shape == (8, 32, 2) and arrays["visible"].shape == (8, 32)
    assert np.array_equal(arrays["actions"], clips[0].extras["actions"])
    assert set(arrays) == {"z", "points", "visible", "actions", "rel_actions", "robot_obs", "scene_obs"}  # no images
    info = store.info(clips[1].clip_id)
    assert info["instruction"] == "push the blue block to the left" and info["task"] == "push_blue_block_left"
    assert info["entities"] == ["gripper", "blue block"] and info["domain"] == "robot" and info["length"] == 8
    # the task's paraphrases (here its only annotation), for sampling one per training window
    assert info["instructions"] == ["push the blue block to the left"] and "instructions" not in info["meta"]
    before = store_files(out)
    again = extract(clips, out, spec(tiny_mae), clips_per_shard=3, progress=False)
    assert again["written"] == 0 and again["skipped"] == 4 and store_files(out) == before
    with pytest.raises(FeatureStoreError, match="radius"):
        extract(clips, out, spec(tiny_mae, radius=5.0), clips_per_shard=3, progress=False)


def test_extract_gripper_stream(tmp_path, clips, tiny_mae):
    extract(clips[:2], tmp_path / "feats", spec(tiny_mae, gripper=True), progress=False)
    store = FeatureStore(tmp_path / "feats")
    arrays = store.load(clips[0].clip_id)
    assert arrays["z_gripper"].shape == (8, 17, 32) and "rgb_gripper" not in arrays
    assert "z_gripper" in store.info(clips[0].clip_id)["keys"] and store.meta["gripper"] is True


def _cli_args(calvin_dir, out, weights):
    return ["extract", "--dataset", str(calvin_dir), "--format", "calvin", "--grounder", "sim", "--segmenter", "sim",
            "--tracker", "lk", "--encoder", "mae", "--encoder-weights", str(weights), "--radius", "3", "--alpha", "1",
            "--points", "64", "--out", str(out), "--clips-per-shard", "1", "--threads", "1"]


def test_cli_extract_killed_midway_then_resumed_equals_uninterrupted(tmp_path, tiny_mae, plugin, calvin_writer):
    from click.testing import CliRunner
    from visaflow_cli.main import cli

    plugin("grounder", "sim"), plugin("tracker", "lk")
    data = calvin_writer(tmp_path / "calvin", episodes=12, t=16, size=160)
    runner = CliRunner()
    full = tmp_path / "full"
    result = runner.invoke(cli, _cli_args(data, full, tiny_mae))
    assert result.exit_code == 0, result.output
    assert "12 clips (12 new" in result.output

    killed = tmp_path / "killed"
    code = "import sys; from visaflow_cli.main import cli; cli(sys.argv[1:])"
    proc = subprocess.Popen([sys.executable, "-c", code, *_cli_args(data, killed, tiny_mae)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "PYTHONHASHSEED": "0"})
    deadline = time.monotonic() + 240
    stored = 0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            stored = len(json.loads((killed / "index.json").read_text())["clips"])
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            stored = 0
        if stored >= 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    partial = FeatureStore(killed)
    assert 2 <= len(partial) < 12  # killed midway; every indexed clip loads (no torn shard)
    for clip_id in partial.clip_ids:
        partial.load(clip_id)

    result = runner.invoke(cli, _cli_args(data, killed, tiny_mae))
    assert result.exit_code == 0, result.output
    assert f"{len(partial)} already stored" in result.output
    assert store_files(killed) == store_files(full)


@pytest.mark.slow
def test_ray_engine_writes_the_same_store(tmp_path, clips, tiny_mae):
    pytest.importorskip("ray")
    local, remote = tmp_path / "local", tmp_path / "ray"
    extract(clips, local, spec(tiny_mae), clips_per_shard=2, progress=False)
    summary = extract(clips, remote, spec(tiny_mae), engine="ray", num_workers=1, clips_per_shard=2, progress=False)
    assert summary["written"] == 4
    a, b = FeatureStore(local), FeatureStore(remote)
    assert a.clip_ids == b.clip_ids and a.meta == b.meta
    for clip_id in a.clip_ids:
        x, y = a.load(clip_id), b.load(clip_id)
        assert set(x) == set(y)
        for key in x:
            assert np.allclose(x[key], y[key], atol=1e-2), key


def test_cli_extract_sthv2_grounds_hand_and_placeholders(tmp_path, tiny_mae, plugin, scene_fn):
    from click.testing import CliRunner
    from visaflow_cli.main import cli
    from visaflow_core.video import write_video

    plugin("grounder", "sim"), plugin("tracker", "static")
    root = tmp_path / "sthv2"
    frames, ids = scene_fn(6)
    write_video(root / "7.webm", frames, fps=12)
    np.savez(root / "7.seg.npz", ids=ids, names=json.dumps({1: "hand", 2: "arm", 3: "cup", 4: "box", 5: "table"}))
    (root / "train.json").write_text(json.dumps([{"id": "7", "label": "Putting cup into box",
                                                  "template": "Putting [something] into [something]",
                                                  "placeholders": ["cup", "box"]}]))
    out = tmp_path / "feats"
    result = CliRunner().invoke(cli, ["extract", "--dataset", str(root), "--format", "sthv2", "--tracker", "static",
                                      "--encoder-weights", str(tiny_mae), "--points", "30", "--out", str(out)])
    assert result.exit_code == 0, result.output
    store = FeatureStore(out)
    info = store.info("7")
    assert info["domain"] == "human" and info["entities"] == ["hand", "cup", "box"]
    assert info["instructions"] == ["Putting cup into box"]
    assert info["points_per_entity"] == [10, 10, 10]
    arrays = store.load("7")
    assert set(arrays) == {"z", "points", "visible"} and arrays["z"].shape == (6, 17, 32)


def test_extract_rejects_bad_arguments(tmp_path, tiny_mae):
    with pytest.raises(ValueError, match="engine"):
        extract([], tmp_path, spec(tiny_mae), engine="spark")
    with pytest.raises(ValueError, match="z_dtype"):
        extract([], tmp_path, spec(tiny_mae), z_dtype="int8")
    with pytest.raises(ValueError, match="spec"):
        extract([], tmp_path, None, engine="ray")


def test_cli_extract_reports_unknown_plugins(tmp_path, calvin_dir, tiny_mae):
    from click.testing import CliRunner
    from visaflow_cli.main import cli

    result = CliRunner().invoke(cli, ["extract", "--dataset", str(calvin_dir), "--tracker", "nope",
                                      "--encoder-weights", str(tiny_mae), "--out", str(tmp_path / "f")])
    assert result.exit_code != 0 and "Unknown tracker 'nope'" in result.output
    assert "visaflow plugins list" in result.output


def test_overlapped_extraction_writes_the_serial_store(tmp_path, clips, tiny_mae):
    """The next clips prepared in 1-3 threads while this one is encoded change no byte of the store, grounding
    and segmentation never run in two threads at once (SAM's predictor keeps the image it was set), and on Linux the
    prepare threads run nicer than the encoding one."""
    import os
    import sys
    import threading

    from visaflow_encode.extract import PREPARE_NICE
    from visaflow_encode.pipeline import FlowPipeline

    serial = extract(clips, tmp_path / "serial", spec(tiny_mae), overlap=False, clips_per_shard=3, progress=False)
    assert serial["written"] == 4
    pipeline = FlowPipeline.from_registry(**spec(tiny_mae))
    segment, active, most, nice = pipeline.segmenter.segment, [0], [0], set()
    guard = threading.Lock()

    def counted(*args, **kwargs):  # the sim segmenter, counting the calls in flight and noting its thread's nice value
        with guard:
            active[0] += 1
            most[0] = max(most[0], active[0])
            if sys.platform.startswith("linux"):
                nice.add(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        time.sleep(0.05)
        try:
            return segment(*args, **kwargs)
        finally:
            with guard:
                active[0] -= 1

    pipeline.segmenter.segment = counted
    for threads in (1, 2, 3):
        out = tmp_path / f"overlap-{threads}"
        summary = extract(clips, out, spec(tiny_mae), pipeline=pipeline, prepare_threads=threads, clips_per_shard=3,
                          progress=False)
        assert summary["written"] == 4 and store_files(out) == store_files(tmp_path / "serial"), threads
    assert most[0] == 1
    if sys.platform.startswith("linux"):
        assert nice == {min(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) + PREPARE_NICE, 19)}
    with pytest.raises(ValueError, match="prepare_threads"):
        extract(clips, tmp_path / "none", spec(tiny_mae), pipeline=pipeline, prepare_threads=0, progress=False)


@pytest.mark.parametrize("overlap", [True, False])
def test_short_clips_and_non_finite_features_are_rejected_by_name_and_the_rest_stored(tmp_path, clips, tiny_mae, caplog,
                                                                                      overlap):
    import dataclasses

    from visaflow_encode.pipeline import FlowPipeline

    short = dataclasses.replace(clips[1], clip_id="one-frame", frames=clips[1].frames[:1],
                                segmentation=None, extras={k: v[:1] for k, v in clips[1].extras.items()})
    pipeline = FlowPipeline.from_registry(**spec(tiny_mae))

    class NaNOnSecond:
        """The pipeline, except that the second clip's z comes out NaN (a broken encoder or frame)."""

        def config(self):
            return pipeline.config()

        def prepare(self, clip, ground_lock=None):
            return pipeline.prepare(clip, ground_lock)

        def finish(self, clip, prepared):
            arrays, info = pipeline.finish(clip, prepared)
            if clip.clip_id == clips[2].clip_id:
                arrays["z"] = np.full_like(arrays["z"], np.nan)
            return arrays, info

        def __call__(self, clip):
            return self.finish(clip, self.prepare(clip))

    summary = extract([clips[0], short, clips[2], clips[3]], tmp_path / "f", spec(tiny_mae), pipeline=NaNOnSecond(),
                      overlap=overlap, progress=False)
    assert summary["written"] == 2 and [r["clip"] for r in summary["rejected"]] == ["one-frame", clips[2].clip_id]
    assert "1 frame(s); tracking needs at least 2" in summary["rejected"][0]["reason"]
    assert "non-finite values (NaN / inf) in z" in summary["rejected"][1]["reason"]
    assert FeatureStore(tmp_path / "f").clip_ids == [clips[0].clip_id, clips[3].clip_id]
    assert "clip one-frame not stored" in caplog.text
