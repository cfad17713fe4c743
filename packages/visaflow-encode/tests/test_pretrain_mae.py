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


def _gratings(n: int, size: int = 32, seed: int = 0) -> np.ndarray:
    """Colour ramps of random direction: every patch of a frame shows the same normalised pattern (N, S, S, 3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        angle = rng.uniform(0, 2 * np.pi)
        ramp = np.cos(angle) * xx + np.sin(angle) * yy
        ramp = (ramp - ramp.min()) / (np.ptp(ramp) + 1e-9)
        colour = rng.uniform(0.3, 1.0, 3)
        out[i] = (255 * ramp[..., None] * colour).astype(np.uint8)
    return out


def test_built_mae_has_a_decoder_position_table_and_beats_the_mean_image(tmp_path):
    """transformers zeroes the decoder's sin-cos table at construction; build_mae fills it, and the MAE learns."""
    import torch
    from transformers import ViTMAEConfig
    from visaflow_encode.pretrain_mae import SMALL_CONFIG, build_mae, evaluate_mae, pretrain_mae

    torch.set_num_threads(1)
    cfg = {**SMALL_CONFIG, "image_size": 32, "patch_size": 8, "hidden_size": 32, "num_hidden_layers": 1,
           "num_attention_heads": 2, "intermediate_size": 64, "decoder_hidden_size": 32,
           "decoder_num_hidden_layers": 1, "decoder_num_attention_heads": 2, "decoder_intermediate_size": 64}
    model = build_mae(ViTMAEConfig(**cfg))
    table = model.decoder.decoder_pos_embed[0, 1:]
    assert table.abs().sum() > 0 and not torch.allclose(table[0], table[1])
    out = pretrain_mae(_gratings(256), tmp_path / "mae", cfg, epochs=12, batch_size=32, lr=2e-3, bf16=False,
                       eval_frames=_gratings(64, seed=1), progress=False)
    log = json.loads((out / "training.json").read_text())
    start, end = log["eval_start"], log["eval_end"]
    assert end["loss"] < 0.7 * end["mean_image"] and end["loss"] < start["loss"], log
    assert 0.9 < end["zero"] < 1.1  # normalised-pixel targets: predicting 0 is chance
    assert evaluate_mae(build_mae(ViTMAEConfig(**cfg)), _gratings(8), _gratings(16))["loss"] > 0.8
