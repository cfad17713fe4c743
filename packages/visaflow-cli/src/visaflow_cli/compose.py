"""Composition by plugin name: flow specs, early validation, the experiment stages and their arms.

An experiment is a set of *arms* (rows of a results table). Each arm names a flow *variant* (which
features it trains on) and whether it starts from stage 1:

    extract(human, variant) -> pretrain(variant) --init--> finetune(arm) <- extract(robot, variant)
                                                                |
                                                          evaluate(arm) -> results

Every step is a `Run.stage` (resumable: a finished stage with the same inputs is skipped) and writes
under the run folder: features/<domain>-<variant>/, train/pretrain-<variant>/, train/finetune-<arm>/,
eval/<arm>/. Arms that share a variant share its extractions and its stage-1 model.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import logging
import math
import os
import re
import shutil
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger("visaflow")

#: Switches on the one ViSA-Flow path (visaflow_encode.pipeline), per flow variant.
VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "no_seg": {"use_segmentation": False},  # w/o Seg: grid points over the whole image
    "no_trace": {"tracker": "static"},  # w/o Trace: the frame-0 mask held
    "no_hand": {"manipulator": False},  # w/o Hand: no manipulator entity
    # no flow at all (GR-1-style features z = phi(o_t)): alpha 0 makes Eq. 2 the identity; the grid and
    # the static tracker keep the (unused) tracking free
    "no_flow": {"use_segmentation": False, "tracker": "static", "alpha": 0.0},
}

#: Arms: the flow variant they train on and whether stage 2 starts from that variant's stage-1 model.
ARMS: dict[str, dict[str, Any]] = {
    "ViSA-Flow": {"variant": "full", "pretrain": True},
    "w/o pre": {"variant": "full", "pretrain": False},
    "w/o Seg": {"variant": "no_seg", "pretrain": True},
    "w/o Trace": {"variant": "no_trace", "pretrain": True},
    "w/o Hand": {"variant": "no_hand", "pretrain": True},
    "no-flow (GR-1-style)": {"variant": "no_flow", "pretrain": True},
}

EXPERIMENTS: dict[str, list[str]] = {
    "run": ["ViSA-Flow"],
    "ablate": ["ViSA-Flow", "w/o pre", "w/o Seg", "w/o Trace", "w/o Hand"],
    "demo": ["ViSA-Flow", "w/o pre", "no-flow (GR-1-style)"],
}

#: config key (flow.<key>) -> registry kind
FLOW_KINDS = {"grounder": "grounder", "segmenter": "segmenter", "tracker": "tracker", "encoder": "encoder"}


class SetupError(RuntimeError):
    """Something the run needs is missing; raised before any long work, listing every problem."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"cannot start: {len(problems)} problem(s) found before any work was done:\n{lines}")


def scale_arms(fractions: Iterable[float]) -> dict[str, dict[str, Any]]:
    """Table III arms: the full method with the first-K-per-task rule of each percentage of CALVIN ABC."""
    return {f"{p:g}%": {"variant": "full", "pretrain": True, "percent": float(p)} for p in fractions}


def slug(name: str) -> str:
    """Folder-safe arm name: 'w/o Seg' -> 'wo-seg'."""
    return re.sub(r"[^a-z0-9%.]+", "-", name.lower().replace("w/o", "wo")).strip("-").replace("%", "pct")


