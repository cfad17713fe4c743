"""Run configuration: defaults, a TOML file, the command's flags, then `--set section.key=value` overrides, in
that order (`build_config`, which every command uses).

The resolved configuration is a plain nested dict written into every run folder (config.toml and
config.json), so a run can be repeated from its folder alone.
"""

from __future__ import annotations

import copy
import difflib
import tomllib
from pathlib import Path
from typing import Any

import click

#: The embedded default: CPU, offline, no weights to download.
DEFAULTS: dict[str, Any] = {
    "seed": 0,
    "device": "cpu",
    "threads": None,  # torch intra-op threads of this process (None: torch's default)
    "train_workers": 1,  # > 1: train and evaluate the arms in that many processes at once (Experiment.run_all)
    "flow": {
        "grounder": "sim",
        "segmenter": "sim",
        "tracker": "lk",
        "encoder": "mae",
        "radius": None,  # None: the encode package's documented default
        "alpha": None,
        "points": None,
        "gripper": False,  # also encode the gripper camera (z_gripper, a second token stream of the policy)
        "grounder_options": {},
        "segmenter_options": {},
        "tracker_options": {},
        "encoder_options": {},
    },
    "language": {"name": "minilm", "options": {}},
    "data": {
        "source": None,  # Something-Something-V2-layout folder (human videos)
        "source_format": "sthv2",
        "source_split": "train",
        "source_stride": 1,
        "source_max_frames": None,
        "source_size": None,
        "robot": None,  # CALVIN-layout folder (robot demos), or a list of them
        "robot_format": "calvin",
        "robot_split": "training",
        "percent": 10,
        # train on the first K robot demos of each task, counted over all robot folders (instead of `percent`), and
        # score stage 2 on the demos past them
        "per_task": None,
    },
    "extract": {"engine": "local", "workers": 2, "z_dtype": "float16"},
    "policy": {"config": "tiny", "overrides": {}},
    # schedules in epochs over the training windows (`steps` caps them); see visaflow-policy's README
    # seed: the stage's training seed (None: the run's `seed`, which also draws the data and the evaluation)
    "pretrain": {"epochs": 50, "steps": None, "batch_size": 32, "lr": 3.6e-4, "logger": None, "seed": None},
    # init_blend: an arm from a stage 1 starts at init_blend * stage 1 + (1 - init_blend) * its fresh initialisation
    # (None: 1, the plain warm start)
    # init_only: the modules whose stage-1 weights the warm start loads, e.g. ["z_norm", "cls_proj", "resampler",
    # "latent_proj"] (the image pathway); the rest start fresh (None: every module)
    "finetune": {"epochs": 100, "steps": None, "batch_size": 32, "lr": 1e-3, "logger": None, "seed": None,
                 "init_blend": None, "init_only": None},
    # tasks / length: sequences of a task subset, `length` tasks long (None / 5: CALVIN's 34 tasks, 5 long)
    "eval": {"env": "playtable", "scene": "D", "sequences": 100, "workers": 1, "videos": 3, "ep_len": 360,
             "tasks": None, "length": 5, "env_options": {}},
    "report": {"fig5_clips": 4, "fig5_rows": 4, "overlay_arms": 1},
}

#: The playtable's articulated tasks: drawer, sliding door, LED and lightbulb (3 task categories, so 3-task chains).
ARTICULATED_TASKS = ["open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led",
                     "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb"]
#: The playtable at the embedded MAE's 128 px, without the unused gripper camera (+71% steps a second), and with the
#: segmentation rendered only at the subtask starts where `sim` grounding reads it (the recorder reads every frame's).
FAST_PLAYTABLE = {"static_size": 128, "gripper_camera": False, "segmentation": "on_demand"}

