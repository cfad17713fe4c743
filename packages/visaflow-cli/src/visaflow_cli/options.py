"""One spelling for plugin options on every command: `-o/--option [STAGE.]KEY=VALUE`, repeatable.

STAGE names the plugin the option is for (grounder, segmenter, tracker, encoder, language; `visaflow eval`
also policy); a bare KEY goes to the command's own plugin where it has one (the tracker of `visaflow track`,
the encoder of `visaflow encode probe`, the policy of `visaflow eval`). Values parse as TOML (0.3, true,
[1, 2], "a b"), anything else stays a string.
"""

from __future__ import annotations

from typing import Any

import click

#: The flow stages whose plugins take options, and with the language encoder.
FLOW_STAGES = ("grounder", "segmenter", "tracker", "encoder")
STAGES = (*FLOW_STAGES, "language")


def option_flag(help_text: str, dest: str = "plugin_options", metavar: str = "[STAGE.]KEY=VALUE"):
    """The `-o/--option [STAGE.]KEY=VALUE` click option, into the parameter `dest`."""
    return click.option("-o", "--option", dest, multiple=True, metavar=metavar, help=help_text)


def _stage_in(path: list[str], stages: tuple[str, ...]) -> str | None:
    return path[0] if len(path) > 1 and path[0] in stages else None


def stage_of(text: str, stages: tuple[str, ...] = STAGES) -> str | None:
    """The STAGE an `-o STAGE.KEY=VALUE` text names (one of `stages`), else None (a bare KEY=VALUE)."""
    from visaflow_cli.config import parse_override

    return _stage_in(parse_override(text)[0], stages)


def split_options(texts: tuple[str, ...] | list[str], stages: tuple[str, ...] = STAGES,
                  default: str | None = None) -> dict[str, dict[str, Any]]:
    """("tracker.win_size=15", "run_dir=x", ...) -> {stage: {key: value}} with every stage of `stages` (and
    `default`) present; a bare KEY goes to `default` (a click.BadParameter naming the stages when None);
    STAGE.A.B=V nests ({"A": {"B": V}}); hyphens in the option's name become underscores."""
    from visaflow_cli.config import ConfigError, parse_override, set_path

    known = tuple(dict.fromkeys((*stages, *([default] if default else []))))
    out: dict[str, dict[str, Any]] = {stage: {} for stage in known}
    for text in texts:
        try:
            path, value = parse_override(text)
        except ConfigError as exc:
            raise click.BadParameter(str(exc), param_hint="-o") from exc
        if (stage := _stage_in(path, known)) is not None:
            path = path[1:]
        elif default is not None:
            stage = default
        else:
            raise click.BadParameter(f"{text!r}: expected STAGE.KEY=VALUE with STAGE one of {', '.join(known)}",
                                     param_hint="-o")
        path = [path[0].replace("-", "_"), *path[1:]]  # the option is a keyword argument: box-threshold = box_threshold
        try:
            set_path(out[stage], path, value)
        except ConfigError as exc:
            raise click.BadParameter(f"{text!r}: {exc}", param_hint="-o") from exc
    return out