def flow_spec(config: dict[str, Any], variant: str = "full") -> dict[str, Any]:
    """`FlowPipeline.from_registry` keyword arguments of a variant (JSON-able; no entity parser yet)."""
    from visaflow_encode.pipeline import DEFAULT_ALPHA, DEFAULT_NUM_POINTS, DEFAULT_RADIUS

    if variant not in VARIANTS:
        raise ValueError(f"unknown flow variant {variant!r}; variants: {', '.join(VARIANTS)}")
    f = config["flow"]
    spec = {
        "grounder": f["grounder"], "segmenter": f["segmenter"], "tracker": f["tracker"], "encoder": f["encoder"],
        "grounder_options": copy.deepcopy(f.get("grounder_options", {})),
        "segmenter_options": copy.deepcopy(f.get("segmenter_options", {})),
        "tracker_options": copy.deepcopy(f.get("tracker_options", {})),
        "encoder_options": copy.deepcopy(f.get("encoder_options", {})),
        "radius": DEFAULT_RADIUS if f.get("radius") is None else float(f["radius"]),
        "alpha": DEFAULT_ALPHA if f.get("alpha") is None else float(f["alpha"]),
        "num_points": DEFAULT_NUM_POINTS if f.get("points") is None else int(f["points"]),
        "use_segmentation": bool(f.get("use_segmentation", True)),
        "manipulator": bool(f.get("manipulator", True)),
        "gripper": bool(f.get("gripper", False)),
    }
    spec.update(VARIANTS[variant])
    if spec["tracker"] == "static":
        spec["tracker_options"] = {}
    if config.get("device", "cpu") != "cpu" and "device" not in spec["encoder_options"]:
        spec["encoder_options"]["device"] = config["device"]
    return spec


