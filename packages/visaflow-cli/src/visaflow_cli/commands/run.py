"""`visaflow pretrain | finetune | run | ablate | scale | demo`: the paper's experiments composed by plugin name.

Configuration: the defaults (visaflow_cli.config), then `--config FILE.toml`, then the flags, then
`--set section.key=value` overrides. Everything is checked (plugin names, weights, data folders) before
any long work starts; the run folder (`--out`) is resumable: rerunning skips finished stages.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from visaflow_cli.config import build_config
from visaflow_cli.options import option_flag

COMMON_HELP = "Plugins by name (`visaflow plugins list`); options per stage with -o STAGE.KEY=VALUE."


def common_options(fn):
    """--grounder --segmenter --tracker --encoder --language --env --scene -o --source --robot --config --set
    --device --seed --out --force."""
    options = [
        click.option("--grounder", default=None, help="Grounder plugin [sim]."),
        click.option("--segmenter", default=None, help="Segmenter plugin [sim]."),
        click.option("--tracker", default=None, help="Tracker plugin [lk]."),
        click.option("--encoder", default=None, help="Frozen encoder plugin [mae]."),
        click.option("--language", default=None, help="Language encoder plugin [minilm]."),
        click.option("--env", "env_name", default=None, help="Evaluation env [playtable]."),
        click.option("--scene", default=None, help="Evaluation scene [D]."),
        option_flag("A plugin option, e.g. -o grounder.checkpoint=W/groundingdino_swint_ogc.pth "
                    "-o tracker.weights=facebook/cotracker3 -o encoder.weights=facebook/vit-mae-base.",
                    dest="stage_options", metavar="STAGE.KEY=VALUE"),
        click.option("--source", default=None, help="Human videos in Something-Something-V2 layout [data.source]."),
        click.option("--robot", multiple=True, help="Robot demos in CALVIN layout (repeatable) [data.robot]."),
        click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
                     help="TOML file over the defaults."),
        click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                     help="Override, e.g. --set finetune.steps=500 (applied last)."),
        click.option("--device", default=None, help="torch device [cpu]."),
        click.option("--seed", type=int, default=None, help="Seed of training and evaluation [0]."),
        click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
                     help="Run folder (resumable) [runs/<command>]."),
        click.option("--force", is_flag=True,
                     help="--out holds a run of another configuration: move it aside (OUT.previous-<time>), start afresh."),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


def finish(exp, experiment: str, rows: dict[str, dict], started: float, notes: Sequence[str] = ()) -> None:
    """Training curves, Fig. 5, overlay rollouts, results.json/md, and the table on stdout."""
    from visaflow_cli.experiment.catalogue import NO_IMAGE, slug
    from visaflow_cli.experiment.factories import make_env, robot_roots
    from visaflow_cli.report import (
        amplification_distance,
        fig5,
        overlay_rollouts,
        paired_difference,
        training_curves,
        write_results,
    )

    run, config, rep, ev = exp.run, exp.config, exp.config.get("report", {}), exp.config["eval"]
    training_curves({p.name: p for p in sorted(run.path("train").glob("*")) if p.is_dir()},
                    run.path("training_curves.png"))
    extra: dict[str, Any] = {"fig5": {}, "videos": {}}
    first = next(iter(exp.arms))
    if robot_roots(config):
        clips, _ = exp._clips("robot")
        bank = [c for _, c in zip(range(int(rep.get("fig5_clips", 4))), clips)]
        name = slug(first)

        def retrieval():
            return fig5(run.path("train", f"finetune-{name}"), run.path("features", f"robot-{exp.arms[first]['variant']}"),
                        bank, exp.language, run.path(f"fig5_{name}.png"), rows=int(rep.get("fig5_rows", 4)))

        extra["fig5"][first] = run.stage(f"fig5-{name}", retrieval, key=run.done(f"finetune-{name}")["key"])
    env_factory = functools.partial(make_env, ev["env"], ev["scene"], options=ev.get("env_options"))
    for arm in list(exp.arms)[: int(rep.get("overlay_arms", 1))] if int(ev["videos"]) > 0 else []:
        def rollouts(arm=arm):
            return {"videos": overlay_rollouts(env_factory, exp.agent_factory(arm, overlay=True), int(ev["videos"]),
                                               int(config["seed"]), int(ev["ep_len"]), run.root, slug(arm),
                                               tasks=ev.get("tasks"), length=int(ev.get("length", 5)))}

        extra["videos"][arm] = run.stage(f"overlay-{slug(arm)}", rollouts,
                                         key=run.done(f"eval-{slug(arm)}")["key"])["videos"]
    amplified, raw = run.path("features", "robot-full"), run.path("features", "robot-no_flow")
    if (amplified / "index.json").is_file() and (raw / "index.json").is_file():
        extra["amplification"] = amplification_distance(amplified, raw)
        a = extra["amplification"]
        notes = [*notes, (f"Eq. 1/2's amplification moves z by {100 * a['relative_to_norm']:.1f}% of its norm, "
                          f"{a['relative_to_clip_spread']:.2f}x a clip's own spread of z (robot clips, amplified vs raw).")]
    full, wo_pre = (next((a for a in rows if name in a), None) for name in ("ViSA-Flow", "w/o pre"))
    paired = None
    if full and wo_pre and all((run.path("eval", slug(a)) / "sequences.json").is_file() for a in (full, wo_pre)):
        d = extra["paired"] = {"arms": [full, wo_pre], **paired_difference(run.path("eval", slug(full)),
                                                                           run.path("eval", slug(wo_pre)))}
        paired = (f"{full} minus {wo_pre}, paired over their {d['sequences']} common sequences: Avg. Len. "
                  f"{d['mean']:+.2f} (95% bootstrap {d['ci95'][0]:+.2f} to {d['ci95'][1]:+.2f}); {full} completed more "
                  f"subtasks in {d['ahead']} sequences, fewer in {d['behind']}.")
        notes = [*notes, paired]
    image = None
    if NO_IMAGE in rows and (run.path("eval", slug(NO_IMAGE)) / "sequences.json").is_file():
        gains = {arm: paired_difference(run.path("eval", slug(arm)), run.path("eval", slug(NO_IMAGE)))
                 for arm in rows if arm != NO_IMAGE and (run.path("eval", slug(arm)) / "sequences.json").is_file()}
        extra["image_gain"] = {"baseline": NO_IMAGE, "arms": gains}
        image = (f"Each arm minus {NO_IMAGE} (what the image features give), paired: " + "; ".join(
            f"{arm} {d['mean']:+.2f} ({d['ci95'][0]:+.2f} to {d['ci95'][1]:+.2f})" for arm, d in gains.items()) + ".")
        notes = [*notes, image]
    extra["stage_seconds"] = {p.stem: json.loads(p.read_text()).get("seconds")
                              for p in sorted(run.path("stages").glob("*.json"))}
    extra["wall_s"] = round(time.time() - started, 1)
    arm_notes = []
    for arm, spec in exp.arms.items():
        stage1 = "stage 1 on human video, then " if spec.get("pretrain") or spec.get("init") else "no stage 1, "
        share = f" (first-K-per-task rule of {spec['percent']:g}%)" if spec.get("percent") else ""
        model = ", ".join(f"{k}={v}" for k, v in (spec.get("overrides") or {}).items())
        arm_notes.append(f"- {arm}: flow variant `{spec['variant']}`, {stage1}stage 2 on robot demos{share}"
                         + (f" (model: {model})" if model else ""))
    table = write_results(run.root, experiment, rows, config, extra, notes=["Arms:", *arm_notes, "", *notes])
    click.echo("")
    click.echo(table, nl=False)
    for line in (paired, image):
        if line:
            click.echo(f"\n{line}")
    click.echo(f"\n{experiment}: {extra['wall_s'] / 60:.1f} min; run folder {run.root} (results.md, results.json, "
               f"success_rates.png, training_curves.png, fig5_*.png, videos/)")


def finish_franka(exp, experiment: str, rows: dict[str, dict], started: float, notes: Sequence[str] = ()) -> str:
    """A Franka run's results (per setting and arm, the paper's real-world format), its videos under RUN/videos."""
    from visaflow_cli.experiment.franka import collect, write_results

    table, videos = collect(rows, exp.run.path("videos"))
    extra = {"videos": videos, "wall_s": round(time.time() - started, 1),
             "stage_seconds": {p.stem: json.loads(p.read_text()).get("seconds")
                               for p in sorted(exp.run.path("stages").glob("*.json"))}}
    text = write_results(exp.run.root, experiment, table, extra, notes)
    click.echo("")
    click.echo(text, nl=False)
    click.echo(f"\n{experiment}: {extra['wall_s'] / 60:.1f} min; run folder {exp.run.root} (results.md, results.json, "
               "real_world.png, videos/)")
    return text


def _experiment(name: str, arms: dict[str, dict], kwargs: dict[str, Any], base=None, notes: Sequence[str] = ()) -> None:
    from visaflow_cli.experiment.checks import validate
    from visaflow_cli.experiment.stages import Experiment
    from visaflow_cli.runs import Run

    started = time.time()
    config = build_config(base, **kwargs)
    plugins = validate(config, [a["variant"] for a in arms.values()],
                       source=any(a.get("pretrain") and not a.get("init") for a in arms.values()))
    run = Run(kwargs["out"] or Path("runs") / name, config, force=kwargs["force"])
    exp = Experiment(run, config, arms, echo=click.echo, plugins=plugins)
    rows = exp.run_all()
    (finish_franka if config["eval"]["env"] == "franka" else finish)(exp, name, rows, started, notes)


@click.command("pretrain")
@common_options
@click.option("--variant", type=click.Choice(["full", "no_seg", "no_trace", "no_hand", "no_flow"]), default="full",
              show_default=True, help="Flow variant of the features (ablation switches).")
def pretrain_cmd(variant: str, **kwargs) -> None:
    """Stage 1 (Eq. 3): extract ViSA-Flow features of the human videos and pre-train g_psi on them."""
    from visaflow_cli.experiment.checks import validate
    from visaflow_cli.experiment.stages import Experiment
    from visaflow_cli.runs import Run

    config = build_config(None, **kwargs)
    plugins = validate(config, [variant], source=True, robot=False, evaluate=False)
    run = Run(kwargs["out"] or Path("runs") / "pretrain", config, force=kwargs["force"])
    exp = Experiment(run, config, {}, echo=click.echo, plugins=plugins)
    out = exp.pretrain(variant)
    click.echo(f"stage-1 model: {out} (next: visaflow finetune --init {out} --robot DIR)")


@click.command("finetune")
@common_options
@click.option("--init", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Stage-1 model folder (from `visaflow pretrain`); omitted: from scratch.")
@click.option("--variant", type=click.Choice(["full", "no_seg", "no_trace", "no_hand", "no_flow"]), default="full",
              show_default=True, help="Flow variant of the features (use the stage-1 model's).")
@click.option("--evaluate/--no-evaluate", default=False, show_default=True, help="Evaluate afterwards (CALVIN's protocol; --env franka: its 12 fixed starts).")
def finetune_cmd(init: Path | None, variant: str, evaluate: bool, **kwargs) -> None:
    """Stage 2 (Eq. 4): extract the robot demos' features and fine-tune g_psi (optionally evaluate it)."""
    from visaflow_cli.experiment.checks import validate
    from visaflow_cli.experiment.stages import Experiment
    from visaflow_cli.runs import Run

    started = time.time()
    config = build_config(None, **kwargs)
    plugins = validate(config, [variant], source=False, robot=True, evaluate=evaluate)
    run = Run(kwargs["out"] or Path("runs") / "finetune", config, force=kwargs["force"])
    arms = {"ViSA-Flow" if init else "w/o pre": {"variant": variant, "pretrain": False,
                                                 "init": str(init.resolve()) if init else None}}
    exp = Experiment(run, config, arms, echo=click.echo, plugins=plugins)
    arm = next(iter(arms))
    if evaluate:
        (finish_franka if config["eval"]["env"] == "franka" else finish)(exp, "finetune", {arm: exp.evaluate(arm)},
                                                                          started)
    else:
        click.echo(f"stage-2 model: {exp.finetune(arm)}")