#: `visaflow demo`: everything generated here, sized for <= 30 minutes on a 2-core CPU (see the README).
DEMO: dict[str, Any] = {
    "demo": {"videos": 200, "video_kind": "playtable", "video_size": 128, "video_frames": [24, 32], "chains": 64,
             "noise": 0.05, "record_workers": 2,
             # each arm's own model config fields (its stage 1's too): the two arms on the flow, and the no-image arm
             # as w/o pre, forecast the tracked entities' motion 4, 8 and 12 steps ahead (the no-flow arm has no
             # tracks; visaflow-cli's README)
             "overrides": {"ViSA-Flow": {"flow_forecast": 4}, "w/o pre": {"flow_forecast": 4},
                           "no image (language + state)": {"flow_forecast": 4}}},
    "threads": 1,
    "train_workers": 2,
    "flow": {"points": 128},
    "pretrain": {"steps": 1500, "batch_size": 32},
    "finetune": {"steps": 2500, "batch_size": 32},
    "eval": {"scene": "D", "sequences": 20, "workers": 2, "videos": 1, "ep_len": 360, "tasks": ARTICULATED_TASKS,
             "length": 3, "env_options": FAST_PLAYTABLE},
}

#: `visaflow demo --quick`: the same path at toy size (< 5 minutes on 2 cores; run by the tests).
DEMO_QUICK: dict[str, Any] = {
    "demo": {"videos": 4, "video_kind": "playtable", "video_size": 64, "video_frames": [12, 16], "chains": 2,
             "noise": 0.05, "record_workers": 1,
             "overrides": {"ViSA-Flow": {"flow_forecast": 4}, "w/o pre": {"flow_forecast": 4},
                           "no image (language + state)": {"flow_forecast": 4}}},
    "threads": 1,
    "train_workers": 2,
    "flow": {"points": 32},
    "pretrain": {"steps": 20, "batch_size": 8},
    "finetune": {"steps": 30, "batch_size": 8},
    "eval": {"scene": "D", "sequences": 2, "workers": 1, "videos": 1, "ep_len": 12,
             "tasks": ["open_drawer", "turn_on_led"], "length": 2, "env_options": FAST_PLAYTABLE},
    "report": {"fig5_clips": 2, "fig5_rows": 3},
}


#: `visaflow realworld`: the paper's real-world experiment on the MuJoCo Franka scene, at the paper's demo counts.
REALWORLD: dict[str, Any] = {
    "realworld": {
        "videos": 100, "video_size": 200, "video_frames": [24, 32],
        "demos": {"move_container": 46, "pick_eggplant": 54, "move_container->pick_eggplant": 50},
        "noise": 0.05, "start_noise": 0.0,
        # DART-style pushes while recording (per-step rate; visaflow_envs.franka.recording.Pushes): off, since at 0.1
        # they measured no gain over the two seeds (the cli README's "Pushes while recording")
        "pushes": 0.0,
        "workers": 2,  # processes that record, extract, train and evaluate at once (one setting or arm each)
        "arms": ["ViSA-Flow", "GR-MG", "Diffusion Policy"],  # the arms trained and evaluated on every setting
        # each arm's own model config fields (its stage 1's too): ViSA-Flow reads its flow as per-entity tokens and
        # learns to act without image features half the time (the cli README's "Why PickEggplant fails, measured"),
        # and executes ACT's temporal ensemble of its chunks (the README's "Temporal ensembling, measured")
        "overrides": {"ViSA-Flow": {"flow_tokens": True, "flow_axis": True, "z_dropout": 0.5, "temporal_ensemble": 0.01}},
        # the paper fine-tunes 30 epochs on the single-stage tasks, 50 on the long-horizon one
        "epochs": {"single": 30, "sequence": 50},
        "mae": {"epochs": 4, "batch_size": 64, "max_frames": 3000, "lr": 1.5e-3,
                "config": {"image_size": 96, "hidden_size": 128, "num_hidden_layers": 3, "num_attention_heads": 4,
                           "intermediate_size": 512}},
    },
    "diffusion": {"overrides": {}},  # DiffusionConfig fields of the `diffusion` arm
    "threads": 1,
    "flow": {"points": 128},
    "data": {"percent": 100},
    "pretrain": {"steps": 400, "batch_size": 32},
    "finetune": {"batch_size": 32},
    "eval": {"env": "franka", "scene": "D", "videos": 1, "ep_len": 360},
}

