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
    before = store_files(out)
    again = extract(clips, out, spec(tiny_mae), clips_per_shard=3, progress=False)
    assert again["written"] == 0 and again["skipped"] == 4 and store_files(out) == before
    with pytest.raises(FeatureStoreError, match="radius"):
        extract(clips, out, spec(tiny_mae, radius=5.0), clips_per_shard=3, progress=False)


def _cli_args(calvin_dir, out, weights):
    return ["extract", "--dataset", str(calvin_dir), "--format", "calvin", "--grounder", "sim", "--segmenter", "sim",
            "--tracker", "lk", "--encoder", "mae", "--encoder-weights", str(weights), "--radius", "3", "--alpha", "1",
            "--points", "64", "--out", str(out), "--clips-per-shard", "1", "--threads", "1"]


def test_cli_extract_killed_midway_then_resumed_equals_uninterrupted(tmp_path, tiny_mae, plugin):
    from click.testing import CliRunner
    from visaflow_cli.main import cli

    from conftest_helpers import write_calvin  # noqa: F401  (placeholder replaced below)
