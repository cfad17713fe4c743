"""`visaflow encode pretrain-mae`: a tiny ViT-MAE trained on a domain's frames, then loaded by `mae`."""

import json

import numpy as np
import pytest
from visaflow_core import registry
from visaflow_core.video import write_video
from visaflow_encode.pretrain_mae import load_frames

TINY = ["--image-size", "32", "--patch-size", "8", "--hidden-size", "32", "--layers", "1", "--heads", "2",
        "--epochs", "2", "--batch-size", "8"]


def test_pretrain_mae_on_videos_is_loadable_by_the_mae_encoder(tmp_path):
    from click.testing import CliRunner
    from visaflow_cli.main import cli

    rng = np.random.default_rng(0)
    videos = tmp_path / "videos"
    for i in range(2):
        write_video(videos / f"{i}.webm", rng.integers(0, 256, (6, 48, 64, 3), dtype=np.uint8), fps=12)
    out = tmp_path / "mae"
    result = CliRunner().invoke(cli, ["encode", "pretrain-mae", "--frames", str(videos), "--out", str(out), *TINY])
    assert result.exit_code == 0, result.output
    log = json.loads((out / "training.json").read_text())
    assert log["frames"] == 12 and len(log["history"]) == 2 and all(np.isfinite(h["loss"]) for h in log["history"])
    enc = registry.create("encoder", "mae", weights=str(out), bf16=False)
    z = enc.encode(rng.integers(0, 256, (3, 48, 64, 3), dtype=np.uint8))
    assert z.shape == (3, 17, 32) and np.isfinite(z).all()


def test_load_frames_reads_calvin_folders(calvin_dir):
    frames = load_frames(calvin_dir, stride=2, max_frames=5)
    assert frames.shape == (5, 64, 64, 3) and frames.dtype == np.uint8


def test_load_frames_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither"):
        load_frames(tmp_path)
    with pytest.raises(FileNotFoundError, match="not a folder"):
        load_frames(tmp_path / "missing")