def _plugins_of(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(kind, name, options) of every plugin a spec builds."""
    keys = ["tracker", "encoder"] + (["grounder", "segmenter"] if spec["use_segmentation"] else [])
    return [(FLOW_KINDS[k], spec[k], spec[f"{k}_options"]) for k in keys]


def _plugin_key(kind: str, name: str, options: dict[str, Any]) -> str:
    return json.dumps([kind, name, options], sort_keys=True, default=str)


def build_pipeline(spec: dict[str, Any], plugins: dict[str, Any] | None = None):
    """A FlowPipeline for `spec`, reusing already built plugin objects from `plugins` (filled in place)."""
    from visaflow_core import registry
    from visaflow_encode.pipeline import FlowPipeline
    from visaflow_ground import entities

    plugins = {} if plugins is None else plugins

    def get(key: str):
        if not (key in ("grounder", "segmenter") and not spec["use_segmentation"]):
            k = _plugin_key(FLOW_KINDS[key], spec[key], spec[f"{key}_options"])
            if k not in plugins:
                plugins[k] = registry.create(FLOW_KINDS[key], spec[key], **spec[f"{key}_options"])
            return plugins[k]
        return None

    return FlowPipeline(get("grounder"), get("segmenter"), get("tracker"), get("encoder"),
                        radius=spec["radius"], alpha=spec["alpha"], num_points=spec["num_points"],
                        use_segmentation=spec["use_segmentation"], manipulator=spec["manipulator"], entities=entities,
                        gripper=bool(spec.get("gripper", False)))


def robot_roots(config: dict[str, Any]) -> list[Path]:
    robot = config["data"].get("robot")
    if robot is None:
        return []
    return [Path(r) for r in ([robot] if isinstance(robot, (str, os.PathLike)) else robot)]


def check_data(config: dict[str, Any], source: bool, robot: bool) -> list[str]:
    """Problems with the data folders (missing, wrong layout), each with how to produce the data."""
    problems = []
    data = config["data"]
    if source:
        if not data.get("source"):
            problems.append("no human-video dataset: pass --source DIR (Something-Something-V2 layout) or set "
                            "data.source; generate one with `visaflow videos generate --n 200 --out DIR`")
        else:
            from visaflow_core.datasets.sthv2 import SthV2Dataset

            try:
                SthV2Dataset(data["source"], data.get("source_split", "train"))
            except Exception as exc:  # noqa: BLE001 - reported with the others
                problems.append(f"data.source {data['source']}: {exc} (generate one with "
                                f"`visaflow videos generate --n 200 --out {data['source']}`)")
    if robot:
        roots = robot_roots(config)
        if not roots:
            problems.append("no robot dataset: pass --robot DIR (CALVIN layout) or set data.robot; record one with "
                            "`visaflow data generate --env playtable --scenes A,B,C --per-task 2 --out DIR`")
        from visaflow_core.datasets.calvin import CalvinDataset

        for root in roots:
            try:
                CalvinDataset(root, data.get("robot_split", "training"))
            except Exception as exc:  # noqa: BLE001
                problems.append(f"data.robot {root}: {exc} (record one with `visaflow data generate --env playtable "
                                f"--scenes A,B,C --per-task 2 --out {root}`)")
    return problems


#: Plugin options that name weights (a local path or a hub id).
WEIGHT_OPTIONS = ("weights", "checkpoint", "config", "text_encoder", "repo")


def missing_paths(options: dict[str, Any]) -> list[tuple[str, str]]:
    """(option, value) of weight options that are neither an existing path nor a hub id ('org/name')."""
    out = []
    for option in WEIGHT_OPTIONS:
        value = options.get(option)
        if not isinstance(value, str) or value in ("", "random", "embedded"):
            continue
        parts = value.split("/")
        hub_id = len(parts) == 2 and all(parts) and not value.startswith((".", "/", "~"))
        if not hub_id and not Path(value).expanduser().exists():
            out.append((option, value))
    return out


def validate(config: dict[str, Any], variants: Iterable[str], *, source: bool = True, robot: bool = True,
             evaluate: bool = True, defer_encoder: bool = False, build: bool = True) -> dict[str, Any]:
    """Check everything a run needs before any long work; returns the built plugins for reuse.

    Names: every flow plugin of every variant, the language encoder, the env. Weights: each distinct
    plugin is built once (that resolves its local path or hub id; a missing file raises the plugin's own
    WeightsNotFoundError with instructions). defer_encoder: the encoder's weights are produced by the
    run itself (the demo's MAE), so only its name is checked. Raises SetupError listing every problem.
    """
    from visaflow_core import registry

    problems: list[str] = []
    plugins: dict[str, Any] = {}
    specs = [flow_spec(config, v) for v in dict.fromkeys(variants)]
    wanted: dict[str, tuple[str, str, dict, str]] = {}
    for spec in specs:
        for kind, name, options in _plugins_of(spec):
            wanted.setdefault(_plugin_key(kind, name, options), (kind, name, options, kind))
    lang = config["language"]
    wanted[_plugin_key("language", lang["name"], lang.get("options", {}))] = ("language", lang["name"],
                                                                               lang.get("options", {}), "language")
    for key, (kind, name, options, _) in wanted.items():
        if name not in registry.names(kind):
            available = ", ".join(registry.names(kind)) or "none installed"
            problems.append(f"unknown {kind} {name!r}; available: {available} (`visaflow plugins list`)")
            continue
        if kind == "encoder" and defer_encoder:
            continue
        section = "language.options" if kind == "language" else f"flow.{kind}_options"
        hint = f"[set its options with `-o {kind}.KEY=VALUE` or `--set {section}.KEY=VALUE`]"
        missing = missing_paths(options)
        problems += [f"{kind} {name!r}: {option}={value} does not exist {hint}" for option, value in missing]
        if not build:
            continue
        try:
            plugins[key] = registry.create(kind, name, **options)
        except Exception as exc:  # noqa: BLE001 - every problem is reported at once
            if not any(str(value) in str(exc) for _, value in missing):
                problems.append(f"{kind} {name!r}: {type(exc).__name__}: {exc} {hint}")
    if evaluate:
        env = config["eval"]["env"]
        if env not in registry.names("env"):
            problems.append(f"unknown env {env!r}; available: {', '.join(registry.names('env'))}")
        elif env == "franka":
            problems.append("env 'franka' runs its own protocol: evaluate there with `visaflow eval --env franka`")
    problems += check_data(config, source, robot)
    problems += check_engines(config, evaluate)
    if problems:
        raise SetupError(problems)
    return plugins


def check_engines(config: dict[str, Any], evaluate: bool = True) -> list[str]:
    """Optional engines the configuration chooses (Ray for extract.engine=ray or eval.workers > 1) must import;
    each problem names the extra that installs it and the setting that avoids it."""
    import importlib.util

    wants = []
    if config.get("extract", {}).get("engine", "local") == "ray":
        wants.append(("extract.engine=ray", "visaflow-encode[ray]", "--set extract.engine=local"))
    if evaluate and int(config["eval"].get("workers", 1)) > 1:
        wants.append((f"eval.workers={config['eval']['workers']}", "visaflow-envs[ray]", "--set eval.workers=1"))
    if not wants or importlib.util.find_spec("ray") is not None:
        return []
    return [f"{setting} needs Ray, which is not installed: pip install '{extra}' (or {avoid})" for setting, extra, avoid in wants]


class AgentFactory:
    """policy_factory(env, seed) for `evaluate_multistep`: the `visaflow` agent over a streaming featurizer.

    Picklable (Ray workers build their own copy); the pipeline and agent are built once per process.
    overlay=True wraps the agent so each step also records a flow-overlay frame (see report.py).
    """

    def __init__(self, run_dir: str, spec: dict[str, Any], language: dict[str, Any], device: str = "cpu",
                 overlay: bool = False):
        self.run_dir, self.spec, self.language, self.device, self.overlay = run_dir, spec, language, device, overlay
        self._agent = None

    def __call__(self, env, seed: int):
        if self._agent is None:
            from visaflow_core import registry
            from visaflow_encode.pipeline import StreamingFlow

            from visaflow_cli.report import OverlayAgent

            featurizer = StreamingFlow(build_pipeline(self.spec), domain="robot")
            language = registry.create("language", self.language["name"], **self.language.get("options", {}))
            agent = registry.create("policy", "visaflow", run_dir=self.run_dir, featurizer=featurizer,
                                    language=language, device=self.device)
            self._agent = OverlayAgent(agent, featurizer) if self.overlay else agent
        self._agent.entity_names = getattr(env, "entity_names", None)
        if self.overlay:
            self._agent.agent.entity_names = self._agent.entity_names
        return self._agent


def make_env(env_name: str, scene: str, render: bool = True):
    """env_factory(render=...) for `evaluate_multistep`."""
    from visaflow_core import registry

    return registry.create("env", env_name, scene=scene, render=render)


def apply_threads(config: dict[str, Any]) -> None:
    """torch.set_num_threads(config["threads"]) when set (1 keeps small models fast on a shared CPU)."""
    if config.get("threads"):
        import torch

        torch.set_num_threads(int(config["threads"]))


class Experiment:
    """The stages of one run folder for a set of arms; see the module docstring."""

    def __init__(self, run, config: dict[str, Any], arms: dict[str, dict[str, Any]],
                 echo: Callable[[str], None] = print, plugins: dict[str, Any] | None = None):
        self.run, self.config, self.arms, self.echo = run, config, arms, echo
        self.plugins = {} if plugins is None else plugins
        self._language = None
        apply_threads(config)

    # -- helpers ---------------------------------------------------------------------------------

    @property
    def language(self):
        if self._language is None:
            from visaflow_core import registry

            lang = self.config["language"]
            key = _plugin_key("language", lang["name"], lang.get("options", {}))
            if key not in self.plugins:
                self.plugins[key] = registry.create("language", lang["name"], **lang.get("options", {}))
            self._language = self.plugins[key]
        return self._language

    def _stage(self, name: str, folder: Path | None, key: Any, fn: Callable[[], dict | None]) -> dict:
        """run.stage, and a folder whose stage last ran with other inputs is cleared first (no stale resume)."""
        key = json.loads(json.dumps(key, default=str))
        if folder is not None:
            marker = folder / ".stage-key.json"
            stale = folder.exists() and (not marker.exists() or json.loads(marker.read_text()) != key)
            if stale and (self.run.done(name) is not None or marker.exists()):
                log.info("%s: inputs changed, clearing %s", name, folder)
                shutil.rmtree(folder)

            def wrapped():
                folder.mkdir(parents=True, exist_ok=True)
                marker.write_text(json.dumps(key))
                return fn()

            return self.run.stage(name, wrapped, key)
        return self.run.stage(name, fn, key)

    def robot_percent(self) -> float | None:
        """The robot clips to extract: the largest percentage any arm uses (None: every annotation)."""
        percents = [a["percent"] for a in self.arms.values() if a.get("percent") is not None]
        return max(percents) if percents else self.config["data"].get("percent")

    def _clips(self, domain: str) -> tuple[Iterator, int]:
        data = self.config["data"]
        if domain == "human":
            from visaflow_core.datasets.sthv2 import SthV2Dataset

            ds = SthV2Dataset(data["source"], data.get("source_split", "train"), stride=data.get("source_stride", 1),
                              max_frames=data.get("source_max_frames"), size=data.get("source_size"))
            return ds.iter_clips(), len(ds)
        from visaflow_core.datasets.calvin import CalvinDataset, select_split

        chosen = []
        per_task = data.get("per_task")
        percent = None if per_task else self.robot_percent()
        for root in robot_roots(self.config):
            ds = CalvinDataset(root, data.get("robot_split", "training"))
            chosen += [(root.name, ds, a) for a in select_split(ds.annotations, percent=percent, per_task=per_task)]

        def clip(folder: str, ds, annotation):
            # CALVIN clip ids (<split>_<start>_<end>) are unique within one folder only: prefix the folder
            found = ds.clip(annotation)
            return dataclasses.replace(found, clip_id=f"{folder}-{found.clip_id}")

        return (clip(*c) for c in chosen), len(chosen)

    # -- stages ----------------------------------------------------------------------------------

    def features(self, domain: str, variant: str) -> Path:
        """Extract the `domain` ("human" / "robot") clips with the flow `variant` -> feature store folder."""
        from visaflow_encode.extract import extract

        spec = flow_spec(self.config, variant)
        data = self.config["data"]
        source = ([data["source"], data.get("source_split"), data.get("source_stride"), data.get("source_max_frames"),
                   data.get("source_size")] if domain == "human"
                  else [[str(r) for r in robot_roots(self.config)], data.get("robot_split"), self.robot_percent(),
                        data.get("per_task")])
        out = self.run.path("features", f"{domain}-{variant}")
        ex = self.config.get("extract", {})

        def fn():
            clips, total = self._clips(domain)
            engine = ex.get("engine", "local")
            if engine == "ray":
                from visaflow_ground import entities

                summary = extract(clips, out, {**spec, "entities": entities}, engine="ray",
                                  num_workers=int(ex.get("workers", 2)), z_dtype=ex.get("z_dtype", "float16"),
                                  total=total, meta={"domain": domain, "variant": variant})
            else:
                summary = extract(clips, out, spec, pipeline=build_pipeline(spec, self.plugins), engine="local",
                                  z_dtype=ex.get("z_dtype", "float16"), total=total,
                                  meta={"domain": domain, "variant": variant})
            self.echo(f"features {domain}-{variant}: {summary['stored']} clips, {summary['warnings']} warnings, "
                      f"{len(summary['rejected'])} rejected, {summary['seconds']:.1f} s")
            return {"path": str(out), **{k: summary[k] for k in ("stored", "written", "warnings", "rejected", "seconds")}}

        self._stage(f"extract-{domain}-{variant}", out, {"spec": spec, "source": source, "extract": ex}, fn)
        return out

    def _train_config(self, stage: str):
        from visaflow_policy.trainer import TrainConfig

        section = self.config[stage]
        steps = section.get("steps")
        extra = {k: section[k] for k in ("warmup_fraction", "holdout", "weight_decay") if section.get(k) is not None}
        return TrainConfig.for_stage(
            stage, epochs=float(section["epochs"]), max_steps=int(steps) if steps else None,
            batch_size=int(section["batch_size"]), lr=float(section["lr"]), seed=int(self.config["seed"]),
            device=self.config.get("device", "cpu"), log_every=10 if not steps else max(1, min(10, int(steps) // 20)),
            checkpoint_every=500 if not steps else max(1, int(steps) // 2), eval_windows=256, **extra,
        )

    def _write_flow(self, model_dir: Path, variant: str) -> None:
        """MODEL_DIR/flow.json: the flow spec and language the features were made with (read by `visaflow eval`)."""
        (model_dir / "flow.json").write_text(json.dumps(
            {"spec": flow_spec(self.config, variant), "language": self.config["language"], "variant": variant},
            indent=2, default=str))

    def _model_config(self):
        from visaflow_policy.configuration import VisaFlowConfig

        policy = self.config["policy"]
        overrides = {"gripper_stream": bool(self.config["flow"].get("gripper", False)), **policy.get("overrides", {})}
        return VisaFlowConfig.preset(policy.get("config", "tiny"), **overrides)

    def pretrain(self, variant: str) -> Path:
        """Stage 1 (Eq. 3) on the human-video features of `variant` -> model folder."""
        from visaflow_policy.trainer import pretrain

        store = self.features("human", variant)
        out = self.run.path("train", f"pretrain-{variant}")
        train = self._train_config("pretrain")

        def fn():
            info = pretrain([store], out, config=self._model_config(), train=train, language=self.language)
            self._write_flow(out, variant)
            end = info["eval_end"]
            self.echo(f"stage 1 ({variant}): {info['steps']} steps on {info['windows']} windows; scored on "
                      f"{info['eval_on']}: [OBS] MSE {end['obs']:.4f} (copy-current z "
                      f"{end['baseline_obs_copy_current_z']:.4f})")
            return {"path": str(out), "steps": info["steps"], "eval_start": info["eval_start"],
                    "eval_end": info["eval_end"], "wall_s": info.get("wall_s")}

        key = {"store": self.run.done(f"extract-human-{variant}")["key"], "train": train.to_dict(),
               "policy": self.config["policy"], "language": self.config["language"]}
        self._stage(f"pretrain-{variant}", out, key, fn)
        return out

    def finetune(self, arm: str) -> Path:
        """Stage 2 (Eq. 4) of `arm` on the robot features of its variant: from the arm's 'init' folder, else
        from its variant's stage 1 when 'pretrain' is on, else from scratch."""
        from visaflow_core.datasets.calvin import per_task_for_percent
        from visaflow_policy.trainer import finetune

        spec = self.arms[arm]
        variant = spec["variant"]
        init = spec.get("init")
        if init is None and spec.get("pretrain"):
            init = self.pretrain(variant)
        store = self.features("robot", variant)
        out = self.run.path("train", f"finetune-{slug(arm)}")
        train = self._train_config("finetune")
        per_task = per_task_for_percent(spec["percent"]) if spec.get("percent") is not None else None

        def fn():
            info = finetune([store], out, init=init, config=self._model_config(), train=train, language=self.language,
                            per_task=per_task)
            self._write_flow(out, variant)
            end = info["eval_end"]
            self.echo(f"stage 2 ({arm}): {info['steps']} steps ({info['epochs']:.0f} epochs) on {info['clips']} clips "
                      f"/ {info['windows']} windows" + (f", from {init}" if init else ", from scratch"))
            self.echo(f"  scored on {info['eval_on']}: arm Smooth L1 {end['arm']:.4f} (task-mean action "
                      f"{end['baseline_arm_task_mean']:.4f}), gripper BCE {end['gripper']:.4f} (task mean "
                      f"{end['baseline_gripper_task_mean']:.4f}), [OBS] MSE {end['obs']:.4f} (copy-current z "
                      f"{end['baseline_obs_copy_current_z']:.4f})")
            self._plot_actions(out, store, info)
            return {"path": str(out), "steps": info["steps"], "clips": info["clips"], "eval_end": info["eval_end"],
                    "init": str(init) if init else None, "wall_s": info.get("wall_s")}

        key = {"store": self.run.done(f"extract-robot-{variant}")["key"], "init": str(init) if init else None,
               "init_key": self.run.done(f"pretrain-{variant}")["key"] if spec.get("init") is None and spec.get("pretrain") else None,
               "train": train.to_dict(), "per_task": per_task, "policy": self.config["policy"],
               "language": self.config["language"]}
        self._stage(f"finetune-{slug(arm)}", out, key, fn)
        return out

    def _plot_actions(self, model_dir: Path, store: Path, info: dict[str, Any]) -> None:
        """MODEL_DIR/action_predictions.png (+ .json R^2) on up to 3 held-out clips (else training clips, so named)."""
        from visaflow_core.featurestore import FeatureStore

        from visaflow_cli.report import action_predictions

        held = info.get("held_out_clips") or []
        clips = held[:3] if held else [cid for _, cid in zip(range(3), FeatureStore(store).clip_ids)]
        kind = "held-out" if held else "training"
        scores = action_predictions(model_dir, store, clips, self.language, model_dir / "action_predictions.png",
                                    label=f"{kind} clips")
        (model_dir / "action_predictions.json").write_text(json.dumps(
            {"clips": "held out" if held else "training (none held out)", "r2": scores}, indent=2))
        dims = next(iter(scores.values()))
        means = {d: [r[d] for r in scores.values() if not math.isnan(r[d])] for d in dims}
        self.echo(f"  predicted vs expert actions, mean R^2 over {len(scores)} {kind} clips: " + ", ".join(f"{d} {sum(v) / len(v):.2f}" if v else f"{d} -" for d, v in means.items())
                  + f" -> {model_dir / 'action_predictions.png'}")

    def agent_factory(self, arm: str, overlay: bool = False) -> AgentFactory:
        model = self.run.path("train", f"finetune-{slug(arm)}")
        return AgentFactory(str(model), flow_spec(self.config, self.arms[arm]["variant"]), self.config["language"],
                            self.config.get("device", "cpu"), overlay=overlay)

    def evaluate(self, arm: str) -> dict[str, Any]:
        """CALVIN's multistep protocol for the finetuned `arm` -> compact metrics dict."""
        from visaflow_envs.calvin.evaluate import evaluate_multistep

        model = self.finetune(arm)
        ev = self.config["eval"]
        out = self.run.path("eval", slug(arm))

        def fn():
            # out_dir: the protocol's results.md / success_rates.png, and its sequences.jsonl journal, so a killed
            # evaluation resumes at its next sequence; results.json is rewritten below without the sequences
            results = evaluate_multistep(functools.partial(make_env, ev["env"], ev["scene"]), self.agent_factory(arm),
                                         sequences=int(ev["sequences"]), seed=int(self.config["seed"]),
                                         workers=int(ev["workers"]), out_dir=out, videos=0, progress=True,
                                         ep_len=int(ev["ep_len"]), render=True, label=arm)
            (out / "sequences.json").write_text(json.dumps(results["sequence_results"], indent=1, default=str))
            compact = {k: v for k, v in results.items() if k != "sequence_results"}
            (out / "results.json").write_text(json.dumps(compact, indent=2, default=str))
            return compact

        key = {"model": self.run.done(f"finetune-{slug(arm)}")["key"], "eval": ev, "seed": self.config["seed"],
               "path": str(model)}
        return self._stage(f"eval-{slug(arm)}", out, key, fn)

    def run_all(self) -> dict[str, dict[str, Any]]:
        """Every arm through evaluation -> {arm: metrics}; with eval.workers > 1 one local Ray serves every arm."""
        workers = int(self.config["eval"]["workers"])
        started = False
        if workers > 1 and any(self.run.done(f"eval-{slug(arm)}") is None for arm in self.arms):
            import ray
            from visaflow_envs.calvin.evaluate import start_local_ray

            if not ray.is_initialized():
                start_local_ray(ray, workers)
                started = True
        try:
            return {arm: self.evaluate(arm) for arm in self.arms}
        finally:
            if started:
                ray.shutdown()
