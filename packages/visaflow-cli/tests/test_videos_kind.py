"""`visaflow videos generate --kind playtable`: a hand doing the named playtable task, at 30 fps; wrong-kind options rejected."""

from __future__ import annotations

import json

from click.testing import CliRunner
from visaflow_cli.main import cli


def test_cli_generates_playtable_clips(tmp_path):
    result = CliRunner().invoke(cli, ["videos", "generate", "--kind", "playtable", "--n", "1", "--out", str(tmp_path),
                                      "--size", "64", "--tasks", "turn_on_led", "--stride", "2"])
    assert result.exit_code == 0, result.output
    assert "wrote 1 clips" in result.output
    (entry,) = json.loads((tmp_path / "train.json").read_text())
    assert entry["task"] == "turn_on_led" and entry["label"] == "Pushing button so that it slightly moves"
    from visaflow_core.video import video_info

    info = video_info(tmp_path / f"{entry['id']}.webm")
    assert (info["height"], info["width"]) == (64, 64) and round(info["fps"]) == 15
    assert json.loads((tmp_path / "generator.json").read_text())["stride"] == 2


def test_cli_rejects_options_of_the_other_kind(tmp_path):
    result = CliRunner().invoke(cli, ["videos", "generate", "--n", "1", "--out", str(tmp_path), "--stride", "2"])
    assert result.exit_code != 0 and "--kind playtable" in result.output
    result = CliRunner().invoke(cli, ["videos", "generate", "--kind", "playtable", "--n", "1", "--out", str(tmp_path),
                                      "--fps", "12"])
    assert result.exit_code != 0 and "--kind sthv2" in result.output
    result = CliRunner().invoke(cli, ["videos", "generate", "--kind", "playtable", "--n", "1", "--out", str(tmp_path),
                                      "--tasks", "fly_away"])
    assert result.exit_code != 0 and "unknown" in result.output