#: `visaflow realworld --quick`: the same path at toy size (well under 3 minutes on 2 cores; run by the tests).
REALWORLD_QUICK: dict[str, Any] = {
    "realworld": {
        "videos": 4, "video_size": 200, "video_frames": [12, 14],
        "demos": {"move_container": 1, "pick_eggplant": 1, "move_container->pick_eggplant": 1},
        "mae": {"epochs": 1, "batch_size": 32, "max_frames": 128,
                "config": {"image_size": 64, "hidden_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
                           "intermediate_size": 256, "decoder_hidden_size": 64, "decoder_num_hidden_layers": 1,
                           "decoder_intermediate_size": 128}},
    },
    "diffusion": {"overrides": {"pred_horizon": 8, "action_horizon": 8, "down_dims": [16, 32], "cond_dim": 32,
                                "step_embed_dim": 16, "inference_steps": 3}},
    "flow": {"points": 16},
    "pretrain": {"steps": 4, "batch_size": 8},
    "finetune": {"steps": 4, "batch_size": 8},
    "eval": {"ep_len": 2},
}

#: `visaflow reproduce`: the paper's Tables I-III analogue at CALVIN's sizes (all 34 tasks, the first-K-per-task rule,
#: 1000 sequences of EP_LEN 360), sized for a GPU or a long CPU run (the estimate is in the README).
REPRODUCE: dict[str, Any] = {
    "reproduce": {
        "videos": 2000, "video_size": 200, "video_frames": [24, 32],
        "tasks": None,  # None: all 34 CALVIN tasks
        "noise": 0.05,
        "workers": 2,  # processes that record demos (one task group each) and render hand videos
        "max_per_task": None,  # cap on the demos recorded per task (None: what the largest fraction needs)
        "setting": "abc-d", "fraction": 10.0,  # set by --setting / --fraction
    },
    "threads": 1,
    "flow": {"points": 128},
    "pretrain": {"steps": 20000},
    "finetune": {"steps": 30000},
    "eval": {"sequences": 1000, "workers": 2, "videos": 1, "ep_len": 360},
}

#: `visaflow reproduce --quick`: the same path at toy size (2 tasks, 1 demo a task, 1 sequence; run by the tests).
REPRODUCE_QUICK: dict[str, Any] = {
    "reproduce": {"videos": 4, "video_frames": [12, 14], "tasks": ["open_drawer", "turn_on_led"], "workers": 1,
                  "max_per_task": 1},
    "flow": {"points": 16},
    "pretrain": {"steps": 4, "batch_size": 8},
    "finetune": {"steps": 4, "batch_size": 8},
    "eval": {"sequences": 1, "workers": 1, "videos": 0, "ep_len": 4},
    "report": {"fig5_clips": 2, "fig5_rows": 2},
}


class ConfigError(ValueError):
    """A configuration file or override is malformed."""


#: Sections whose keys are free (plugin options, policy config overrides, the demo MAE's ViTMAEConfig).
FREE_SECTIONS = ("grounder_options", "segmenter_options", "tracker_options", "encoder_options", "options",
                 "overrides", "config", "env_options")

#: Types of the keys whose default is None (anything else takes the type of its default).
OPTIONAL_TYPES: dict[str, tuple[type, ...]] = {
    "threads": (int,), "flow.radius": (int, float), "flow.alpha": (int, float), "flow.points": (int,),
    "data.source": (str,), "data.robot": (str, list), "data.source_max_frames": (int,), "data.source_size": (int,),
    "data.per_task": (int,), "pretrain.steps": (int,), "finetune.steps": (int,),
    "pretrain.logger": (str,), "finetune.logger": (str,), "pretrain.seed": (int,), "finetune.seed": (int,),
    "finetune.init_blend": (int, float), "finetune.init_only": (list,),
    "eval.tasks": (list,),
    "reproduce.tasks": (list,), "reproduce.max_per_task": (int,),
}

_TYPE_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list",
               dict: "a section"}


