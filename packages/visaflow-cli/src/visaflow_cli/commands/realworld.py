"""`visaflow realworld [--quick]`: the paper's real-world experiment (its Fig. 7) on the MuJoCo Franka scene, end to end.

Records the scripted experts for MoveContainer, PickEggplant and the two-stage MoveContainer -> PickEggplant (46 / 54
/ 50 demos), generates hand videos, pre-trains a small MAE on both domains' frames, runs stage 1 on the hand videos,
then per setting trains three arms on that setting's demos (one policy per setting, as the paper does):

- ViSA-Flow: the full flow, stage 1 then stage 2;
- GR-MG: the no-flow features (raw frames through the same frozen encoder), stage 1 on the videos' no-flow features
  (GR-MG pre-trains on video too), stage 2 with a goal-image token (`gr-mg` policy plugin);
- Diffusion Policy: the no-flow features, 1-D conditional U-Net, DDPM / DDIM (`diffusion` policy plugin).

Each is evaluated on the setting's 12 fixed initial positions. RUN/results.json {"settings": {SETTING: {ARM:
{"successes", "trials", "subtasks"}}}}, results.md, real_world.png (the paper's chart) and one MP4 per arm and
setting in RUN/videos. Per-setting run folders: RUN/settings/<setting>/ (resumable like every run).
`--set realworld.arms='["ViSA-Flow"]'` runs a subset of the arms, `--set realworld.demos.SETTING=0` skips a setting.
`realworld.overrides.ARM` are that arm's own model config fields (on top of `policy.overrides`, also for its stage 1):
by default ViSA-Flow's flow tokens and z_dropout 0.5 (the cli README's "Why PickEggplant fails, measured").
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import click

from visaflow_cli.commands.run import common_options
from visaflow_cli.config import build_config

#: the arms, the flow variant they train on and their policy plugin
ARMS = {
    "ViSA-Flow": {"variant": "full", "stage1": True, "policy": "visaflow"},
    "GR-MG": {"variant": "no_flow", "stage1": True, "policy": "gr-mg"},
    "Diffusion Policy": {"variant": "no_flow", "stage1": False, "policy": "diffusion"},
}


def _slug(setting: str) -> str:
    return setting.replace("->", "-then-")


@click.command("realworld")
@click.option("--quick", is_flag=True, help="Toy size (well under 3 minutes on 2 cores): 1 demo per setting, a few "
                                            "training steps, 2-step episodes; the same path and outputs.")
@common_options
def realworld_cmd(quick: bool, **kwargs) -> None:
    """The paper's real-world experiment on the MuJoCo Franka scene: ViSA-Flow vs GR-MG vs Diffusion Policy on
    MoveContainer, PickEggplant and MoveContainer -> PickEggplant, 12 trials each."""
    from visaflow_cli.config import DEFAULTS, REALWORLD, REALWORLD_QUICK, deep_merge
    from visaflow_cli.experiment.checks import validate
    from visaflow_cli.experiment.factories import map_in_processes
    from visaflow_cli.experiment.franka import collect, write_results
    from visaflow_cli.experiment.stages import Experiment, run_in_processes
    from visaflow_cli.runs import Run

    started = time.time()
    out = (kwargs["out"] or Path("runs") / ("realworld-quick" if quick else "realworld")).resolve()
    base = deep_merge(DEFAULTS, deep_merge(REALWORLD, REALWORLD_QUICK) if quick else REALWORLD)
    base["data"]["source"] = str(out / "data" / "hand")
    base["flow"]["encoder_options"] = {"weights": str(out / "mae")}
    config = build_config(base, **kwargs)
    r, seed = config["realworld"], int(config["seed"])
    if config["eval"]["env"] != "franka":
        raise click.UsageError("visaflow realworld runs on the franka env (drop --env)")
    for key, names in (("arms", r["arms"]), ("overrides", list(r["overrides"]))):
        unknown = [a for a in names if a not in ARMS]
        if unknown or (key == "arms" and not names):
            raise click.UsageError(f"realworld.{key}: unknown arm(s) {', '.join(map(repr, unknown)) or '(none given)'}; "
                                   f"arms: {', '.join(ARMS)}")
    chosen = {name: ARMS[name] for name in r["arms"]}
    arm_overrides = {name: dict(r["overrides"].get(name) or {}) for name in chosen}
    own_mae = config["flow"]["encoder"] == "mae" and config["flow"]["encoder_options"].get("weights") == str(out / "mae")
    variants = list(dict.fromkeys(a["variant"] for a in chosen.values()))
    plugins = validate(config, variants, source=False, robot=False, evaluate=True, defer_encoder=own_mae)
    run = Run(out, config, force=kwargs["force"])
    settings = [s for s, n in r["demos"].items() if int(n) > 0]
    roots = {s: out / "data" / f"franka-{_slug(s)}" for s in settings}
    by_cost = sorted(settings, key=lambda s: "->" not in s)  # the two-stage setting's episodes are the longest
    workers = int(r["workers"])

    def videos():
        from visaflow_envs.videos import generate_videos

        size = int(r["video_size"])
        s = generate_videos(out / "data" / "hand", int(r["videos"]), seed=seed, size=(size, size),
                            frames=tuple(r["video_frames"]), progress=None)
        click.echo(f"hand videos: {s['n']} clips in {s['seconds']:.1f} s")
        return {"n": s["n"], "seconds": s["seconds"]}

    def robot():
        jobs = [(str(roots[s]), s, int(r["demos"][s]), seed, float(r["noise"]), float(r["start_noise"]),
                 float(r["pushes"]), config["language"]["name"]) for s in by_cost]
        done = dict(zip(by_cost, map_in_processes(_record_setting, jobs, "franka recording", "setting", workers)))
        for setting in settings:
            s = done[setting]
            click.echo(f"franka demos {setting}: {s['episodes']} episodes, {s['windows']} windows, {s['frames']} frames")
        return {setting: done[setting] for setting in settings}

    def mae():
        import numpy as np
        from visaflow_encode.pretrain_mae import load_frames, pretrain_mae

        m = r["mae"]
        sources = [out / "data" / "hand", *roots.values()]
        cap = int(m["max_frames"]) // len(sources)
        frames = np.concatenate([load_frames(s, max_frames=cap, seed=seed) for s in sources])
        pretrain_mae(frames, out / "mae", m.get("config", {}), epochs=int(m["epochs"]), batch_size=int(m["batch_size"]),
                     lr=float(m.get("lr", 1e-3)), seed=seed, log=click.echo)
        return {"frames": len(frames)}

    run.stage("realworld-videos", videos, key={k: r[k] for k in ("videos", "video_size", "video_frames")} | {"seed": seed})
    run.stage("realworld-robot", robot, key={"demos": r["demos"], "noise": r["noise"], "start_noise": r["start_noise"],
                                             "seed": seed} | ({"pushes": r["pushes"]} if r["pushes"] else {}))
    if own_mae:
        run.stage("realworld-mae", mae, key={"mae": r["mae"], "seed": seed, "videos": run.done("realworld-videos")["key"],
                                             "robot": run.done("realworld-robot")["key"]})
    plugins.update(validate(config, variants, source=True, robot=False, evaluate=False))
    stage1 = Experiment(run, config, {}, echo=click.echo, plugins=plugins)
    # stage 1 of a variant takes the model overrides of the arm that starts from it (one such arm per variant)
    staged = {a["variant"]: arm_overrides[name] for name, a in chosen.items() if a["stage1"]}
    experiments = {}
    for setting in settings:
        sub = copy.deepcopy(config)
        sub["data"]["robot"] = [str(roots[setting])]
        sub["finetune"]["epochs"] = float(r["epochs"]["sequence" if "->" in setting else "single"])
        arms = {name: {"variant": a["variant"], "policy": a["policy"], "pretrain": False,
                       "init": str(stage1.pretrain_dir(a["variant"])) if a["stage1"] else None,
                       "overrides": arm_overrides[name]}
                for name, a in chosen.items()}
        experiments[setting] = Experiment(Run(out / "settings" / _slug(setting), sub, force=kwargs["force"]), sub,
                                          arms, echo=click.echo, plugins=plugins)
    # `workers` processes at once: stage 1 and every setting's feature extraction, then every (setting, arm)'s
    # fine-tuning and evaluation, the longest (two-stage) settings first
    run_in_processes([stage1.job("pretrain", v, o) for v, o in staged.items()]
                     + [experiments[s].job("features", "robot", v) for s in by_cost for v in variants],
                     "stage 1 and features", workers)
    run_in_processes([experiments[s].job("evaluate", arm) for s in by_cost for arm in chosen], "arms", workers)

    table: dict[str, dict] = {}
    videos_out: dict[str, dict[str, str]] = {}
    for setting in settings:
        exp = experiments[setting]
        click.echo(f"\n== {setting}: {', '.join(exp.arms)} ==")
        rows, videos = collect({arm: exp.evaluate(arm) for arm in exp.arms}, run.path("videos"))
        table[setting] = rows[setting]
        videos_out[setting] = videos.get(setting, {})
        click.echo(", ".join(f"{arm} {row['successes']}/{row['trials']}" for arm, row in table[setting].items()))
    wall = round(time.time() - started, 1)
    notes = [(f"Data: {', '.join(f'{s} {int(n)}' for s, n in r['demos'].items())} scripted-expert demos (action noise "
             f"{r['noise']}" + (f", DART-style pushes at a rate of {r['pushes']} a step" if r["pushes"] else "")
             + f"), {r['videos']} generated hand videos for stage 1; the MAE encoder is pre-trained here on both "
             "domains' frames. GR-MG's goal image at evaluation: the mean final-frame feature of the setting's training "
             "demos (no goal-image generator is trained here). Measured, not tuned."), f"Wall time: {wall / 60:.1f} min."]
    text = write_results(out, "realworld-quick" if quick else "realworld", table,
                         {"videos": videos_out, "wall_s": wall, "seed": seed}, notes)
    click.echo("")
    click.echo(text, nl=False)
    click.echo(f"\nrealworld: {wall / 60:.1f} min; run folder {out} (results.md, results.json, real_world.png, videos/)")


def _record_setting(job: tuple) -> dict:
    """Record one setting's scripted-expert demos (`record_franka`) in a process of its own -> its summary."""
    from visaflow_envs.franka.recording import record_franka

    root, setting, demos, seed, noise, start_noise, pushes, language = job
    return record_franka(root, {setting: demos}, seed=seed, noise=noise, start_noise_cm=start_noise, pushes=pushes,
                         language=language)


COMMANDS = [realworld_cmd]
