"""`visaflow eval`: CALVIN's multistep protocol on the playtable (or real calvin_env), Franka's on franka;
with --tasks, single-task evaluation (N one-subtask episodes per task, visaflow_envs.calvin.single)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from visaflow_cli.options import STAGES, option_flag, split_options, stage_of


def registry_policy_factory(name: str, options: dict[str, Any]) -> Callable[[Any, int], Any]:
    """policy_factory(env, seed) for a registered policy: the expert gets the env and a per-sequence seed;
    other policies are built once per process (weights load once) and reset by the protocol per subtask."""
    from visaflow_core import registry

    cache: dict[str, Any] = {}

    def factory(env, seed: int):
        if name == "expert":
            return registry.create("policy", "expert", env=env, seed=seed, **options)
        if "policy" not in cache:
            cache["policy"] = registry.create("policy", name, **options)
        return cache["policy"]

    return factory


#: flow.json keys of the flow flags (the rest of the spec comes from the model alone)
FLOW_FLAGS = ("grounder", "segmenter", "tracker", "encoder")


def _same(model: Any, given: Any) -> bool:
    """Equal, or two spellings of one existing path (runs/x/mae vs ./runs/x/mae)."""
    if model == given:
        return True
    if isinstance(model, str) and isinstance(given, str) and Path(model).expanduser().exists():
        return Path(model).expanduser().resolve() == Path(given).expanduser().resolve()
    return False


def check_flow_flags(model: dict[str, Any], source: Path, variant: str | None, language: str | None = None,
                     stage_options: tuple[str, ...] = (), **flags: Any) -> dict[str, Any]:
    """The model's flow.json spec, with `STAGE.device=` flow options applied (placement, not a flow setting).

    Every other flag given (not None) must agree with the model: a ClickException names each key that
    disagrees, with the model's and the given value.
    """
    import copy

    from visaflow_cli.config import parse_override

    spec = copy.deepcopy(model["spec"])
    lang = model["language"]
    given: list[tuple[str, Any, Any]] = [(k, spec.get(k), flags.get(k)) for k in FLOW_FLAGS]
    given += [("language", lang["name"], language), ("variant", model.get("variant"), variant)]
    for text in stage_options:  # STAGE.KEY=VALUE, checked by eval_command's split_options
        path, value = parse_override(text)
        options = lang.setdefault("options", {}) if path[0] == "language" else spec[f"{path[0]}_options"]
        if path[1:] == ["device"]:
            options["device"] = value
            continue
        node: Any = options
        for part in path[1:]:
            node = node.get(part, "<unset>") if isinstance(node, dict) else "<unset>"
        key = "language.options" if path[0] == "language" else f"{path[0]}_options"
        given.append((".".join([key, *path[1:]]), node, value))
    wrong = [f"{key}: model {m!r}, given {g!r}" for key, m, g in given if g is not None and not _same(m, g)]
    if wrong:
        raise click.ClickException(f"the flow flags disagree with the model's flow settings ({source}):\n"
                                   + "\n".join(f"  - {w}" for w in wrong)
                                   + "\nDrop these flags (the model's flow.json decides) or pick the model trained on them.")
    return spec


def _config_for_spec(spec: dict[str, Any], language: dict[str, Any]) -> dict[str, Any]:
    """A run config whose `flow_spec(config, "full")` is `spec` (so `validate` builds exactly its plugins)."""
    from visaflow_cli.config import build_config

    config = build_config(None)
    config["flow"].update({k: spec[k] for k in (*FLOW_FLAGS, *(f"{k}_options" for k in FLOW_FLAGS),
                                                "radius", "alpha", "use_segmentation", "manipulator")})
    config["flow"]["points"] = spec["num_points"]
    config["language"] = language
    return config


#: registered policies that run over a flow featurizer built from their model folder's flow.json
FEATURIZED = ("visaflow", "gr-mg", "diffusion")
#: `-o KEY=VALUE` options of each featurized agent besides run_dir and device
AGENT_OPTIONS = {"visaflow": ("temporal_ensemble",), "gr-mg": ("temporal_ensemble",), "diffusion": ()}


def visaflow_policy_factory(env_name: str, options: dict[str, Any], variant: str | None, policy: str = "visaflow",
                            **flow: Any):
    """policy_factory(env, seed) of the `visaflow` agent (or a FEATURIZED baseline) over a StreamingFlow.

    The flow settings come from RUN_DIR/flow.json (written by `visaflow finetune`); flow flags that disagree
    with it are an error, raised before anything is built. Without flow.json they are built from the flags
    (defaults where not given), with a warning. The plugins are then built once, so unknown plugins or
    missing weights fail before any rollout.
    """
    from visaflow_cli.config import build_config
    from visaflow_cli.experiment.catalogue import flow_spec
    from visaflow_cli.experiment.checks import SetupError, validate
    from visaflow_cli.experiment.factories import AgentFactory

    if "run_dir" not in options:
        raise click.UsageError(f"--policy {policy} needs -o run_dir=DIR (a `visaflow finetune` / `visaflow run` "
                               "model folder, e.g. RUN/train/finetune-visa-flow)")
    agent_options = {k: v for k, v in options.items() if k not in ("run_dir", "device")}
    unknown = sorted(set(agent_options) - set(AGENT_OPTIONS.get(policy, ())))
    if unknown:
        known = ", ".join(("run_dir", "device", *AGENT_OPTIONS.get(policy, ())))
        raise click.UsageError(f"-o {', '.join(unknown)}: not an option of --policy {policy} (its options: {known})")
    run_dir = Path(str(options["run_dir"]))
    saved = run_dir / "flow.json"
    if saved.is_file():
        model = json.loads(saved.read_text())
        spec, language = check_flow_flags(model, saved, variant, **flow), model["language"]
        config = _config_for_spec(spec, language)
    else:
        click.echo(f"warning: no {saved}: the flow settings are assumed from the flags and defaults, not checked "
                   "against the model", err=True)
        config = build_config(None, **flow)
        spec, language = flow_spec(config, variant or "full"), config["language"]
    try:
        validate(config, ["full"] if saved.is_file() else [variant or "full"], source=False, robot=False, evaluate=False)
    except SetupError as exc:
        raise click.ClickException(str(exc)) from exc
    return AgentFactory(str(run_dir), spec, language, str(options.get("device", "cpu")), policy=policy,
                        agent_options=agent_options)


def franka_policy_factory(name: str, options: dict[str, Any], seed: int) -> Callable[[str], Any]:
    """policy_factory(setting) as evaluate_franka expects: Franka's scripted expert or a registered policy."""
    from visaflow_core import registry

    def factory(setting: str):
        if name == "expert":
            from visaflow_envs.franka.expert import FrankaExpert

            return FrankaExpert(seed=seed, **options)
        return registry.create("policy", name, **options)

    return factory