@click.command("run")
@common_options
def run_cmd(**kwargs) -> None:
    """extract -> stage 1 -> stage 2 -> evaluate, in one resumable run folder.

    \b
    e.g. visaflow run --grounder gdino --segmenter sam --tracker cotracker --encoder mae \\
           -o grounder.checkpoint=W/groundingdino_swint_ogc.pth -o segmenter.checkpoint=W/sam_vit_b_01ec64.pth \\
           -o tracker.weights=W/scaled_offline.pth -o encoder.weights=facebook/vit-mae-base \\
           --source SSV2 --robot task_ABC_D --out runs/gdino
    """
    from visaflow_cli.experiment.catalogue import ARMS, EXPERIMENTS

    _experiment("run", {a: ARMS[a] for a in EXPERIMENTS["run"]}, kwargs)


@click.command("ablate")
@common_options
def ablate_cmd(**kwargs) -> None:
    """Table II: full, w/o pre, w/o Seg, w/o Trace, w/o Hand (w/o pre reuses the full features)."""
    from visaflow_cli.experiment.catalogue import ARMS, EXPERIMENTS

    _experiment("ablate", {a: ARMS[a] for a in EXPERIMENTS["ablate"]}, kwargs)


@click.command("scale")
@common_options
@click.option("--fractions", default="5,10,50", show_default=True,
              help="Percentages of CALVIN ABC (first-K-per-task rule: 5% -> 26, 10% -> 52, 50% -> 262 per task).")
