"""Configuration layering (defaults -> TOML -> flags -> --set) and the run folder's resumable stages."""

from __future__ import annotations

import json
import tomllib

import click
import pytest
from visaflow_cli.commands.run import build_config
from visaflow_cli.compose import ARMS, VARIANTS, Experiment, flow_spec, scale_arms, slug
from visaflow_cli.config import DEFAULTS, DEMO, ConfigError, deep_merge, parse_override, resolve, to_toml
from visaflow_cli.runs import Run


def test_parse_override_types():
    assert parse_override("flow.radius=6") == (["flow", "radius"], 6)
    assert parse_override("eval.scene=D") == (["eval", "scene"], "D")
    assert parse_override("demo.tasks=['open_drawer']") == (["demo", "tasks"], ["open_drawer"])
    with pytest.raises(ConfigError, match="section.key=value"):
        parse_override("flow.radius")


def test_resolve_layers_file_then_overrides(tmp_path):
    file = tmp_path / "c.toml"
    file.write_text('[flow]\ntracker = "cotracker"\n[finetune]\nsteps = 7\n')
    config = resolve(file, ["finetune.steps=9", "eval.sequences=3"])
    assert config["flow"]["tracker"] == "cotracker"
    assert config["flow"]["grounder"] == "sim"  # untouched default
    assert config["finetune"]["steps"] == 9 and config["eval"]["sequences"] == 3
    with pytest.raises(ConfigError, match="does not exist"):
        resolve(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("[flow\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        resolve(tmp_path / "bad.toml")


def test_to_toml_round_trips_the_demo_config():
    config = deep_merge(DEFAULTS, DEMO)
    back = tomllib.loads(to_toml(config))

    def drop_none(d):
        return {k: drop_none(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}

    assert back == drop_none(config)


def test_build_config_flags_and_stage_options():
    config = build_config(None, grounder="gdino", tracker="cotracker", language="clip", scene="A",
                          stage_options=("grounder.checkpoint=/w/g.pth", "language.weights=/w/clip", "tracker.mode=online"),
                          robot=("r1", "r2"), seed=3, overrides=("flow.grounder_options.box_threshold=0.3",))
    assert config["flow"]["grounder"] == "gdino" and config["flow"]["tracker"] == "cotracker"
    assert config["flow"]["grounder_options"] == {"checkpoint": "/w/g.pth", "box_threshold": 0.3}
    assert config["flow"]["tracker_options"] == {"mode": "online"}
    assert config["language"] == {"name": "clip", "options": {"weights": "/w/clip"}}
    assert config["eval"]["scene"] == "A" and config["data"]["robot"] == ["r1", "r2"] and config["seed"] == 3
    assert DEFAULTS["flow"]["grounder_options"] == {}  # the defaults are never mutated
    with pytest.raises(click.UsageError, match="STAGE.KEY=VALUE"):
        build_config(None, stage_options=("policy.x=1",))


def test_flow_variants_are_switches_on_one_spec():
    full = flow_spec(DEFAULTS, "full")
    assert (full["grounder"], full["segmenter"], full["tracker"], full["encoder"]) == ("sim", "sim", "lk", "mae")
    assert flow_spec(DEFAULTS, "no_seg")["use_segmentation"] is False
    assert flow_spec(DEFAULTS, "no_trace")["tracker"] == "static"
    assert flow_spec(DEFAULTS, "no_hand")["manipulator"] is False
    no_flow = flow_spec(DEFAULTS, "no_flow")
    assert no_flow["alpha"] == 0.0 and no_flow["tracker"] == "static"
    for variant in VARIANTS:  # everything else is shared
        spec = flow_spec(DEFAULTS, variant)
        assert spec["encoder"] == "mae" and spec["radius"] == full["radius"]
    with pytest.raises(ValueError, match="variants"):
        flow_spec(DEFAULTS, "no_such")
    assert {a["variant"] for a in ARMS.values()} <= set(VARIANTS)


def test_gripper_flag_reaches_the_pipeline_and_the_policy(tmp_path):
    from visaflow_cli.compose import build_pipeline

    config = resolve(overrides=["flow.gripper=true", "flow.encoder_options.weights=embedded"])
    spec = flow_spec(config, "full")
    assert spec["gripper"] is True and flow_spec(DEFAULTS, "full")["gripper"] is False
    assert build_pipeline(spec).gripper is True and build_pipeline(flow_spec(DEFAULTS, "full")).gripper is False
    experiment = Experiment(Run(tmp_path / "run", config), config, {}, echo=lambda _: None)
    assert experiment._model_config().gripper_stream is True


def test_slugs_and_scale_arms():
    assert slug("w/o Seg") == "wo-seg" and slug("ViSA-Flow") == "visa-flow"
    assert slug("no-flow (GR-1-style)") == "no-flow-gr-1-style"
    arms = scale_arms([5, 10, 50])
    assert list(arms) == ["5%", "10%", "50%"] and arms["10%"]["percent"] == 10.0
    assert len({slug(a) for a in arms}) == 3


def test_run_folder_and_resumable_stages(tmp_path):
    config = resolve(overrides=["seed=1"])
    run = Run(tmp_path / "r", config)
    for name in ("config.toml", "config.json", "versions.json", "run.log"):
        assert (run.root / name).is_file()
    assert json.loads((run.root / "config.json").read_text())["seed"] == 1
    assert "visaflow-cli" in json.loads((run.root / "versions.json").read_text())["packages"]
    exp = Experiment(run, config, {})
    calls = []
    folder = run.path("features", "x")

    def work():
        calls.append(1)
        (folder / "data.txt").write_text(str(len(calls)))
        return {"n": len(calls)}

    assert exp._stage("x", folder, {"a": 1}, work) == {"n": 1}
    assert exp._stage("x", folder, {"a": 1}, work) == {"n": 1}  # finished: skipped
    assert len(calls) == 1
    (folder / "stale.txt").write_text("old inputs")
    assert exp._stage("x", folder, {"a": 2}, work) == {"n": 2}  # other inputs: folder cleared, redone
    assert not (folder / "stale.txt").exists() and (folder / "data.txt").read_text() == "2"
