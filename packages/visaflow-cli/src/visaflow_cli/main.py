"""The `visaflow` command line. Subcommands live in `visaflow_cli.commands.*`, one module per area.

Each module exposes `COMMANDS: list[click.Command]`; modules import heavy libraries inside their
command functions so that `visaflow --help` stays fast.
"""

from __future__ import annotations

import importlib
import pkgutil

import click

from visaflow_cli import __version__, commands


def _add_commands(group: click.Group) -> None:
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        for command in getattr(module, "COMMANDS", []):
            group.add_command(command)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.version_option(__version__, prog_name="visaflow")
def cli() -> None:
    """visaflow: robots learn manipulation skills from human video via ViSA-Flow."""


_add_commands(cli)
