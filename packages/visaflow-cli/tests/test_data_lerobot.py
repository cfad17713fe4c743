"""`visaflow data export / import --format lerobot` from the command line."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner
from visaflow_cli.main import cli


def _split(root):
    split = root / "training"
    (split / "lang_annotations").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for f in range(6):
        np.savez_compressed(split / f"episode_{f:07d}.npz", rgb_static=np.full((32, 32, 3), 40 * f, np.uint8),
                            rel_actions=rng.uniform(-1, 1, 7), robot_obs=rng.normal(size=15), scene_obs=rng.normal(size=24))
    np.save(split / "ep_start_end_ids.npy", np.array([[0, 5]]))
    np.save(split / "lang_annotations" / "auto_lang_ann.npy",
            {"language": {"ann": ["open the drawer"], "task": ["open_drawer"]}, "info": {"indx": [(0, 5)], "episodes": []}},
            allow_pickle=True)


def test_export_then_import_from_the_cli(tmp_path):
    _split(tmp_path / "calvin")
    runner = CliRunner()
    result = runner.invoke(cli, ["data", "export", "--format", "lerobot", str(tmp_path / "calvin"), str(tmp_path / "lr")])
    assert result.exit_code == 0, result.output
    assert "training: 1 episodes, 6 frames, 1 tasks" in result.output
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and "observation.images.rgb_static" in info["features"]
    result = runner.invoke(cli, ["data", "import", "--format", "lerobot", str(tmp_path / "lr"), str(tmp_path / "back")])
    assert result.exit_code == 0, result.output
    assert "1 episodes, 6 frames (CALVIN files from meta/calvin)" in result.output
    back = np.load(tmp_path / "back" / "training" / "episode_0000005.npz")
    original = np.load(tmp_path / "calvin" / "training" / "episode_0000005.npz")
    assert np.array_equal(back["robot_obs"], original["robot_obs"])
    assert np.abs(back["rgb_static"].astype(int) - original["rgb_static"]).max() <= 2
    result = runner.invoke(cli, ["data", "export", "--format", "parquet", str(tmp_path / "calvin"), str(tmp_path / "x")])
    assert result.exit_code == 2 and "lerobot" in result.output
