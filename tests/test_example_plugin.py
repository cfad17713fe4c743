"""The example third-party tracker (examples/visaflow-tracker-example, installed by the dev group) is
discovered through its entry point like any plugin."""

import json

import numpy as np
from click.testing import CliRunner
from visaflow_cli.main import cli
from visaflow_core import Tracker, registry


def test_example_plugin_is_listed():
    result = CliRunner().invoke(cli, ["plugins", "list", "--json"])
    assert result.exit_code == 0, result.output
    rows = [r for r in json.loads(result.output) if r["name"] == "phasecorr"]
    assert rows == [{"kind": "tracker", "name": "phasecorr", "distribution": "visaflow-tracker-example",
                     "version": "0.1.0"}]


def test_example_plugin_is_created_and_tracks():
    tracker = registry.create("tracker", "phasecorr", min_response=0.01)
    assert isinstance(tracker, Tracker)
    rng = np.random.default_rng(0)
    big = rng.integers(0, 255, (80, 80, 3), dtype=np.uint8)
    video = np.stack([big[10:58, 10 + t:58 + t] for t in range(4)])  # content moves 1 px left per frame
    tracks = tracker.track(video, np.array([[0, 24.0, 24.0]], np.float32))
    assert np.allclose(tracks.points[:, 0, 0], 24.0 - np.arange(4), atol=0.3)
    assert np.allclose(tracks.points[:, 0, 1], 24.0, atol=0.3)
