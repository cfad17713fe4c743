"""`visaflow reproduce --setting abc-d|d-d [--fraction 10]`: the paper's Tables I-III analogue in one resumable run folder.

    record (or --robot DIR)    expert demos of the setting's training scenes (A, B, C or D), all 34 tasks, as many
                               per task as the largest fraction needs (50% -> 262), recorded round-robin over the
                               scenes so that the first K demos of a task spread over them
    videos (or --source DIR)   generated hand videos (SthV2 layout) for stage 1
    arms                       Table II at --fraction (ViSA-Flow, w/o pre, w/o Seg, w/o Trace, w/o Hand) and
                               Table III's 5 / 50% (its --fraction row is the ViSA-Flow arm, trained once)
    evaluate                   CALVIN's multistep protocol on scene D for every arm

RUN/results.json is `visaflow run`'s (arms -> ARM -> success_rates, avg_len, ...; stage_seconds, wall_s) plus
"setting", "fraction", "tables" {"I"|"II"|"III": [{"arm", "percent", "here", "paper"}]}, "paper" and "stage_totals"
(seconds per kind of stage); results.md has the three tables beside the paper's numbers and the wall time.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import click

from visaflow_cli.commands.run import common_options, finish
from visaflow_cli.config import build_config

#: training scenes of each setting; evaluation is on scene D in both (CALVIN's ABC->D and D->D splits)
SETTINGS = {"abc-d": ("A", "B", "C"), "d-d": ("D",)}

#: Table III's fractions (percent of CALVIN ABC's annotations); the one equal to --fraction is the ViSA-Flow arm
SCALE_FRACTIONS = (5.0, 10.0, 50.0)

#: Table II's rows, in the paper's order (the full arm is ViSA-Flow)
ABLATIONS = ("w/o pre", "w/o Seg", "w/o Trace", "w/o Hand")


def _paper(*values: float) -> dict[str, Any]:
    return {"success_rates": [round(v / 100, 4) for v in values[:5]], "avg_len": values[5]}


#: The paper's numbers on CALVIN ABC->D (1000 sequences; tasks 1..5 in a row in percent, then Avg. Len.)
PAPER: dict[str, dict[str, dict[str, Any]]] = {
    # Table I (tab:simulation_experiment_summary), 10% of the data (1768 demos): ViSA-Flow (Ours)
    "I": {"ViSA-Flow": _paper(89.0, 73.8, 56.8, 44.8, 31.4, 2.96)},
    # Table II (ablation study of the key components), 10% of the data
    "II": {"w/o pre": _paper(16.0, 1.6, 0.0, 0.0, 0.0, 0.18), "w/o Seg": _paper(71.3, 45.1, 24.5, 14.5, 9.6, 1.64),
           "w/o Trace": _paper(87.2, 69.2, 52.0, 39.6, 30.0, 2.78),
           "w/o Hand": _paper(89.0, 71.8, 54.2, 39.4, 28.4, 2.83),
           "ViSA-Flow": _paper(89.0, 73.8, 56.8, 44.8, 31.4, 2.96)},
    # Table III (data scaling), ABC->D at 5 / 10 / 50% of the data
    "III": {"5%": _paper(84.6, 59.6, 41.0, 27.6, 18.4, 2.31), "10%": _paper(89.0, 73.8, 56.8, 44.8, 31.4, 2.96),
            "50%": _paper(93.8, 85.4, 76.2, 68.8, 58.8, 3.83)},
}


def reproduce_arms(fraction: float) -> dict[str, dict[str, Any]]:
    """ViSA-Flow and the Table II ablations at `fraction`, then Table III's other fractions (full method)."""
    from visaflow_cli.experiment.catalogue import ARMS, scale_arms

    arms = {name: {**ARMS[name], "percent": float(fraction)} for name in ("ViSA-Flow", *ABLATIONS)}
    return arms | scale_arms(p for p in SCALE_FRACTIONS if p != float(fraction))


def per_task_to_record(fraction: float, max_per_task: int | None) -> int:
    """Demos per task the run needs: the largest fraction's first-K-per-task count (capped by `max_per_task`)."""
    from visaflow_core.datasets.calvin import per_task_for_percent

    needed = per_task_for_percent(max(float(fraction), *SCALE_FRACTIONS))  # an int: --fraction is below 100
    return min(needed, max_per_task) if max_per_task else needed


def recording_jobs(root: Path, scenes: tuple[str, ...], tasks: list[str], per_task: int, workers: int) -> list[dict]:
    """One job per task group (tasks dealt round-robin over `workers`): its folder, scenes, tasks and the demos per
    task and scene (ceil(per_task / scenes)). Tasks never share a folder, so the first-K rule is exact per task."""
    groups = [tasks[i::workers] for i in range(max(1, min(workers, len(tasks))))]
    per_scene = math.ceil(per_task / len(scenes))
    return [{"out": str(root / f"robot-{k}"), "scenes": list(scenes), "tasks": g, "per_scene": per_scene}
            for k, g in enumerate(groups)]