def scale_cmd(fractions: str, **kwargs) -> None:
    """Table III: the full method with 5 / 10 / 50% of the robot demos (one extraction, one stage 1)."""
    from visaflow_cli.experiment.catalogue import scale_arms

    try:
        values = sorted({float(v) for v in fractions.split(",") if v.strip()})
    except ValueError:
        raise click.BadParameter(f"expected comma-separated percentages, got {fractions!r}", param_hint="--fractions")
    if not values or any(not 0 < v <= 100 for v in values):
        raise click.BadParameter("percentages must be in (0, 100]", param_hint="--fractions")
    _experiment("scale", scale_arms(values), kwargs)


def _record_chains(args: tuple) -> dict:
    """One shard of the demo's expert chains (a process of its own)."""
    out, chains, ev, seed, noise, shard = args
    from visaflow_envs.calvin.recording import record_chains

    return record_chains(out, chains, ev["tasks"], int(ev["length"]), scene=ev["scene"], seed=seed, noise=noise,
                         language=None, env_options=ev.get("env_options"), progress=False, shard=shard)


def _recording_keys(d: dict, ev: dict, seed: int, shards: int) -> dict[str, dict]:
    """The inputs of the demo's two recording stages (their markers' keys)."""
    return {"demo-videos": {k: d[k] for k in ("videos", "video_kind", "video_size", "video_frames")}
            | {"seed": seed, "tasks": ev["tasks"]},
            "demo-robot": {"chains": d["chains"], "noise": d["noise"], "seed": seed, "shards": shards,
                           **{k: ev[k] for k in ("tasks", "length", "scene", "env_options")}}}


