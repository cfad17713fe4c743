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


def _clip(tmp_path):
    import cv2
    from visaflow_core.video import write_video
    from visaflow_track.synthetic import affine_motion, random_texture, warp_video

    video = warp_video(random_texture(96, 128, seed=5), affine_motion(8, (96, 128), translate=(7.0, 0.0)))
    path = write_video(tmp_path / "clip.mp4", video, fps=10)
    mask = np.zeros((96, 128), np.uint8)
    mask[30:70, 40:90] = 1
    mask[10:20, 100:120] = 2
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    return path, tmp_path / "mask.png"


def test_cli_track_with_the_example_tracker(tmp_path):
    clip, _ = _clip(tmp_path)
    np.save(tmp_path / "q.npy", np.array([[0, 40.0, 40.0], [0, 60.0, 50.0]], np.float32))
    out = tmp_path / "tracks.npz"
    result = CliRunner().invoke(cli, ["track", str(clip), "--tracker", "phasecorr", "--queries", str(tmp_path / "q.npy"),
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    data = np.load(out)
    assert data["points"].shape == (8, 2, 2) and json.loads(str(data["meta"]))["tracker"] == "phasecorr"
    assert abs(data["points"][-1, 0, 0] - 47.0) < 1.0  # moved 7 px right with the content


def test_cli_track_mask_and_overlay(tmp_path):
    from visaflow_core.video import read_video

    clip, mask = _clip(tmp_path)
    out, overlay = tmp_path / "tracks.npz", tmp_path / "overlay.mp4"
    result = CliRunner().invoke(cli, ["track", str(clip), "--mask", str(mask), "--points", "40", "--out", str(out),
                                      "--overlay", str(overlay)])
    assert result.exit_code == 0, result.output
    data = np.load(out)
    assert data["queries"].shape == (40, 3) and data["points"].shape == (8, 40, 2)
    assert ((data["queries"][:, 1] >= 100) & (data["queries"][:, 2] < 20)).sum() == 20  # per-entity quota
    assert read_video(overlay).shape[:3] == (8, 96, 128)
    bad = CliRunner().invoke(cli, ["track", str(clip), "--out", str(out)])
    assert bad.exit_code != 0 and "exactly one of --queries" in bad.output
    bad = CliRunner().invoke(cli, ["track", str(clip), "--mask", str(mask), "--option", "win_size=4", "--out", str(out)])
    assert bad.exit_code != 0 and "win_size must be an odd number" in bad.output


def test_a_plugin_adds_a_command_and_a_broken_one_only_warns(tmp_path):
    import click
    import pytest
    from visaflow_cli.main import add_plugin_commands
    from visaflow_core import hookimpl

    clip, _ = _clip(tmp_path)
    result = CliRunner().invoke(cli, ["phasecorr-shift", str(clip)])  # registered by the example's register_commands
    assert result.exit_code == 0, result.output
    shifts = [float(line.split()[1]) for line in result.output.splitlines()]
    assert len(shifts) == 7 and np.allclose(shifts, 1.0, atol=0.3)  # 7 px right over 8 frames

    class Broken:
        @hookimpl
        def register_commands(self, cli):
            raise RuntimeError("boom")

    registry.register_plugin(Broken(), name="broken-commands")
    try:
        group = click.Group()
        with pytest.warns(registry.PluginWarning, match="'broken-commands' failed to add its commands"):
            add_plugin_commands(group)
        assert "phasecorr-shift" in group.commands  # the others still add theirs
    finally:
        registry.unregister_plugin("broken-commands")