def record_task_group(job: dict) -> dict:
    """Record one task group (a process of its own): one round per repetition over every scene, so in annotation
    order a task's demos alternate A, B, C, ..."""
    from visaflow_envs.calvin.recording import record_split

    rounds = range(1, job["per_scene"] + 1) if len(job["scenes"]) > 1 else [job["per_scene"]]
    for reps in rounds:
        summary = record_split(job["out"], split="training", scenes=job["scenes"], per_task=reps, tasks=job["tasks"],
                               seed=job["seed"], noise=job["noise"], language=None, progress=False)
    return summary


def _row(rows: dict, arm: str, label: str) -> dict[str, Any]:
    return {k: rows[arm][k] for k in ("success_rates", "avg_len")} | {"label": label}


def results_tables(rows: dict[str, dict], setting: str, fraction: float) -> dict[str, list[dict[str, Any]]]:
    """{"I"|"II"|"III": [{"arm", "percent", "here", "paper"}]}: each table's rows measured here beside the paper's
    (None where the paper has no such row)."""
    here = setting.upper().replace("-", "->")

    def entry(arm: str, table: str, paper_key: str | None, percent: float) -> dict[str, Any]:
        return {"arm": arm, "percent": percent, "here": _row(rows, arm, f"{here} {percent:g}%"),
                "paper": PAPER[table].get(paper_key) if paper_key else None}

    at_10 = float(fraction) == 10.0  # the paper's Tables I and II are at 10%
    scale = sorted({*SCALE_FRACTIONS, float(fraction)})
    return {
        "I": [entry("ViSA-Flow", "I", "ViSA-Flow" if at_10 else None, fraction)],
        "II": [entry(a, "II", a if at_10 else None, fraction) for a in (*ABLATIONS, "ViSA-Flow")],
        "III": [entry("ViSA-Flow" if p == float(fraction) else f"{p:g}%", "III", f"{p:g}%", p) for p in scale],
    }


def format_tables(tables: dict[str, list[dict[str, Any]]], setting: str) -> str:
    """The three tables as Markdown, each measured row followed by the paper's (ABC->D) row."""
    from visaflow_envs.calvin.metrics import markdown_table

    titles = {"I": "Table I: ViSA-Flow", "II": "Table II: ablations", "III": "Table III: data scaling"}
    out = []
    for key, entries in tables.items():
        rows: dict[str, dict] = {}
        for e in entries:
            name = {"I": e["arm"], "II": "ViSA-Flow (Full)" if e["arm"] == "ViSA-Flow" else e["arm"],
                    "III": f"{e['percent']:g}%" + (" (ViSA-Flow)" if e["arm"] == "ViSA-Flow" else "")}[key]
            rows[f"{name}, here ({e['here']['label']})"] = e["here"]
            if e["paper"] is not None:
                rows[f"{name}, paper (ABC->D {e['percent']:g}%)"] = e["paper"]
        out += [f"### {titles[key]} ({setting.upper().replace('-', '->')})", "", markdown_table(rows)]
    return "\n".join(out)


@click.command("reproduce")
@click.option("--setting", type=click.Choice(sorted(SETTINGS)), default="abc-d", show_default=True,
              help="Training scenes: abc-d (A, B, C; CALVIN's ABC->D) or d-d (D); evaluation on scene D in both.")
@click.option("--fraction", type=click.FloatRange(0, 100, min_open=True, max_open=True), default=10.0,
              show_default=True, help="Percent of CALVIN ABC's demos per task for Tables I-II (10 -> the first 52 a task).")
@click.option("--videos", "n_videos", type=click.IntRange(1), default=None,
              help="Generated hand clips for stage 1 [reproduce.videos: 2000; --quick 4]; ignored with --source.")
@click.option("--sequences", type=click.IntRange(1), default=None,
              help="Evaluation sequences per arm [eval.sequences: 1000 like CALVIN; --quick 1].")
@click.option("--quick", is_flag=True, help="Toy size for the tests: 2 tasks, 1 demo a task, 4 hand clips, 4 training "
                                            "steps, 1 sequence of EP_LEN 4 per arm; the same path and outputs.")
