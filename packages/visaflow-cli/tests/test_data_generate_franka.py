"""`visaflow data generate --env franka`: the issue's done check."""

import numpy as np
from click.testing import CliRunner
from visaflow_cli.main import cli


def test_generate_franka_writes_calvin_split(tmp_path):
    out = tmp_path / "franka"
    result = CliRunner().invoke(cli, ["data", "generate", "--env", "franka", "--tasks", "move_container", "--per-task", "2",
                                      "--val-scenes", "", "--language", "none", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "2 episodes (2 annotated windows)" in result.output
    ids = np.load(out / "training" / "ep_start_end_ids.npy")
    lang = np.load(out / "training" / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert ids.shape == (2, 2) and lang["language"]["task"] == ["move_container", "move_container"]
    assert not (out / "validation").exists()


def test_generate_franka_rejects_unknown_setting(tmp_path):
    result = CliRunner().invoke(cli, ["data", "generate", "--env", "franka", "--tasks", "open_drawer", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "move_container+pick_eggplant" in result.output