def _recorded_by(run_dir: Path, keys: dict[str, dict]) -> dict[str, dict]:
    """`run_dir`'s finished recording stages ({stage: marker}), checked to have the inputs `keys` names; a
    click.UsageError says what is missing or which settings differ."""
    from visaflow_cli.runs import config_differences

    markers = {}
    for name, key in keys.items():
        marker = run_dir / "stages" / f"{name}.json"
        if not marker.is_file():
            raise click.UsageError(f"--data-from {run_dir}: no finished {name} stage ({marker} is missing): "
                                   "not a `visaflow demo` run folder, or its recording did not finish.")
        markers[name] = json.loads(marker.read_text())
        diff = config_differences(markers[name]["key"], json.loads(json.dumps(key)))
        if diff:
            raise click.UsageError(f"--data-from {run_dir} recorded {name} with other settings:\n"
                                   + "\n".join(f"  - {d}" for d in diff)
                                   + "\nGive that run's recording settings (--seed, demo.*, eval.tasks/length/scene), "
                                   "or --source/--robot to train on its data with other ones.")
    return markers


@click.command("demo")
@click.option("--quick", is_flag=True, help="Toy size (< 5 minutes on 2 cores): 2 tasks, 2 sequences, EP_LEN 12.")
@click.option("--data-from", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Another demo run folder whose hand videos and expert chains to train on instead of recording "
                   "them again (same recording settings): paired comparisons of model settings.")
@click.option("--arm", "only", multiple=True,
              help="Train and evaluate only this arm of the demo's four (repeatable; the others' finished stages stay "
                   "in the run folder), e.g. one arm retrained on a copy of a run folder.")
