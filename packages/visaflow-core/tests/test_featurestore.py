import json
import multiprocessing as mp
import os
import signal

import numpy as np
import pytest
from visaflow_core.featurestore import FeatureStore, FeatureStoreError, FeatureStoreWriter

META = {"encoder": "mae", "radius": 6, "alpha": 0.5}


def clip_arrays(i: int, length: int = 5):
    rng = np.random.default_rng(i)
    return {"z": rng.standard_normal((length, 3, 4)).astype(np.float16), "actions": rng.random((length, 7)).astype(np.float32)}


def fill(root, ids, clips_per_shard=2):
    with FeatureStoreWriter(root, META, clips_per_shard=clips_per_shard) as writer:
        for i in ids:
            if not writer.has(f"c{i}"):
                writer.add(f"c{i}", clip_arrays(i), {"instruction": f"task {i}", "task": "t"})


def test_roundtrip_and_upcast(tmp_path):
    fill(tmp_path / "s", range(5))
    store = FeatureStore(tmp_path / "s")
    assert store.clip_ids == [f"c{i}" for i in range(5)]
    assert len(list((tmp_path / "s").glob("shard-*.safetensors"))) == 3
    got = store.load("c3")
    assert got["z"].dtype == np.float32 and got["z"].shape == (5, 3, 4)
    np.testing.assert_array_equal(got["z"], clip_arrays(3)["z"].astype(np.float32))
    assert store.load("c3", upcast=False)["z"].dtype == np.float16
    assert store.info("c3")["instruction"] == "task 3" and store.info("c3")["length"] == 5
    with pytest.raises(KeyError, match="c9"):
        store.load("c9")


def test_bad_input_is_rejected(tmp_path):
    writer = FeatureStoreWriter(tmp_path / "s", META)
    with pytest.raises(ValueError, match="first dimension"):
        writer.add("a", {"z": np.zeros((3, 2)), "actions": np.zeros((4, 7))})
    with pytest.raises(ValueError, match="NaN"):
        writer.add("a", {"z": np.full((3, 2), np.nan)})
    writer.add("a", {"z": np.zeros((3, 2))})
    with pytest.raises(FeatureStoreError, match="already"):
        writer.add("a", {"z": np.zeros((3, 2))})
    with pytest.raises(FeatureStoreError, match="radius"):
        FeatureStoreWriter(tmp_path / "s", {**META, "radius": 9})
    with pytest.raises(FeatureStoreError, match="visaflow extract"):
        FeatureStore(tmp_path / "empty")


def _killed_midway(root, stop_after):
    writer = FeatureStoreWriter(root, META, clips_per_shard=2)
    for i in range(7):
        writer.add(f"c{i}", clip_arrays(i), {"instruction": f"task {i}", "task": "t"})
        if i == stop_after:
            os.kill(os.getpid(), signal.SIGKILL)


def test_kill_then_resume_equals_uninterrupted(tmp_path):
    fill(tmp_path / "ref", range(7))
    proc = mp.get_context("fork").Process(target=_killed_midway, args=(tmp_path / "run", 4))
    proc.start()
    proc.join()
    assert proc.exitcode == -signal.SIGKILL
    assert len(FeatureStore(tmp_path / "run")) == 4  # c4 was buffered, never indexed
    fill(tmp_path / "run", range(7))
    ref, run = FeatureStore(tmp_path / "ref"), FeatureStore(tmp_path / "run")
    assert run.clip_ids == ref.clip_ids
    for name in sorted(p.name for p in (tmp_path / "ref").glob("shard-*")):
        assert (tmp_path / "ref" / name).read_bytes() == (tmp_path / "run" / name).read_bytes()
    assert json.loads((tmp_path / "ref/index.json").read_text()) == json.loads((tmp_path / "run/index.json").read_text())


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_a_full_disk_keeps_every_clip_written_before_it(tmp_path):
    """A real ENOSPC from the kernel: the next shard's temp file is a link to /dev/full."""
    root = tmp_path / "s"
    writer = FeatureStoreWriter(root, META, clips_per_shard=2)
    for i in range(4):  # shards 0 and 1
        writer.add(f"c{i}", clip_arrays(i))
    (root / ".shard-00002.safetensors.tmp").symlink_to("/dev/full")
    writer.add("c4", clip_arrays(4))
    with pytest.raises(FeatureStoreError, match=r"could not write .*shard-00002.safetensors \(No space left on device\)"):
        writer.add("c5", clip_arrays(5))
    assert not list(root.glob(".*.tmp"))  # no half-written file
    assert FeatureStore(root).clip_ids == [f"c{i}" for i in range(4)]  # the index lists only whole shards
    writer.close()  # space is back: the clips held in memory are written
    store = FeatureStore(root)
    assert store.clip_ids == [f"c{i}" for i in range(6)] and np.array_equal(store.load("c5")["actions"], clip_arrays(5)["actions"])
