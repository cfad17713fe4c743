"""Configuration layering (defaults -> TOML -> flags -> --set) and the run folder's resumable stages."""

from __future__ import annotations

import json
import tomllib

import click
import pytest
from visaflow_cli.config import (
    DEFAULTS,
    DEMO,
    ConfigError,
    build_config,
    deep_merge,
    parse_override,
    resolve,
    to_toml,
)
from visaflow_cli.experiment.catalogue import ARMS, NO_IMAGE, VARIANTS, arm_with, flow_spec, scale_arms, slug
from visaflow_cli.experiment.stages import (
    Experiment,
    check_warm_start,
    init_blend,
    model_config,
    warm_start_modules,
)
from visaflow_cli.runs import Run, config_differences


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
    from visaflow_cli.experiment.factories import build_pipeline

    config = resolve(overrides=["flow.gripper=true", "flow.encoder_options.weights=embedded"])
    spec = flow_spec(config, "full")
    assert spec["gripper"] is True and flow_spec(DEFAULTS, "full")["gripper"] is False
    assert build_pipeline(spec).gripper is True and build_pipeline(flow_spec(DEFAULTS, "full")).gripper is False
    experiment = Experiment(Run(tmp_path / "run", config), config, {}, echo=lambda _: None)
    assert model_config(experiment.config).gripper_stream is True


def test_slugs_and_scale_arms():
    assert slug("w/o Seg") == "wo-seg" and slug("ViSA-Flow") == "visa-flow"
    assert slug("no-flow (GR-1-style)") == "no-flow-gr-1-style"
    arms = scale_arms([5, 10, 50])
    assert list(arms) == ["5%", "10%", "50%"] and arms["10%"]["percent"] == 10.0
    assert len({slug(a) for a in arms}) == 3


def test_an_arm_keeps_its_own_model_fields_under_the_runs(tmp_path):
    blind = arm_with(NO_IMAGE, {"flow_forecast": 4})
    assert blind["overrides"] == {"z_dropout": 1.0, "flow_forecast": 4} and arm_with("w/o pre")["overrides"] == {}
    assert arm_with(NO_IMAGE, {"z_dropout": 0.5})["overrides"] == {"z_dropout": 0.5}  # the run's setting wins
    assert ARMS[NO_IMAGE]["overrides"] == {"z_dropout": 1.0}  # a copy: the catalogue is untouched
    config = resolve()
    experiment = Experiment(Run(tmp_path / "run", config), config, {NO_IMAGE: blind}, echo=lambda _: None)
    assert model_config(experiment.config, blind["overrides"]).z_dropout == 1.0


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


def test_unknown_keys_and_wrong_types_are_named():
    with pytest.raises(click.UsageError, match="unknown configuration key 'finetun': did you mean finetune"):
        build_config(None, overrides=("finetun.steps=5",))
    with pytest.raises(click.UsageError, match="'flow.pints': did you mean flow.points"):
        build_config(None, overrides=("flow.pints=5",))
    with pytest.raises(click.UsageError, match="flow.points must be an integer, got 'abc'"):
        build_config(None, overrides=("flow.points=abc",))
    with pytest.raises(click.UsageError, match="flow.gripper must be true or false, got 1"):
        build_config(None, overrides=("flow.gripper=1",))
    with pytest.raises(click.UsageError, match="flow is a section"):
        build_config(None, overrides=("flow=3",))
    # plugin options and policy overrides are free; an int where a float is expected is fine
    config = build_config(None, overrides=("flow.encoder_options.anything=1", "policy.overrides.flow_tokens=true",
                                           "finetune.lr=1", "flow.radius=2.5", "data.robot=['a', 'b']"))
    assert config["flow"]["encoder_options"]["anything"] == 1 and config["finetune"]["lr"] == 1
    assert build_config(deep_merge(DEFAULTS, DEMO), overrides=("demo.chains=8",))["demo"]["chains"] == 8
    # the env's keyword arguments are free too (the demo's playtable at 128 px, no gripper camera)
    assert build_config(None, overrides=("eval.env_options.static_size=96",))["eval"]["env_options"] == {"static_size": 96}


def _random_value(rng, depth=0):
    kind = rng.integers(0, 7 if depth < 2 else 5)
    if kind == 0:
        return bool(rng.integers(0, 2))
    if kind == 1:
        return int(rng.integers(-10**6, 10**6))
    if kind == 2:
        return float(rng.normal() * 10.0 ** int(rng.integers(-5, 6)))
    if kind == 3:
        return "".join(rng.choice(list("ab c.=[]\"'\\é\n#"), size=rng.integers(0, 8)))
    if kind == 4:
        return [int(v) for v in rng.integers(0, 9, size=rng.integers(0, 4))]
    if kind == 5:
        return [{"k": _random_value(rng, depth + 1)} for _ in range(rng.integers(1, 3))]
    return {_random_key(rng): _random_value(rng, depth + 1) for _ in range(rng.integers(1, 4))}


