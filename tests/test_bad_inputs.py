"""Bad input at the command line: a corrupt or truncated video is one line naming the file, exit 1, no traceback
and no output (the table of every bad input tried is in visaflow-cli's README; each row is a test)."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image
from visaflow_cli.main import cli
from visaflow_core.video import write_video


@pytest.mark.parametrize("damage", [
    lambda data: b"not a video at all",
    lambda data: data[: len(data) // 8],  # truncated: an mp4's index sits at its end, so it cannot be opened
], ids=["junk", "truncated"])
def test_corrupt_and_truncated_videos_are_one_line_errors(tmp_path, damage):
    frames = np.random.default_rng(0).integers(0, 255, (12, 64, 64, 3), dtype=np.uint8)
    path = write_video(tmp_path / "clip.mp4", frames, fps=12)
    path.write_bytes(damage(path.read_bytes()))
    mask = np.zeros((64, 64), np.uint8)
    mask[20:40, 20:40] = 255
    Image.fromarray(mask).save(tmp_path / "mask.png")
    out = tmp_path / "tracks.npz"
    result = CliRunner().invoke(cli, ["track", str(path), "--mask", str(tmp_path / "mask.png"), "--out", str(out)])
    assert result.exit_code == 1 and "cannot open video" in result.output and "clip.mp4" in result.output, result.output
    assert "Traceback" not in result.output and not out.exists()