def run_evaluation(
    env_name: str,
    scene: str,
    policy_factory: Callable[[Any, int], Any],
    sequences: int = 1000,
    seed: int = 0,
    workers: int = 1,
    out_dir: str | Path | None = None,
    videos: int = 3,
    progress: bool = True,
    render: bool = True,
    label: str = "policy",
    ep_len: int | None = None,
    settings: list[str] | None = None,
    address: str | None = None,
    chain_tasks: list[str] | None = None,
    length: int = 5,
    env_options: dict[str, Any] | None = None,
) -> dict:
    """Dispatch to the env's protocol -> results dict (the CLI engineer calls this with a prebuilt policy_factory).

    playtable / calvin: policy_factory(env, seed) per sequence; franka: policy_factory(setting) (evaluate_franka,
    on `settings`, default all three; videos > 0: the first trial of each as an MP4). `address`: a Ray cluster
    for the multistep protocol's workers (None: a local process pool when workers > 1). chain_tasks / length:
    sequences of that task subset, `length` long; env_options: keyword arguments of the env.
    """
    from visaflow_envs.franka.tasks import EPISODE_LENGTH

    if env_name == "franka":
        from visaflow_envs.franka.evaluate import evaluate_franka

        return evaluate_franka(policy_factory, out_dir, seed, progress, horizon=ep_len or EPISODE_LENGTH,
                               render=render, settings=settings, videos=videos > 0)
    from functools import partial

    from visaflow_envs.calvin.evaluate import EP_LEN, evaluate_multistep

    env_factory = partial(_make_env, env_name, scene, options=env_options)
    return evaluate_multistep(env_factory, policy_factory, sequences=sequences, seed=seed, workers=workers, out_dir=out_dir,
                              videos=videos, progress=progress, ep_len=ep_len or EP_LEN, render=render, label=label,
                              address=address, tasks=chain_tasks, length=length)


