"""The `visaflow` command line. Subcommands live in `visaflow_cli.commands.*`, one module per area.

Each module exposes `COMMANDS: list[click.Command]`; modules import heavy libraries inside their
command functions so that `visaflow --help` stays fast.

One error path: an expected failure (`expected_errors()`: an unknown plugin, a bad configuration, missing data
or weights, a run folder started with other inputs, ...) exits 1 with its message, no traceback, unless
`visaflow --debug` or VISAFLOW_DEBUG=1 asks for one. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import importlib
import os
import pkgutil

import click

from visaflow_cli import __version__, commands


def expected_errors() -> tuple[type[BaseException], ...]:
    """The exception types whose message is the whole story for a user (each names the problem and the fix)."""
    from visaflow_core.datasets.calvin import CalvinDatasetError
    from visaflow_core.datasets.sthv2 import SthV2Error
    from visaflow_core.extras import MissingExtraError
    from visaflow_core.featurestore import FeatureStoreError
    from visaflow_core.registry import PluginError, UnknownPluginError
    from visaflow_core.video import VideoError
    from visaflow_core.weights import WeightsNotFoundError
    from visaflow_policy.checkpoint import CheckpointMismatchError
    from visaflow_policy.trainer import NonFiniteLossError

    from visaflow_cli.config import ConfigError
    from visaflow_cli.experiment.checks import SetupError
    from visaflow_cli.runs import RunConflictError

    return (UnknownPluginError, PluginError, ConfigError, SetupError, RunConflictError, WeightsNotFoundError,
            CalvinDatasetError, SthV2Error, FeatureStoreError, VideoError, CheckpointMismatchError, NonFiniteLossError,
            MissingExtraError)


def _debug(ctx: click.Context) -> bool:
    return bool(ctx.params.get("debug")) or os.environ.get("VISAFLOW_DEBUG", "") not in ("", "0")


class VisaflowGroup(click.Group):
    """A click group that turns `expected_errors()` into one-paragraph errors (exit 1)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except Exception as exc:
            if isinstance(exc, click.ClickException) or _debug(ctx) or not isinstance(exc, expected_errors()):
                raise
            message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            raise click.ClickException(f"{message}\n(the traceback: rerun with --debug or VISAFLOW_DEBUG=1)") from exc


def _add_commands(group: click.Group) -> None:
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        for command in getattr(module, "COMMANDS", []):
            group.add_command(command)


@click.group(cls=VisaflowGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.version_option(__version__, prog_name="visaflow")
@click.option("--debug", is_flag=True, help="Show the traceback of an expected error (also VISAFLOW_DEBUG=1).")
def cli(debug: bool) -> None:
    """visaflow: robots learn manipulation skills from human video via ViSA-Flow."""


def add_plugin_commands(group: click.Group) -> None:
    """Every plugin's `register_commands(cli)` hook; one that raises warns (PluginWarning) and is skipped."""
    import warnings

    from visaflow_core import registry

    for impl in registry.plugin_manager().hook.register_commands.get_hookimpls():
        try:
            impl.function(cli=group)
        except Exception as exc:  # noqa: BLE001 - a broken plugin must never break the CLI
            warnings.warn(f"visaflow plugin {impl.plugin_name!r} failed to add its commands and was skipped: {exc!r}",
                          registry.PluginWarning, stacklevel=2)


_add_commands(cli)
add_plugin_commands(cli)
