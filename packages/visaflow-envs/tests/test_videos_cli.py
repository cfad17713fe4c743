"""`visaflow videos generate` writes the SthV2 layout and rejects bad options with a usage error."""

from __future__ import annotations

import json

from click.testing import CliRunner
from visaflow_cli.main import cli


def test_cli_generate(tmp_path):
    result = CliRunner().invoke(cli, ["videos", "generate", "--n", "2", "--out", str(tmp_path), "--seed", "5",
                                      "--min-frames", "24", "--max-frames", "24", "--size", "96x128"])
    assert result.exit_code == 0, result.output
    assert "wrote 2 clips" in result.output
    entries = json.loads((tmp_path / "train.json").read_text()) + json.loads((tmp_path / "validation.json").read_text())
    assert len(entries) == 2
    from visaflow_core.video import video_info

    info = video_info(tmp_path / f"{entries[0]['id']}.webm")
    assert (info["height"], info["width"]) == (96, 128) and round(info["fps"]) == 12


def test_cli_rejects_bad_size(tmp_path):
    result = CliRunner().invoke(cli, ["videos", "generate", "--n", "1", "--out", str(tmp_path), "--size", "ax"])
    assert result.exit_code != 0 and "HxW" in result.output