def _make_env(env_name: str, scene: str, render: bool = True, options: dict[str, Any] | None = None):
    from visaflow_core import registry

    return registry.create("env", env_name, scene=scene, render=render, **(options or {}))


def parse_tasks(text: str) -> list[str]:
    """'T1,T2' -> [T1, T2]; unknown names are a click error listing the valid ones."""
    from visaflow_envs.calvin.sequences import TASK_NAMES

    tasks = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown or not tasks:
        raise click.BadParameter(f"unknown task(s) {', '.join(unknown) or '(none given)'}; tasks: {', '.join(TASK_NAMES)}",
                                 param_hint="--tasks")
    return tasks


@click.command("eval")
@click.option("--env", "env_name", default="playtable", show_default=True,
              help="Registered env (`visaflow plugins list`): playtable, calvin, franka or a plugin's.")
@click.option("--scene", default="D", show_default=True, help="Evaluation scene (CALVIN ABC->D evaluates on D).")
@click.option("--policy", "policy_name", required=True, help="Registered policy name (`visaflow plugins list`), e.g. expert.")
@option_flag("A policy option (KEY=VALUE, e.g. -o run_dir=MODEL_DIR) or, for --policy visaflow, an option of its flow's "
             "plugins (STAGE.KEY=VALUE, e.g. -o encoder.weights=DIR); repeatable, values parse as TOML.")
@click.option("--sequences", default=1000, show_default=True, help="Number of 5-task sequences (CALVIN: 1000).")
@click.option("--tasks", "task_list", default=None, metavar="T1,T2",
              help="Single-task evaluation of these tasks (then --sequences is ignored); --env franka: these settings.")
@click.option("--episodes", default=30, show_default=True, help="--tasks: episodes per task.")
@click.option("--chain-tasks", default=None, metavar="T1,T2",
              help="Multistep sequences drawn from these tasks only (e.g. the demo's articulated tasks).")
@click.option("--length", default=5, show_default=True, type=click.IntRange(1, 5),
              help="Tasks per multistep sequence (<= the number of task categories in --chain-tasks).")
@click.option("--env-arg", "env_arg_list", multiple=True, metavar="KEY=VALUE",
              help="Keyword argument of the env, e.g. static_size=128 gripper_camera=false segmentation=on_demand "
                   "(the demo's); repeatable.")
@click.option("--start-noise", default=0.0, show_default=True, metavar="CM",
              help="--tasks: move the start tcp this many cm in a random (seeded) direction.")
@click.option("--action-noise", default=0.0, show_default=True, metavar="STD",
              help="--tasks: Gaussian std added to the 6 arm dims of every executed (relative) action.")
@click.option("--seed", default=0, show_default=True, help="Sequence sampling / layout seed (0 = CALVIN's sequence list).")
@click.option("--workers", default=1, show_default=True,
              help="Parallel workers: a local process pool, or Ray actors with --address (1: in process).")
@click.option("--address", default=None, metavar="HOST:PORT",
              help="A Ray cluster for the workers (ray.init(address=...); 'local' starts one here); needs visaflow-envs[ray].")
