"""pluggy hook specifications of the `visaflow` project.

Each hook receives `register(name, factory)`; `factory(**options)` returns the implementation.
"""

from __future__ import annotations

from collections.abc import Callable

import pluggy

PROJECT = "visaflow"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)

Register = Callable[[str, Callable[..., object]], None]


@hookspec
def register_grounders(register: Register) -> None:
    """Register grounders: text phrases -> boxes (kind "grounder")."""


@hookspec
def register_segmenters(register: Register) -> None:
    """Register segmenters: boxes -> masks (kind "segmenter")."""


@hookspec
def register_trackers(register: Register) -> None:
    """Register point trackers, offline and streaming (kind "tracker")."""


@hookspec
def register_encoders(register: Register) -> None:
    """Register frozen image encoders: frames -> tokens (kind "encoder")."""


@hookspec
def register_language_encoders(register: Register) -> None:
    """Register frozen language encoders: texts -> embeddings (kind "language")."""


@hookspec
def register_policies(register: Register) -> None:
    """Register closed-loop policies (kind "policy")."""


@hookspec
def register_envs(register: Register) -> None:
    """Register environments (kind "env")."""


@hookspec
def register_commands(cli) -> None:
    """Add commands to the `visaflow` command line: `cli` is its click.Group (`cli.add_command(...)` or
    `@cli.command()`), as in simonw/llm. A plugin whose hook raises is skipped with a warning."""


#: registry kind -> hook name
KIND_HOOKS: dict[str, str] = {
    "grounder": "register_grounders",
    "segmenter": "register_segmenters",
    "tracker": "register_trackers",
    "encoder": "register_encoders",
    "language": "register_language_encoders",
    "policy": "register_policies",
    "env": "register_envs",
}
