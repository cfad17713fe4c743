"""Pre-flight checks: every plugin name, weight path, data folder and optional engine a run needs, checked
before any long work; every problem is raised at once in one SetupError, each with what to do."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from visaflow_cli.experiment.catalogue import flow_spec
from visaflow_cli.experiment.factories import plugin_key, plugins_of, robot_roots


class SetupError(RuntimeError):
    """Something the run needs is missing; raised before any long work, listing every problem."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"cannot start: {len(problems)} problem(s) found before any work was done:\n{lines}")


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
        for kind, name, options in plugins_of(spec):
            wanted.setdefault(plugin_key(kind, name, options), (kind, name, options, kind))
    lang = config["language"]
    wanted[plugin_key("language", lang["name"], lang.get("options", {}))] = ("language", lang["name"],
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
    problems += check_data(config, source, robot)
    problems += check_engines(config)
    if problems:
        raise SetupError(problems)
    return plugins


def check_engines(config: dict[str, Any]) -> list[str]:
    """Optional engines the configuration chooses (Ray for extract.engine=ray) must import; each problem names
    the extra that installs it and the setting that avoids it. eval.workers > 1 is a local process pool (no Ray)."""
    import importlib.util

    wants = []
    if config.get("extract", {}).get("engine", "local") == "ray":
        wants.append(("extract.engine=ray", "visaflow-encode[ray]", "--set extract.engine=local"))
    if not wants or importlib.util.find_spec("ray") is not None:
        return []
    return [f"{setting} needs Ray, which is not installed: pip install '{extra}' (or {avoid})" for setting, extra, avoid in wants]