def _random_key(rng):
    return "".join(rng.choice(list("ab_ .-é"), size=rng.integers(1, 6)))


def test_config_toml_round_trips_by_property(tmp_path):
    """resolve -> write (the run folder's config.toml) -> read gives the same config, for random free-form
    plugin options (dotted keys, keys with spaces, lists of tables, nested tables, odd strings) and values."""
    import numpy as np

    rng = np.random.default_rng(0)
    for i in range(150):
        config = resolve(overrides=[f"seed={int(rng.integers(0, 100))}", f"finetune.lr={float(rng.uniform(0, 1))}"])
        for section in ("grounder_options", "tracker_options", "encoder_options"):
            config["flow"][section] = {_random_key(rng): _random_value(rng) for _ in range(rng.integers(0, 4))}
        config["policy"]["overrides"] = {_random_key(rng): _random_value(rng) for _ in range(rng.integers(0, 3))}
        run = Run(tmp_path / f"r{i}", config)
        back = resolve(run.path("config.toml"))
        assert back == json.loads(json.dumps(config)), (config, run.path("config.toml").read_text())


def test_rerun_with_other_inputs_refuses_and_force_moves_aside(tmp_path):
    from visaflow_cli.runs import RunConflictError

    first = resolve(overrides=["seed=1"])
    run = Run(tmp_path / "r", first)
    (run.root / "results.json").write_text("{}")
    Run(tmp_path / "r", resolve(overrides=["seed=1"]))  # the same inputs: resumes
    with pytest.raises(RunConflictError, match=r"seed: 1 -> 2[\s\S]*--force"):
        Run(tmp_path / "r", resolve(overrides=["seed=2"]))
    assert json.loads((tmp_path / "r" / "config.json").read_text())["seed"] == 1
    Run(tmp_path / "r", resolve(overrides=["seed=2"]), force=True)
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("r.previous-")]
    assert len(moved) == 1 and (moved[0] / "results.json").is_file()
    assert json.loads((moved[0] / "config.json").read_text())["seed"] == 1
    assert json.loads((tmp_path / "r" / "config.json").read_text())["seed"] == 2
    assert not (tmp_path / "r" / "results.json").exists()


def test_one_spelling_for_plugin_options_on_every_command():
    from click.testing import CliRunner
    from visaflow_cli.main import cli
    from visaflow_cli.options import split_options

    got = split_options(("tracker.win_size=15", "run_dir=runs/x", "encoder.a.b=true", "policy.k=[1, 2]"),
                        ("tracker", "encoder", "policy"), default="policy")
    assert got == {"tracker": {"win_size": 15}, "encoder": {"a": {"b": True}}, "policy": {"run_dir": "runs/x", "k": [1, 2]}}
    assert split_options(("grounder.box-threshold=0.3",), ("grounder",)) == {"grounder": {"box_threshold": 0.3}}
    with pytest.raises(click.BadParameter, match="STAGE.KEY=VALUE with STAGE one of grounder, segmenter"):
        split_options(("win_size=3",), ("grounder", "segmenter"))
    for command in (["ground"], ["track"], ["extract"], ["eval"], ["encode", "probe"], ["run"], ["finetune"], ["demo"]):
        help_text = CliRunner().invoke(cli, [*command, "--help"]).output
        assert "-o, --option" in help_text and "-option " not in help_text.replace("-o, --option", ""), command


def test_a_run_folder_never_shows_another_process_a_half_written_config(tmp_path):
    """`run_in_processes` opens one folder from several processes at once: each rewrites config.json while the
    others read it (a truncated file once failed `visaflow realworld` with a JSONDecodeError)."""
    import threading

    root, config = tmp_path / "run", resolve()
    Run(root, config)
    stop, errors = threading.Event(), []

    def read():
        while not stop.is_set():
            try:
                json.loads((root / "config.json").read_text())
            except json.JSONDecodeError as e:
                errors.append(e)

    reader = threading.Thread(target=read)
    reader.start()
    for _ in range(15):
        Run(root, config)
    stop.set()
    reader.join()
    assert errors == []
    assert not list(root.glob(".*.tmp"))