@common_options
def demo_cmd(quick: bool, data_from: Path | None, only: tuple[str, ...], **kwargs) -> None:
    """The whole method on CPU with nothing to download, on CALVIN's D->D split restricted to the playtable's
    articulated tasks: hand videos of those tasks, expert chains in scene D, the embedded MAE, sim grounding
    + LK tracking, stage 1, stage 2, and CALVIN's protocol (3-task chains) on scene D for ViSA-Flow, w/o pre
    and a no-flow (GR-1-style) baseline, beside the same policy without image features (language + state).
    --source / --robot / --data-from use existing data instead of recording it."""
    from visaflow_cli.config import DEFAULTS, DEMO, DEMO_QUICK, deep_merge
    from visaflow_cli.experiment.catalogue import EXPERIMENTS, arm_with
    from visaflow_cli.experiment.checks import validate
    from visaflow_cli.experiment.factories import apply_threads, map_in_processes
    from visaflow_cli.experiment.stages import Experiment, check_warm_start
    from visaflow_cli.runs import Run

    started = time.time()
    if data_from and (kwargs["source"] or kwargs["robot"]):
        raise click.UsageError("--data-from takes the run's hand videos and robot demos: give it or --source/--robot.")
    unknown = [a for a in only if a not in EXPERIMENTS["demo"]]
    if unknown:
        raise click.BadParameter(f"{unknown[0]!r} is not an arm of the demo; its arms: "
                                 + ", ".join(map(repr, EXPERIMENTS["demo"])), param_hint="--arm")
    out = (kwargs["out"] or Path("runs") / ("demo-quick" if quick else "demo")).resolve()
    base = deep_merge(DEFAULTS, DEMO_QUICK if quick else DEMO)
    workers = int(base["demo"]["record_workers"])
    home = data_from.resolve() if data_from else out
    base["data"]["source"] = str(home / "data" / "hand")
    base["data"]["robot"] = [str(home / "data" / f"robot-{base['eval']['scene']}-{k}") for k in range(workers)]
    config = build_config(base, **kwargs)
    d, ev = config["demo"], config["eval"]
    seed = int(config["seed"])
    keys = _recording_keys(d, ev, seed, workers)
    reused = _recorded_by(home, keys) if data_from else {}
    arms = {a: arm_with(a, d.get("overrides", {}).get(a)) for a in EXPERIMENTS["demo"] if not only or a in only}
    plugins = validate(config, [a["variant"] for a in arms.values()], source=False, robot=False)
    check_warm_start(config, arms)  # finetune.init_blend and init_only, before anything is recorded
    run = Run(out, config, force=kwargs["force"])
    apply_threads(config)

    def videos():
        from visaflow_envs.videos import generate_videos

        size = int(d["video_size"])
        s = generate_videos(out / "data" / "hand", int(d["videos"]), seed=seed, size=(size, size),
                            kind=d["video_kind"], tasks=ev["tasks"], workers=workers, progress=None,
                            **({"frames": tuple(d["video_frames"])} if d["video_kind"] == "sthv2" else {}))
        click.echo(f"hand videos ({d['video_kind']}): {s['n']} clips in {s['seconds']:.1f} s")
        return {"n": s["n"], "seconds": s["seconds"]}

    def robot():
        roots = config["data"]["robot"]
        jobs = [(root, int(d["chains"]), ev, seed, float(d["noise"]), (k, len(roots))) for k, root in enumerate(roots)]
        results = map_in_processes(_record_chains, jobs, "record expert chains", "shard")
        click.echo(f"robot demos: {sum(r['chains'] for r in results)} expert chains in scene {ev['scene']}, "
                   f"{sum(r['episodes'] for r in results)} annotated episodes / {sum(r['frames'] for r in results)} frames")
        return {"shards": results}

    for name, record, given in (("demo-videos", videos, kwargs["source"]), ("demo-robot", robot, kwargs["robot"])):
        if name in reused:
            click.echo(f"{name}: the recording of {home} (not recorded again)")
            run.stage(name, lambda name=name: {**reused[name]["result"], "from": str(home)},
                      key=keys[name] | {"from": str(home)})
        elif not given:
            run.stage(name, record, key=keys[name])
    plugins.update(validate(config, [a["variant"] for a in arms.values()], evaluate=False))
    exp = Experiment(run, config, arms, echo=click.echo, plugins=plugins)
    rows = exp.run_all()
    hand = (f"{d['videos']} generated hand videos ({d['video_kind']})" if not kwargs["source"]
            else f"the hand videos of {config['data']['source']}")
    chains = (f"{d['chains']} expert chains of {ev['length']} tasks in scene {ev['scene']}, each task one annotated "
              "demo starting where the previous one ended (as CALVIN's play data)" if not kwargs["robot"]
              else f"the robot demos of {', '.join(map(str, config['data']['robot']))}")
    source = f" (recorded by {home})" if data_from else ""
    notes = [(f"Demo data (CALVIN D->D on the tasks {', '.join(ev['tasks'])}): {hand}; {chains}{source}; "
              "the embedded MAE is the frozen encoder of every arm.")]
    finish(exp, "demo-quick" if quick else "demo", rows, started, notes)


COMMANDS = [pretrain_cmd, finetune_cmd, run_cmd, ablate_cmd, scale_cmd, demo_cmd]