@click.option("--videos", default=3, show_default=True, help="MP4s of the first N rollouts (per task with --tasks) in RUN_DIR/videos.")
@click.option("--ep-len", default=None, type=int, help="Steps per subtask (default CALVIN's 360).")
@click.option("--render/--no-render", default=None, help="Render observations (default: on, off for the state-based expert).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write the metrics JSON here.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), help="Run folder (results, table, plot, videos).")
@click.option("--grounder", default=None, help="--policy visaflow: grounder of its featurizer [sim].")
@click.option("--segmenter", default=None, help="--policy visaflow: segmenter [sim].")
@click.option("--tracker", default=None, help="--policy visaflow: tracker [lk].")
@click.option("--encoder", default=None, help="--policy visaflow: frozen encoder the features were extracted with [mae].")
@click.option("--language", default=None, help="--policy visaflow: language encoder [minilm].")
@click.option("--variant", type=click.Choice(["full", "no_seg", "no_trace", "no_hand", "no_flow"]), default=None,
              help="--policy visaflow: flow variant (the one it was trained on) [full].")
def eval_command(env_name, scene, policy_name, plugin_options, sequences, task_list, episodes, chain_tasks, length,
                 env_arg_list, start_noise, action_noise, seed, workers, address, videos, ep_len, render, json_out,
                 out_dir, grounder, segmenter, tracker, encoder, language, variant) -> None:
    """Evaluate a policy with CALVIN's multistep protocol: 1..5 tasks in a row and Avg. Len. with 95% CIs;
    with --tasks, N one-subtask episodes per task: success rate per task with Wilson 95% CIs.

    \b
    The `visaflow` policy's flow settings come from its model folder's flow.json (flow flags must agree), e.g.
      visaflow eval --policy visaflow -o run_dir=runs/demo/train/finetune-visa-flow --sequences 20
      visaflow eval --policy visaflow -o run_dir=... --tasks open_drawer,turn_on_led --episodes 30
    """
    from visaflow_core import registry
    from visaflow_envs.calvin.metrics import markdown_table

    registry.get("env", env_name)  # an unknown name fails here, listing the registered ones, before any output
    registry.get("policy", policy_name)
    tasks, settings = None, None
    if task_list is not None and env_name == "franka":
        from visaflow_envs.franka.recording import check_setting

        try:
            settings = [check_setting(t) for t in task_list.split(",") if t.strip()]
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--tasks") from exc
    elif task_list is not None:
        if workers != 1:
            raise click.UsageError("--tasks runs in process: drop --workers")
        tasks = parse_tasks(task_list)
    chain = parse_tasks(chain_tasks) if chain_tasks is not None else None
    env_options = split_options(tuple(f"env.{t}" for t in env_arg_list), ("env",))["env"] if env_arg_list else {}
    options = split_options(plugin_options, (*STAGES, "policy"), default="policy")["policy"]  # checks every -o
    flow_options = tuple(t for t in plugin_options if stage_of(t) is not None)
    if flow_options and policy_name not in FEATURIZED:
        raise click.UsageError(f"{', '.join(flow_options)}: flow-plugin options apply to --policy "
                               f"{' / '.join(FEATURIZED)} only")
    if policy_name in FEATURIZED:
        factory = visaflow_policy_factory(env_name, options, variant, policy=policy_name, grounder=grounder,
                                          segmenter=segmenter, tracker=tracker, encoder=encoder, language=language,
                                          stage_options=flow_options)
        if env_name == "franka":
            from visaflow_cli.experiment.franka import SettingFactory

            factory = SettingFactory(factory, seed)
    elif env_name == "franka":
        factory = franka_policy_factory(policy_name, options, seed)
    else:
        factory = registry_policy_factory(policy_name, options)
    render = (policy_name != "expert") if render is None else render
    if tasks is not None:
        from functools import partial

        from visaflow_envs.calvin.evaluate import EP_LEN
        from visaflow_envs.calvin.single import evaluate_single
        from visaflow_envs.calvin.single import markdown_table as single_table

        results = evaluate_single(partial(_make_env, env_name, scene, options=env_options), factory, tasks, episodes=episodes, seed=seed,
                                  ep_len=ep_len or EP_LEN, start_noise_cm=start_noise, action_noise=action_noise,
                                  out_dir=out_dir, videos=videos, progress=True, render=render, label=policy_name)
        click.echo(single_table(results), nl=False)
    else:
        if env_name == "franka" and out_dir is None:
            raise click.UsageError("--env franka writes its results, chart and videos into a folder: pass --out DIR")
        results = run_evaluation(env_name, scene, factory, sequences=sequences, seed=seed, workers=workers, out_dir=out_dir,
                                 videos=videos, progress=True, render=render, label=policy_name, ep_len=ep_len,
                                 settings=settings, address=address, chain_tasks=chain, length=length,
                                 env_options=env_options)
    if env_name == "franka":
        from visaflow_cli.experiment.franka import franka_row, markdown

        table = {s: {policy_name: franka_row(results, s)} for s in ("move_container", "pick_eggplant",
                                                                      "move_container->pick_eggplant") if s in results}
        click.echo(markdown(table), nl=False)
    if "success_rates" in results and "avg_len" in results:
        click.echo(markdown_table({policy_name: results}), nl=False)
        lo, hi = results["ci95"]["avg_len"]
        click.echo(f"Avg. Len. {results['avg_len']:.2f} (95% CI {lo:.2f}-{hi:.2f}) over {results['sequences']} sequences")
    if json_out is not None:
        compact = {k: v for k, v in results.items() if k != "sequence_results"}
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(compact, indent=2))
        click.echo(f"wrote {json_out}")
    if out_dir is not None:
        click.echo(f"run folder {out_dir}")


COMMANDS = [eval_command]
