"""The stage runner: Experiment runs one run folder's stages for a set of arms.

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

import dataclasses
import functools
import json
import logging
import math
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from visaflow_cli.config import ConfigError
from visaflow_cli.experiment.catalogue import flow_spec, slug
from visaflow_cli.experiment.factories import (
    AgentFactory,
    apply_threads,
    build_pipeline,
    make_env,
    map_in_processes,
    plugin_key,
    robot_roots,
)

log = logging.getLogger("visaflow")


def select_robot_demos(roots: list[Path], split: str, percent: float | None = None,
                       per_task: int | None = None) -> list[tuple[str, Any, Any]]:
    """The robot demos an experiment trains on -> [(folder name, CalvinDataset, annotation)], in folder order.

    CALVIN's first-K-per-task rule (`select_split`) runs once over the folders' annotations in that order, so K is
    the number of a task's demos in all: the demo's recording shards each hold every task, and a rule per folder
    would take K from each."""
    from visaflow_core.datasets.calvin import CalvinDataset, select_split

    pool = []
    for root in roots:
        ds = CalvinDataset(root, split)
        pool += [(root.name, ds, a) for a in ds.annotations]
    kept = {id(a) for a in select_split([a for *_, a in pool], percent=percent, per_task=per_task)}
    return [c for c in pool if id(c[2]) in kept]


def _flow_line(end: dict[str, float]) -> str:
    """', flow forecast MSE x (no motion y)' for a model that forecasts the flow, else ''."""
    return f", flow forecast MSE {end['flow']:.4f} (no motion {end['baseline_flow_still']:.4f})" if "flow" in end else ""


def model_config(config: dict[str, Any], overrides: dict[str, Any] | None = None):
    """The run's policy preset with `policy.overrides`, then an arm's own `overrides` (VisaFlowConfig fields)."""
    from visaflow_policy.configuration import VisaFlowConfig

    policy = config["policy"]
    fields = {"gripper_stream": bool(config["flow"].get("gripper", False)), **policy.get("overrides", {}),
              **(overrides or {})}
    return VisaFlowConfig.preset(policy.get("config", "tiny"), **fields)


def warm_started(spec: dict[str, Any]) -> bool:
    """Whether an arm's stage 2 starts from a model: its own 'init' folder, or its variant's stage 1 ('pretrain')."""
    return bool(spec.get("pretrain")) or spec.get("init") is not None


def init_blend(config: dict[str, Any]) -> float:
    """finetune.init_blend (None: 1, the plain warm start); a ConfigError outside [0, 1]."""
    blend = config["finetune"].get("init_blend")
    if blend is not None and not 0.0 <= blend <= 1.0:
        raise ConfigError(f"finetune.init_blend must lie in [0, 1] (the stage-1 weights' share), got {blend}")
    return 1.0 if blend is None else float(blend)


def check_warm_start(config: dict[str, Any], arms: dict[str, dict[str, Any]]) -> dict[str, list[str] | None]:
    """The warm start's settings (finetune.init_blend, finetune.init_only), checked before any long work: a
    ConfigError, else {arm: the stage-1 modules its warm start loads} (warm_start_modules)."""
    if any(warm_started(spec) for spec in arms.values()):
        init_blend(config)
    return warm_start_modules(config, arms)


def warm_start_modules(config: dict[str, Any], arms: dict[str, dict[str, Any]]) -> dict[str, list[str] | None]:
    """{arm: the stage-1 modules its warm start loads} for every warm-started `visaflow` / `gr-mg` arm:
    finetune.init_only (None: every module) cut to the modules of that arm's policy, so that one list can name a
    module only some arms have (flow_head, with the flow forecast). Checked before any long work: a name that is
    a module of no warm arm's policy, or an arm left with none of the names, is a ConfigError listing the modules."""
    only = config["finetune"].get("init_only")
    warm = [arm for arm, spec in arms.items() if warm_started(spec) and spec.get("policy", "visaflow") != "diffusion"]
    if only is None or not warm:
        return dict.fromkeys(warm)
    from visaflow_policy import VisaFlowModel

    def policy(arm: str):
        model = model_config(config, arms[arm].get("overrides"))
        return VisaFlowModel(model.replace(goal_token=True) if arms[arm].get("policy") == "gr-mg" else model)

    models = {arm: policy(arm) for arm in warm}
    given = f"finetune.init_only={only}"
    modules = ", ".join(sorted({m for model in models.values() for m in model.top_modules()}))
    cut = {arm: [m for m in only if model.has_module(m)] for arm, model in models.items()}
    unknown = [m for m in only if not any(m in names for names in cut.values())]
    if unknown or not only:
        raise ConfigError(f"{given}: {'no module ' + ', '.join(map(repr, unknown)) if unknown else 'no module named'}"
                          f" in the policy of any warm-started arm ({', '.join(warm)}); their modules: {modules}")
    for arm, names in cut.items():
        if not names:
            raise ConfigError(f"{given}: none of these is a module of the policy of arm {arm!r}, which would start "
                              f"from scratch; its modules: {', '.join(models[arm].top_modules())}")
    return cut


