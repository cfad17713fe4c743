"""`visaflow encode probe`: a tiny random MAE on a tiny CALVIN-layout dataset, table and JSON report."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner
from visaflow_cli.main import cli


def _write_calvin(root, episodes: int = 4, t: int = 6, size: int = 32):
    split = root / "training"
    split.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for f in range(episodes * t):
        np.savez(split / f"episode_{f:07d}.npz", rgb_static=rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                 robot_obs=rng.normal(size=15).astype(np.float32), scene_obs=rng.normal(size=24).astype(np.float32))
    np.save(split / "ep_start_end_ids.npy", np.array([(e * t, e * t + t - 1) for e in range(episodes)]))
    return root


def _tiny_mae(path):
    import torch
    from transformers import ViTMAEConfig, ViTMAEModel

    torch.manual_seed(0)
    ViTMAEModel(ViTMAEConfig(image_size=32, patch_size=8, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                             intermediate_size=64)).save_pretrained(path)
    return path


def test_probe_prints_a_table_and_writes_json(tmp_path):
    data, mae, out = _write_calvin(tmp_path / "calvin"), _tiny_mae(tmp_path / "mae"), tmp_path / "probe.json"
    result = CliRunner().invoke(cli, ["encode", "probe", "--encoder", "mae", "-o", f"encoder.weights={mae}",
                                      "--robot", str(data / "training"), "--stride", "2", "--threads", "1",
                                      "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "raw-pixel R^2" in result.output and "blocks_xyz" in result.output
    report = json.loads(out.read_text())
    assert set(report["r2"]) == set(report["baseline_r2"]) == {"robot_obs", "scene_obs", "blocks_xyz"}
    assert report["n_train"] + report["n_val"] + report["n_test"] == 12 and report["n_test"] == 3
    assert report["encoder"]["name"] == "mae" and report["encoder"]["tokens"] == [17, 32]
    assert report["encoder"]["options"] == {"weights": str(mae)}


def test_probe_errors_say_what_to_do(tmp_path):
    data = _write_calvin(tmp_path / "calvin")
    missing = CliRunner().invoke(cli, ["encode", "probe", "-o", f"weights={tmp_path / 'mae'}", "--robot", str(data)])
    assert missing.exit_code == 1 and "cannot create encoder 'mae'" in missing.output
    mae = _tiny_mae(tmp_path / "mae")
    no_data = CliRunner().invoke(cli, ["encode", "probe", "-o", f"weights={mae}", "--robot", str(tmp_path / "nope")])
    assert no_data.exit_code == 1 and "visaflow data generate" in no_data.output
