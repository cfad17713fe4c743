"""`visaflow eval --tasks`: single-task evaluation from the CLI, and the visaflow policy's flow.json checks."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from visaflow_cli.commands import eval as eval_cmd
from visaflow_cli.config import build_config
from visaflow_cli.experiment.catalogue import flow_spec
from visaflow_cli.main import cli


def test_expert_single_task_json_and_table(tmp_path):
    out = tmp_path / "metrics.json"
    result = CliRunner().invoke(cli, ["eval", "--policy", "expert", "--tasks", "turn_on_led", "--episodes", "1",
                                      "--seed", "3", "--json", str(out), "--sequences", "5"])
    assert result.exit_code == 0, result.output
    assert "| turn_on_led | 1/1 | 100.0% |" in result.output and "| **overall** | 1/1 |" in result.output
    res = json.loads(out.read_text())
    assert res["mode"] == "single" and res["label"] == "expert" and res["seed"] == 3 and res["ep_len"] == 360
    assert res["per_task"]["turn_on_led"] == res["overall"]
    assert res["overall"]["successes"] == 1 and res["overall"]["ci95"][1] == 1.0
    (episode,) = res["episodes"]
    assert episode["task"] == "turn_on_led" and episode["success"] and episode["video"] is None


def test_unknown_task_lists_the_valid_names():
    result = CliRunner().invoke(cli, ["eval", "--policy", "expert", "--tasks", "turn_on_led,open_fridge"])
    assert result.exit_code == 2
    assert "unknown task(s) open_fridge" in result.output and "move_slider_left" in result.output


def test_franka_tasks_name_its_settings():
    result = CliRunner().invoke(cli, ["eval", "--env", "franka", "--policy", "expert", "--tasks", "open_drawer"])
    assert result.exit_code == 2 and "move_container+pick_eggplant" in result.output


def test_franka_expert_on_one_setting(tmp_path):
    result = CliRunner().invoke(cli, ["eval", "--env", "franka", "--policy", "expert", "--tasks", "pick_eggplant",
                                      "--ep-len", "2", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    saved = json.loads((tmp_path / "franka_results.json").read_text())
    assert "pick_eggplant" in saved and "move_container" not in saved and len(saved["pick_eggplant"]["success"]) == 12


@pytest.fixture
def model_dir(tmp_path):
    """A model folder holding only flow.json (as `visaflow finetune` writes it): no weights to load."""
    config = build_config(None, tracker="static", stage_options=("encoder.weights=runs/x/mae",))
    folder = tmp_path / "finetune-visa-flow"
    folder.mkdir()
    (folder / "flow.json").write_text(json.dumps({"spec": flow_spec(config, "no_trace"), "language": config["language"],
                                                  "variant": "no_trace"}))
    return folder


def test_flow_flags_disagreeing_with_flow_json_fail_before_the_model_loads(model_dir, monkeypatch):
    def no_validation(*args, **kwargs):
        raise AssertionError("the mismatch must be reported before any plugin is built")

    monkeypatch.setattr("visaflow_cli.experiment.checks.validate", no_validation)
    result = CliRunner().invoke(cli, [
        "eval", "--policy", "visaflow", "-o", f"run_dir={model_dir}", "--tasks", "open_drawer", "--episodes", "1",
        "--encoder", "dino", "--variant", "full", "-o", "encoder.weights=other/mae", "--tracker", "static",
    ])
    assert result.exit_code == 1, result.output
    text = result.output
    assert "flow.json" in text and "encoder: model 'mae', given 'dino'" in text
    assert "variant: model 'no_trace', given 'full'" in text
    assert "encoder_options.weights: model 'runs/x/mae', given 'other/mae'" in text
    assert "tracker" not in text.replace("no_trace", "")  # the agreeing flag is not reported


def test_flow_json_decides_the_spec(model_dir, monkeypatch):
    seen = {}

    def validate(config, variants, **kwargs):
        seen["spec"] = flow_spec(config, *variants)

    monkeypatch.setattr("visaflow_cli.experiment.checks.validate", validate)
    model = json.loads((model_dir / "flow.json").read_text())
    factory = eval_cmd.visaflow_policy_factory("playtable", {"run_dir": str(model_dir)}, None,
                                               stage_options=("encoder.device=cuda",), tracker="static")
    assert factory.spec == {**model["spec"], "encoder_options": {**model["spec"]["encoder_options"], "device": "cuda"}}
    assert seen["spec"] == factory.spec and factory.language == model["language"]  # validated exactly that spec


def test_without_flow_json_the_flags_are_assumed_with_a_warning(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("visaflow_cli.experiment.checks.validate", lambda *args, **kwargs: None)
    factory = eval_cmd.visaflow_policy_factory("playtable", {"run_dir": str(tmp_path)}, "no_seg", tracker="static")
    assert "not checked against the model" in capsys.readouterr().err
    assert factory.spec["tracker"] == "static" and factory.spec["use_segmentation"] is False


@pytest.mark.slow
def test_eval_workers_go_to_a_ray_cluster_only_with_an_address(tmp_path):
    pytest.importorskip("ray")
    args = ["eval", "--policy", "expert", "--sequences", "2", "--workers", "2", "--videos", "0", "--ep-len", "60"]
    pool = CliRunner().invoke(cli, [*args, "--json", str(tmp_path / "pool.json"), "--out", str(tmp_path / "pool")])
    ray = CliRunner().invoke(cli, [*args, "--address", "local", "--json", str(tmp_path / "ray.json"),
                                   "--out", str(tmp_path / "ray")])
    assert pool.exit_code == 0 and ray.exit_code == 0, (pool.output, ray.output)
    pooled, rayed = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("pool", "ray"))
    assert (pooled["engine"], rayed["engine"]) == ("pool", "ray")
    assert pooled["success_rates"] == rayed["success_rates"]