def test_stage_1_is_trained_with_the_overrides_of_the_arms_that_start_from_it(tmp_path):
    config = resolve()
    arms = {"ViSA-Flow": {**ARMS["ViSA-Flow"], "overrides": {"flow_forecast": 4}},
            "w/o pre": {**ARMS["w/o pre"], "overrides": {"flow_forecast": 4}},
            "no-flow (GR-1-style)": ARMS["no-flow (GR-1-style)"]}
    exp = Experiment(Run(tmp_path / "run", config), config, arms, echo=lambda _: None)
    assert exp._stage1_models() == {"full": {"flow_forecast": 4}, "no_flow": {}}  # w/o pre has no stage 1
    arms["w/o Hand-like"] = {"variant": "full", "pretrain": True}
    with pytest.raises(ValueError, match="disagree on its model overrides"):
        exp._stage1_models()


def test_a_stage_can_train_with_its_own_seed(tmp_path):
    config = build_config(None, overrides=("seed=7", "finetune.seed=1"))  # seed 7's data and evaluation
    exp = Experiment(Run(tmp_path / "run", config), config, {}, echo=lambda _: None)
    assert exp._train_config("finetune").seed == 1 and exp._train_config("pretrain").seed == 7
    with pytest.raises(click.UsageError, match="finetune.seed must be an integer, got 'one'"):
        build_config(None, overrides=("finetune.seed=one",))


def test_a_setting_added_at_its_default_none_is_no_difference():
    old = {"finetune": {"lr": 1e-3}}
    assert config_differences(old, {"finetune": {"lr": 1e-3, "seed": None}}) == []  # an older run folder resumes
    assert config_differences(old, {"finetune": {"lr": 1e-3, "seed": 1}}) == ["finetune.seed: '<unset>' -> 1"]


def test_init_blend_defaults_to_the_plain_warm_start_and_is_checked_before_training(tmp_path):
    config = build_config(None)
    assert config["finetune"]["init_blend"] is None and init_blend(config) == 1.0
    assert config_differences({"finetune": {"lr": 1e-3}}, {"finetune": {"lr": 1e-3, "init_blend": None}}) == []
    assert init_blend(build_config(None, overrides=("finetune.init_blend=0.5",))) == 0.5
    wrong = build_config(None, overrides=("finetune.init_blend=2",))
    warm = {"ViSA-Flow": arm_with("ViSA-Flow")}
    with pytest.raises(ConfigError, match=r"finetune.init_blend must lie in \[0, 1\]"):
        check_warm_start(wrong, warm)
    with pytest.raises(ConfigError, match=r"finetune.init_blend must lie in \[0, 1\]"):
        Experiment(Run(tmp_path / "wrong", wrong), wrong, warm, echo=lambda _: None).run_all()  # before any stage
    assert not (tmp_path / "wrong" / "train").exists() and not (tmp_path / "wrong" / "features").exists()
    assert check_warm_start(wrong, {"w/o pre": arm_with("w/o pre")}) == {}  # no arm starts from a model: unused
    with pytest.raises(click.UsageError, match="finetune.init_blend must be an integer or a number"):
        build_config(None, overrides=("finetune.init_blend=half",))


def test_init_only_names_modules_of_the_policy_and_is_checked_before_training(tmp_path):
    config = build_config(None)
    assert config["finetune"]["init_only"] is None
    forecast = arm_with("ViSA-Flow", {"flow_forecast": 4})
    arms = {"ViSA-Flow": forecast, "no-flow (GR-1-style)": ARMS["no-flow (GR-1-style)"], "w/o pre": ARMS["w/o pre"]}
    assert warm_start_modules(config, arms) == {"ViSA-Flow": None, "no-flow (GR-1-style)": None}
    image = build_config(None, overrides=('finetune.init_only=["z_norm", "cls_proj", "resampler", "latent_proj"]',))
    assert warm_start_modules(image, arms)["ViSA-Flow"] == ["z_norm", "cls_proj", "resampler", "latent_proj"]
    # one list for every warm arm: each loads the named modules its policy has (flow_head only with the forecast)
    heads = build_config(None, overrides=('finetune.init_only=["blocks", "flow_head"]',))
    assert warm_start_modules(heads, arms) == {"ViSA-Flow": ["blocks", "flow_head"],
                                               "no-flow (GR-1-style)": ["blocks"]}
    with pytest.raises(ConfigError, match=r"none of these is a module of the policy of arm 'no-flow \(GR-1-style\)'"):
        warm_start_modules(build_config(None, overrides=('finetune.init_only=["flow_head"]',)), arms)
    wrong = build_config(None, overrides=('finetune.init_only=["resampeler"]',))
    with pytest.raises(ConfigError, match="no module 'resampeler' in the policy of any warm-started arm .*resampler"):
        Experiment(Run(tmp_path / "wrong", wrong), wrong, arms, echo=lambda _: None).run_all()  # before any stage
    assert not (tmp_path / "wrong" / "features").exists()
    with pytest.raises(click.UsageError, match="finetune.init_only must be a list"):
        build_config(None, overrides=("finetune.init_only=resampler",))