def _accepts(types: tuple[type, ...], value: Any) -> bool:
    if isinstance(value, bool):
        return bool in types
    if isinstance(value, int) and float in types:
        return True
    return isinstance(value, types)


def check(config: dict[str, Any], schema: dict[str, Any], prefix: str = "") -> None:
    """Every key of `config` must exist in `schema` (the defaults it was resolved from) with a value of the
    default's type (OPTIONAL_TYPES where the default is None); FREE_SECTIONS take any keys. A ConfigError
    names the first offending key, with the nearest known key or the expected type."""
    for key, value in config.items():
        name = f"{prefix}{key}"
        if key not in schema:
            known = [f"{prefix}{k}" for k in schema]
            near = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
            hint = f"did you mean {near[0]}?" if near else f"known keys here: {', '.join(known)}"
            raise ConfigError(f"unknown configuration key {name!r}: {hint}")
        default = schema[key]
        if isinstance(default, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{name} is a section ({', '.join(default) or 'free keys'}); got {value!r}")
            if key not in FREE_SECTIONS:
                check(value, default, f"{name}.")
            continue
        if value is None:
            continue
        types = OPTIONAL_TYPES.get(name, (object,)) if default is None else (type(default),)
        if not _accepts(types, value):
            want = " or ".join(_TYPE_NAMES.get(t, t.__name__) for t in types)
            raise ConfigError(f"{name} must be {want}, got {value!r}")


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """A copy of `base` with `update` merged in recursively (dicts merge, everything else replaces)."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """'flow.radius=6' -> (['flow', 'radius'], 6); values parse as TOML, else stay strings."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def set_path(config: dict[str, Any], path: list[str], value: Any) -> None:
    node = config
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"cannot set {'.'.join(path)}: {part} is not a section")
    node[path[-1]] = value


def resolve(config_file: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
            base: dict[str, Any] | None = None) -> dict[str, Any]:
    """Defaults (or `base`), then the TOML file, then overrides."""
    config = copy.deepcopy(base if base is not None else DEFAULTS)
    if config_file is not None:
        path = Path(config_file)
        try:
            config = deep_merge(config, tomllib.loads(path.read_text()))
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
    for text in overrides:
        set_path(config, *parse_override(text))
    return config


def build_config(base: dict[str, Any] | None, *, config_file=None, overrides=(), grounder=None, segmenter=None, tracker=None,
                 encoder=None, language=None, env_name=None, scene=None, stage_options=(), source=None, robot=(),
                 device=None, seed=None, **_: Any) -> dict[str, Any]:
    """Defaults (or `base`) -> TOML file -> flags -> --set overrides, checked (`check`); a click.UsageError names
    what is wrong."""
    from visaflow_cli.options import split_options

    try:
        config = resolve(config_file, (), base=base)
        flow = config["flow"]
        for key, value in (("grounder", grounder), ("segmenter", segmenter), ("tracker", tracker), ("encoder", encoder)):
            if value is not None:
                flow[key] = value
        if language is not None:
            config["language"]["name"] = language
        for key, value in (("env", env_name), ("scene", scene)):
            if value is not None:
                config["eval"][key] = value
        for stage, options in split_options(stage_options).items():
            section = ["language", "options"] if stage == "language" else ["flow", f"{stage}_options"]
            for key, value in options.items():
                set_path(config, [*section, key], value)
        if source is not None:
            config["data"]["source"] = source
        if robot:
            config["data"]["robot"] = list(robot)
        if device is not None:
            config["device"] = device
        if seed is not None:
            config["seed"] = seed
        for text in overrides:
            set_path(config, *parse_override(text))
        check(config, base if base is not None else DEFAULTS)
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from exc
    return config


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_drop_none(v) for v in value]
    return value


def to_toml(config: dict[str, Any]) -> str:
    """The configuration as TOML (tomli-w). TOML has no null: keys whose value is None are left out, so reading
    the file back over the defaults it was resolved from (`resolve(file, base=...)`) gives the same config."""
    import tomli_w

    return tomli_w.dumps(_drop_none(config))