@common_options
def reproduce_cmd(setting: str, fraction: float, n_videos: int | None, sequences: int | None, quick: bool,
                  **kwargs) -> None:
    """The paper's Tables I-III on the playtable: record (or --robot) the setting's demos, generate (or --source) hand
    videos, train ViSA-Flow, its four ablations and the 5 / 50% scale arms, evaluate each on scene D, and print the
    tables beside the paper's numbers. Resumable: rerun the same command to continue."""
    from visaflow_cli.config import DEFAULTS, REPRODUCE, REPRODUCE_QUICK, deep_merge
    from visaflow_cli.experiment.checks import validate
    from visaflow_cli.experiment.factories import map_in_processes
    from visaflow_cli.experiment.stages import Experiment
    from visaflow_cli.runs import Run

    started = time.time()
    name = f"reproduce-{setting}" + ("-quick" if quick else "")
    out = (kwargs["out"] or Path("runs") / name).resolve()
    base = deep_merge(DEFAULTS, deep_merge(REPRODUCE, REPRODUCE_QUICK) if quick else REPRODUCE)
    flags = [f"{key}={value}" for key, value in (("reproduce.videos", n_videos), ("eval.sequences", sequences))
             if value is not None]  # as the first --set, so a user's --set still wins
    config = build_config(base, **(kwargs | {"overrides": (*flags, *kwargs["overrides"])}))
    r, seed = config["reproduce"], int(config["seed"])
    per_task = per_task_to_record(fraction, r.get("max_per_task"))
    jobs = recording_jobs(out / "data", SETTINGS[setting], list(r["tasks"] or _all_tasks()), per_task,
                          int(r["workers"]))
    own_videos, own_robot = config["data"]["source"] is None, config["data"]["robot"] is None
    if own_videos:
        config["data"]["source"] = str(out / "data" / "hand")
    if own_robot:
        config["data"]["robot"] = [j["out"] for j in jobs]
    config["reproduce"] |= {"setting": setting, "fraction": float(fraction)}  # a rerun with others is refused
    arms = reproduce_arms(fraction)
    variants = [a["variant"] for a in arms.values()]
    plugins = validate(config, variants, source=not own_videos, robot=not own_robot)
    run = Run(out, config, force=kwargs["force"])

    def videos():
        from visaflow_envs.videos import generate_videos

        size = int(r["video_size"])
        s = generate_videos(out / "data" / "hand", int(r["videos"]), seed=seed, size=(size, size),
                            frames=tuple(r["video_frames"]), workers=int(r["workers"]), progress=None)
        click.echo(f"hand videos: {s['n']} clips in {s['seconds']:.1f} s")
        return {"n": s["n"], "seconds": s["seconds"]}

    def robot():
        todo = [j | {"seed": seed, "noise": float(r["noise"])} for j in jobs]
        results = map_in_processes(record_task_group, todo, "record task groups", "group")
        click.echo(f"robot demos ({', '.join(SETTINGS[setting])}): {sum(x['episodes'] for x in results)} episodes, "
                   f"{sum(x['frames'] for x in results)} frames in {len(results)} folder(s)")
        return {"folders": results}

    if own_videos:
        run.stage("reproduce-videos", videos, key={k: r[k] for k in ("videos", "video_size", "video_frames")} | {"seed": seed})
    if own_robot:
        run.stage("reproduce-robot", robot, key={"jobs": [j | {"out": Path(j["out"]).name} for j in jobs],
                                                 "noise": r["noise"], "seed": seed})
    if own_videos or own_robot:
        validate(config, variants, evaluate=False, build=False)
    exp = Experiment(run, config, arms, echo=click.echo, plugins=plugins)
    rows = exp.run_all()
    tables = results_tables(rows, setting, fraction)
    text = format_tables(tables, setting)
    demos = (f"{per_task} demo(s) per task recorded here in scene(s) {', '.join(SETTINGS[setting])}" if own_robot
             else f"robot demos from {', '.join(config['data']['robot'])}")
    needed = per_task_to_record(fraction, None)
    if own_robot and per_task < needed:
        demos += (f" (capped by reproduce.max_per_task: every arm whose fraction asks for more than {per_task} a task, up "
                  f"to {needed}, trains on the same {per_task})")
    notes = [(f"Setting {setting}: {demos}; {'generated' if own_videos else 'given'} hand videos "
              f"({config['data']['source']}); the paper's rows are CALVIN ABC->D (1000 sequences)."), "", text]
    finish(exp, name, rows, started, notes)
    results_path = run.path("results.json")
    results = json.loads(results_path.read_text())
    totals = stage_totals(results["stage_seconds"])
    results |= {"setting": setting, "fraction": float(fraction), "tables": tables, "paper": PAPER, "stage_totals": totals}
    tmp = results_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(results_path)
    wall = (f"wall time: {results['wall_s'] / 60:.1f} min (this invocation); stage seconds, this and earlier "
            "invocations: " + ", ".join(f"{k} {v:.1f}" for k, v in totals.items()))
    with run.path("results.md").open("a") as md:
        md.write(f"\n{wall}\n")
    click.echo("")
    click.echo(text, nl=False)
    click.echo(f"\n{wall}")


def stage_totals(seconds: dict[str, float | None]) -> dict[str, float]:
    """Seconds per kind of stage (record, videos, extract, pretrain, finetune, eval, ...) from results' stage_seconds."""
    totals: dict[str, float] = {}
    for stage, value in seconds.items():
        kind = {"reproduce-robot": "record", "reproduce-videos": "videos"}.get(stage, stage.split("-")[0])
        totals[kind] = round(totals.get(kind, 0.0) + (value or 0.0), 2)
    return totals


def _all_tasks() -> list[str]:
    from visaflow_envs.calvin.sequences import TASK_NAMES

    return list(TASK_NAMES)


COMMANDS = [reproduce_cmd]
