"""Early validation: unknown plugins, missing weights and missing data are all reported at once, before any work."""

from __future__ import annotations

import pytest
from click.testing import CliRunner
from visaflow_cli.config import resolve
from visaflow_cli.experiment.checks import SetupError, validate
from visaflow_cli.main import cli


def test_unknown_plugin_lists_the_available_names(tmp_path):
    config = resolve(overrides=["flow.tracker=no-such-tracker", "language.name=nope"])
    with pytest.raises(SetupError) as info:
        validate(config, ["full"], source=False, robot=False, build=False)
    text = str(info.value)
    assert "unknown tracker 'no-such-tracker'" in text and "lk" in text and "visaflow plugins list" in text
    assert "unknown language 'nope'" in text and "minilm" in text


def test_missing_data_says_how_to_generate_it(tmp_path):
    config = resolve(overrides=[f"data.source='{tmp_path / 'videos'}'", f"data.robot='{tmp_path / 'robot'}'"])
    with pytest.raises(SetupError) as info:
        validate(config, ["full"], build=False)
    text = str(info.value)
    assert "visaflow videos generate" in text and "visaflow data generate" in text
    assert "2 problem(s)" in text


def test_run_with_real_models_fails_early_listing_every_missing_weight(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # no cached CoTracker checkpoint
    out = tmp_path / "run"
    result = CliRunner().invoke(cli, [
        "run", "--grounder", "gdino", "--tracker", "cotracker", "--encoder", "mae",
        "-o", f"grounder.checkpoint={tmp_path / 'w' / 'groundingdino_swint_ogc.pth'}",
        "-o", f"encoder.weights={tmp_path / 'w' / 'vit-mae'}",
        "--source", str(tmp_path / "ssv2"), "--robot", str(tmp_path / "calvin"), "--out", str(out),
    ])
    assert result.exit_code == 1, result.output
    text = result.output
    assert "cannot start" in text
    for expected in ("grounder 'gdino'", "tracker 'cotracker'", "encoder 'mae'", "data.source", "data.robot",
                     "-o grounder.KEY=VALUE", "groundingdino_swint_ogc.pth does not exist"):
        assert expected in text, (expected, text)
    assert not out.exists()  # nothing was started


def test_scale_rejects_bad_fractions():
    result = CliRunner().invoke(cli, ["scale", "--fractions", "0,10"])
    assert result.exit_code == 2 and "(0, 100]" in result.output


@pytest.mark.parametrize("args, message", [
    (["eval", "--policy", "nosuch", "--sequences", "1"], "Unknown policy 'nosuch'. Available policies: diffusion, expert"),
    (["eval", "--policy", "expert", "--env", "nosuchenv", "--sequences", "1"], "Unknown env 'nosuchenv'. Available envs: calvin"),
    (["demo", "--quick", "--set", "finetun.steps=5"], "unknown configuration key 'finetun': did you mean finetune?"),
    (["demo", "--quick", "--set", "flow.points=abc"], "flow.points must be an integer, got 'abc'"),
    (["realworld", "--quick", "--set", 'realworld.arms=["ViSA-Flow", "Nope"]'],
     "realworld.arms: unknown arm(s) 'Nope'; arms: ViSA-Flow, GR-MG, Diffusion Policy"),
    (["realworld", "--quick", "--set", "realworld.overrides.Nope.z_dropout=0.5"],
     "realworld.overrides: unknown arm(s) 'Nope'; arms: ViSA-Flow, GR-MG, Diffusion Policy"),
])
def test_expected_failures_are_one_clean_message_and_leave_nothing(tmp_path, args, message):
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, [*args, "--out", str(out)])
    assert result.exit_code != 0 and message in result.output, result.output
    assert "Traceback" not in result.output and not isinstance(result.exception, (KeyError, ValueError))
    assert not out.exists()
    debug = CliRunner().invoke(cli, ["--debug", *args, "--out", str(out)])
    assert debug.exit_code != 0 and not out.exists()
    if args[0] == "eval":  # --debug lets the error itself through (its traceback)
        assert type(debug.exception).__name__ == "UnknownPluginError"


def test_optional_engines_are_checked_before_any_work(monkeypatch):
    import importlib.util

    from visaflow_cli.experiment.checks import check_engines

    config = resolve(overrides=["eval.workers=2", "extract.engine='ray'"])
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    problems = check_engines(config)  # eval.workers=2 is a local process pool: only extract.engine=ray needs Ray
    assert len(problems) == 1 and "visaflow-encode[ray]" in problems[0] and "extract.engine=local" in problems[0]
    assert check_engines(resolve()) == []


def test_a_missing_extra_is_one_message_naming_it(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)  # as if visaflow-envs[franka] were not installed
    result = CliRunner().invoke(cli, ["eval", "--policy", "expert", "--env", "franka", "--episodes", "1",
                                      "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and "pip install 'visaflow-envs[franka]'" in result.output, result.output
    assert "Traceback" not in result.output