class Experiment:
    """The stages of one run folder for a set of arms; see the module docstring."""

    def __init__(self, run, config: dict[str, Any], arms: dict[str, dict[str, Any]],
                 echo: Callable[[str], None] = print, plugins: dict[str, Any] | None = None):
        self.run, self.config, self.arms, self.echo = run, config, arms, echo
        self.plugins = {} if plugins is None else plugins
        self._language = None
        self._warm: dict[str, list[str] | None] | None = None
        apply_threads(config)

    # -- helpers ---------------------------------------------------------------------------------

    @property
    def language(self):
        if self._language is None:
            from visaflow_core import registry

            lang = self.config["language"]
            key = plugin_key("language", lang["name"], lang.get("options", {}))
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

    def robot_percent(self, variant: str | None = None) -> float | None:
        """The robot clips to extract: the largest percentage any arm (of `variant`, when given) uses (None: every
        annotation), so an ablation at 10% does not extract the 50% scale arm's demos."""
        percents = [a["percent"] for a in self.arms.values()
                    if a.get("percent") is not None and variant in (None, a["variant"])]
        if not percents and self.config["eval"]["env"] == "franka":
            return None  # the first-K-per-task rule is CALVIN's: a Franka run keeps every demo (46 / 54 / 50)
        return max(percents) if percents else self.config["data"].get("percent")

    def _clips(self, domain: str, variant: str | None = None) -> tuple[Iterator, int]:
        data = self.config["data"]
        if domain == "human":
            from visaflow_core.datasets.sthv2 import SthV2Dataset

            ds = SthV2Dataset(data["source"], data.get("source_split", "train"), stride=data.get("source_stride", 1),
                              max_frames=data.get("source_max_frames"), size=data.get("source_size"))
            return ds.iter_clips(), len(ds)
        # every demo of the percentage: with data.per_task, stage 2 trains on each task's first K of them and scores
        # the rest (`_stage2_selection`)
        chosen = select_robot_demos(robot_roots(self.config), data.get("robot_split", "training"),
                                    percent=self.robot_percent(variant))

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
                  else [[str(r) for r in robot_roots(self.config)], data.get("robot_split"), self.robot_percent(variant)])
        out = self.run.path("features", f"{domain}-{variant}")
        ex = self.config.get("extract", {})

        def fn():
            clips, total = self._clips(domain, variant)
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
        extra = {k: section[k] for k in ("warmup_fraction", "holdout", "weight_decay", "logger")
                 if section.get(k) is not None}
        return TrainConfig.for_stage(
            stage, epochs=float(section["epochs"]), max_steps=int(steps) if steps else None,
            batch_size=int(section["batch_size"]), lr=float(section["lr"]),
            seed=int(self.config["seed"] if section.get("seed") is None else section["seed"]),
            device=self.config.get("device", "cpu"), log_every=10 if not steps else max(1, min(10, int(steps) // 20)),
            checkpoint_every=500 if not steps else max(1, int(steps) // 2), eval_windows=256, **extra,
        )

    def _write_flow(self, model_dir: Path, variant: str) -> None:
        """MODEL_DIR/flow.json: the flow spec and language the features were made with (read by `visaflow eval`)."""
        (model_dir / "flow.json").write_text(json.dumps(
            {"spec": flow_spec(self.config, variant), "language": self.config["language"], "variant": variant},
            indent=2, default=str))

    def pretrain_dir(self, variant: str) -> Path:
        """The folder of `variant`'s stage-1 model."""
        return self.run.path("train", f"pretrain-{variant}")

    def pretrain(self, variant: str, overrides: dict[str, Any] | None = None) -> Path:
        """Stage 1 (Eq. 3) on the human-video features of `variant` -> model folder. `overrides`: VisaFlowConfig
        fields on top of `policy.overrides` (those of the arm that starts from it, so its architecture matches)."""
        from visaflow_policy.trainer import pretrain

        store = self.features("human", variant)
        out = self.pretrain_dir(variant)
        train = self._train_config("pretrain")

        def fn():
            info = pretrain([store], out, config=model_config(self.config, overrides), train=train, language=self.language)
            self._write_flow(out, variant)
            end = info["eval_end"]
            self.echo(f"stage 1 ({variant}): {info['steps']} steps on {info['windows']} windows; scored on "
                      f"{info['eval_on']}: [OBS] MSE {end['obs']:.4f} (copy-current z "
                      f"{end['baseline_obs_copy_current_z']:.4f})" + _flow_line(end))
            return {"path": str(out), "steps": info["steps"], "eval_start": info["eval_start"],
                    "eval_end": info["eval_end"], "wall_s": info.get("wall_s")}

        key = {"store": self.run.done(f"extract-human-{variant}")["key"], "train": train.to_dict(),
               "policy": self.config["policy"], "language": self.config["language"]}
        if overrides:
            key["overrides"] = overrides
        self._stage(f"pretrain-{variant}", out, key, fn)
        return out

    def finetune(self, arm: str) -> Path:
        """Stage 2 (Eq. 4) of `arm` on the robot features of its variant: from the arm's 'init' folder, else
        from its variant's stage 1 when 'pretrain' is on, else from scratch. The arm's 'policy' picks the model:
        `visaflow` (default), `gr-mg` (the same trainer with a goal-image token, then its goal bank) or
        `diffusion` (Diffusion Policy, its own loss over the same windows; config section `diffusion.overrides`).
        The arm's 'overrides' are its own model config fields, on top of `policy.overrides` (VisaFlowConfig) or
        `diffusion.overrides` (DiffusionConfig)."""
        from visaflow_policy.trainer import finetune

        spec = self.arms[arm]
        variant, policy = spec["variant"], spec.get("policy", "visaflow")
        init = spec.get("init")
        arm_overrides = spec.get("overrides") or {}
        blend = init_blend(self.config) if warm_started(spec) else 1.0
        only = self._warm_modules().get(arm)
        if init is None and spec.get("pretrain"):
            init = self.pretrain(variant, self._stage1_models()[variant])
        store = self.features("robot", variant)
        out = self.run.path("train", f"finetune-{slug(arm)}")
        train = self._train_config("finetune")
        per_task, holdout_past = self._stage2_selection(spec)
        diffusion = {**self.config.get("diffusion", {}).get("overrides", {}), **arm_overrides}

        def fn():
            if policy == "diffusion":
                return self._train_diffusion(arm, store, out, train, per_task, variant, diffusion)
            config = model_config(self.config, arm_overrides)
            if policy == "gr-mg":
                config = config.replace(goal_token=True)
            info = finetune([store], out, init=init, config=config, train=train, language=self.language,
                            per_task=per_task, holdout_past=holdout_past, init_blend=blend, init_only=only)
            if policy == "gr-mg":
                from visaflow_policy.baselines.grmg import write_goal_bank
                from visaflow_policy.datasets import open_stores

                write_goal_bank(out, open_stores([store]), per_task)
            self._write_flow(out, variant)
            end = info["eval_end"]
            start = (f", from {init}" + (f" blended {blend:g} with a fresh start" if blend < 1.0 else "")
                     + (f" (only {', '.join(only)}; the rest fresh)" if only is not None else "")
                     if init else ", from scratch")
            self.echo(f"stage 2 ({arm}): {info['steps']} steps ({info['epochs']:.0f} epochs) on {info['clips']} clips "
                      f"/ {info['windows']} windows{start}")
            self.echo(f"  scored on {info['eval_on']}: arm Smooth L1 {end['arm']:.4f} (task-mean action "
                      f"{end['baseline_arm_task_mean']:.4f}), gripper BCE {end['gripper']:.4f} (task mean "
                      f"{end['baseline_gripper_task_mean']:.4f}), [OBS] MSE {end['obs']:.4f} (copy-current z "
                      f"{end['baseline_obs_copy_current_z']:.4f})" + _flow_line(end))
            self._plot_actions(out, store, info)
            return {"path": str(out), "steps": info["steps"], "clips": info["clips"], "eval_end": info["eval_end"],
                    "init": str(init) if init else None, "wall_s": info.get("wall_s")}

        key = {"store": self.run.done(f"extract-robot-{variant}")["key"], "init": str(init) if init else None,
               "init_key": self.run.done(f"pretrain-{variant}")["key"] if spec.get("init") is None and spec.get("pretrain") else None,
               "train": train.to_dict(), "per_task": per_task, "policy": self.config["policy"],
               "language": self.config["language"]}
        if holdout_past is not None:
            key["holdout_past"] = holdout_past
        if blend != 1.0:  # only then, so that the run folders of a plain warm start keep their keys
            key["init_blend"] = blend
        if only is not None:  # likewise
            key["init_only"] = list(only)
        if policy != "visaflow":
            key["arm_policy"] = policy
        if policy == "diffusion":
            key["diffusion"] = diffusion
        elif arm_overrides:
            key["overrides"] = arm_overrides
        self._stage(f"finetune-{slug(arm)}", out, key, fn)
        return out

    def _warm_modules(self) -> dict[str, list[str] | None]:
        """{arm: the stage-1 modules its warm start loads}, the warm start's settings checked once (check_warm_start)."""
        if self._warm is None:
            self._warm = check_warm_start(self.config, self.arms)
        return self._warm

    def _stage2_selection(self, spec: dict[str, Any]) -> tuple[int | None, int | None]:
        """(per_task, holdout_past) of an arm's stage 2: K from the arm's 'percent', capped by data.per_task; with
        data.per_task = N set, the demos past each task's first N are the held-out set (the robot store holds every
        demo of the percentage, so a few-demo arm is scored on demos it never saw, not on its training clips)."""
        from visaflow_core.datasets.calvin import per_task_for_percent

        limit = self.config["data"].get("per_task")
        own = per_task_for_percent(spec["percent"]) if spec.get("percent") is not None else None
        given = [k for k in (own, limit) if k is not None]
        return (min(given) if given else None), limit

    def _train_diffusion(self, arm: str, store: Path, out: Path, train, per_task: int | None, variant: str,
                         overrides: dict[str, Any]) -> dict:
        """The `diffusion` arm: Diffusion Policy (DiffusionConfig `overrides`) on the robot features of `variant`,
        with the stage-2 schedule."""
        from visaflow_policy.baselines.diffusion import DiffusionConfig, train_diffusion

        info = train_diffusion([store], out, config=DiffusionConfig(**overrides), train=train, language=self.language,
                               per_task=per_task)
        self._write_flow(out, variant)
        self.echo(f"diffusion policy ({arm}): {info['steps']} steps ({info['epochs']:.0f} epochs) on {info['clips']} "
                  f"clips / {info['windows']} windows; noise MSE {info['loss_start']:.4f} -> {info['loss_end']:.4f}")
        return {"path": str(out), "steps": info["steps"], "clips": info["clips"], "loss_end": info["loss_end"],
                "init": None, "wall_s": info["wall_s"]}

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
            {"clips": "held out" if held else "training (none held out)", **scores}, indent=2))
        self.echo(f"  predicted vs expert actions, R^2 over the steps of {len(scores['r2'])} {kind} clips: "
                  + ", ".join(f"{d} {v:.2f}" if not math.isnan(v) else f"{d} -" for d, v in scores["pooled"].items())
                  + f" -> {model_dir / 'action_predictions.png'}")

    def agent_factory(self, arm: str, overlay: bool = False) -> AgentFactory:
        model = self.run.path("train", f"finetune-{slug(arm)}")
        return AgentFactory(str(model), flow_spec(self.config, self.arms[arm]["variant"]), self.config["language"],
                            self.config.get("device", "cpu"), overlay=overlay,
                            policy=self.arms[arm].get("policy", "visaflow"))

    def evaluate(self, arm: str, workers: int | None = None) -> dict[str, Any]:
        """CALVIN's multistep protocol for the finetuned `arm` -> compact metrics dict. `workers`: processes of the
        local pool instead of eval.workers (the outcome does not depend on it, so it is not part of the stage key)."""
        from visaflow_envs.calvin.evaluate import evaluate_multistep

        model = self.finetune(arm)
        ev = self.config["eval"]
        out = self.run.path("eval", slug(arm))

        def fn():
            if ev["env"] == "franka":
                return self._evaluate_franka(arm, out)
            # out_dir: the protocol's results.md / success_rates.png, and its sequences.jsonl journal, so a killed
            # evaluation resumes at its next sequence; results.json is rewritten below without the sequences
            results = evaluate_multistep(functools.partial(make_env, ev["env"], ev["scene"], options=ev.get("env_options")),
                                         self.agent_factory(arm),
                                         sequences=int(ev["sequences"]), seed=int(self.config["seed"]),
                                         workers=int(workers or ev["workers"]), out_dir=out, videos=0, progress=True,
                                         ep_len=int(ev["ep_len"]), render=True, label=arm, tasks=ev.get("tasks"),
                                         length=int(ev.get("length", 5)))
            (out / "sequences.json").write_text(json.dumps(results["sequence_results"], indent=1, default=str))
            compact = {k: v for k, v in results.items() if k != "sequence_results"}
            (out / "results.json").write_text(json.dumps(compact, indent=2, default=str))
            return compact

        key = {"model": self.run.done(f"finetune-{slug(arm)}")["key"],
               "eval": {k: v for k, v in ev.items() if k != "workers"}, "seed": self.config["seed"], "path": str(model)}
        return self._stage(f"eval-{slug(arm)}", out, key, fn)

    def _evaluate_franka(self, arm: str, out: Path) -> dict[str, Any]:
        """evaluate_franka on the settings the robot demos were recorded for (12 fixed starts each), the first trial
        of each setting as an MP4 when eval.videos > 0 -> its results (JSON-able)."""
        from visaflow_envs.franka.evaluate import evaluate_franka

        from visaflow_cli.experiment.franka import SettingFactory, settings_of

        ev, seed = self.config["eval"], int(self.config["seed"])
        settings = settings_of(robot_roots(self.config), self.config["data"].get("robot_split", "training"))
        return evaluate_franka(SettingFactory(self.agent_factory(arm), seed), out, seed=seed, progress=True,
                               horizon=int(ev["ep_len"]), settings=settings, videos=int(ev["videos"]) > 0)

    def run_all(self) -> dict[str, dict[str, Any]]:
        """Every arm through evaluation -> {arm: metrics}; eval.workers > 1 runs each arm over a local process pool.

        train_workers > 1: the features are extracted here first, then the stage-1 models train in that many
        processes at once (each single-threaded trainer leaves the other cores idle), then the stage-2 models and
        the evaluations share that many processes: an arm's evaluation (one process) starts as soon as its model is
        trained, so no core waits for the last stage 2 or for the pool of one evaluation."""
        self._warm_modules()  # the warm start's settings, checked before any stage trains (a ConfigError)
        workers = int(self.config.get("train_workers", 1))
        if workers > 1:
            self._train_in_parallel(workers)
        return {arm: self.evaluate(arm) for arm in self.arms}

    def _stage1_models(self) -> dict[str, dict[str, Any]]:
        """{variant: the model overrides of its stage 1} for every variant an arm starts from (stage 1 is trained once
        per variant, with the overrides of the arms that start from it, which must agree)."""
        models: dict[str, dict[str, Any]] = {}
        for arm, spec in self.arms.items():
            if not spec.get("pretrain") or spec.get("init") is not None:
                continue
            overrides = spec.get("overrides") or {}
            if models.setdefault(spec["variant"], overrides) != overrides:
                raise ValueError(f"the arms that start from the {spec['variant']!r} stage 1 disagree on its model "
                                 f"overrides ({models[spec['variant']]} vs {arm!r}'s {overrides}); give them the same")
        return models

    def _train_in_parallel(self, workers: int) -> None:
        variants = list(dict.fromkeys(a["variant"] for a in self.arms.values()))
        staged = self._stage1_models()
        for variant in variants:
            if variant in staged:
                self.features("human", variant)
            self.features("robot", variant)
        if staged:
            run_in_processes([self.job("pretrain", v, o) for v, o in staged.items()], "stage 1", workers)
        if self.config["eval"]["env"] == "franka":
            run_in_processes([self.job("finetune", a) for a in self.arms], "stage 2", workers)
            return
        self._finetune_then_evaluate(workers)

    def _finetune_then_evaluate(self, workers: int) -> None:
        """Every arm's stage 2, then its evaluation in one process, over `workers` spawned processes: an arm's
        evaluation is queued when its stage 2 ends (the first error stops the run once the running jobs end)."""
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from multiprocessing import get_context

        from tqdm.auto import tqdm

        with (tqdm(total=2 * len(self.arms), desc="stage 2 and evaluation", unit="job", disable=None) as bar,
              ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool):
            pending = {pool.submit(_run_job, self.job("finetune", arm)): ("finetune", arm) for arm in self.arms}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    kind, arm = pending.pop(future)
                    future.result()
                    bar.update(1)
                    if kind == "finetune":
                        pending[pool.submit(_run_job, self.job("evaluate", arm, 1))] = ("evaluate", arm)

    def job(self, method: str, *args) -> tuple:
        """A picklable job for `run_in_processes`: `Experiment.<method>(*args)` on this run folder, config and arms."""
        return str(self.run.root), self.config, self.arms, method, args


def run_in_processes(jobs: list[tuple], desc: str, workers: int) -> list:
    """`Experiment.job`s (features, pretrain, finetune, evaluate) over `workers` processes, in the jobs' order -> their
    results. Jobs must not share an output: each stage writes its own folder and marker file."""
    return map_in_processes(_run_job, jobs, desc, "job", workers)


def _run_job(job: tuple):
    """One `Experiment.job` in a process of its own (a fresh Experiment on the same run folder)."""
    import click

    from visaflow_cli.runs import Run

    root, config, arms, method, args = job
    return getattr(Experiment(Run(root, config), config, arms, echo=click.echo), method)(*args)
