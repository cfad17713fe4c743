"""The plugin registry: pluggy hooks, entry points in group `visaflow`, `create(kind, name, **options)`.

Built-in implementations and third-party ones register the same way: a module (or object) with
`@hookimpl def register_trackers(register): register("lk", LKTracker)` listed as an entry point in
group `visaflow`. Environment variables:

- `VISAFLOW_LOAD_PLUGINS`: comma-separated entry-point or distribution names to load (empty: none).
- `VISAFLOW_STRICT_PLUGINS=1`: a plugin that fails to import raises instead of warning.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pluggy

from visaflow_core import hookspecs
from visaflow_core.hookspecs import KIND_HOOKS, PROJECT

ENTRY_POINT_GROUP = "visaflow"
KINDS: tuple[str, ...] = tuple(KIND_HOOKS)


class PluginWarning(UserWarning):
    """A plugin could not be loaded and was skipped."""


class PluginError(RuntimeError):
    """A plugin could not be loaded (strict mode) or is malformed."""


class UnknownPluginError(KeyError):
    """No plugin of this kind has this name."""

    def __init__(self, kind: str, name: str, available: list[str]):
        self.kind, self.name, self.available = kind, name, available
        listing = ", ".join(available) if available else "none installed"
        plural = kind[:-1] + "ies" if kind.endswith("y") else kind + "s"
        super().__init__(
            f"Unknown {kind} {name!r}. Available {plural}: {listing}. "
            f"Run `visaflow plugins list` to see every plugin and the package that provides it."
        )

    def __str__(self) -> str:  # KeyError quotes its message otherwise
        return str(self.args[0])


@dataclass(frozen=True)
class Entry:
    """One registered implementation."""

    kind: str
    name: str
    factory: Callable[..., Any]
    plugin: str
    distribution: str | None
    version: str | None


_pm: pluggy.PluginManager | None = None
_dists: dict[str, tuple[str | None, str | None]] = {}


def _strict() -> bool:
    return os.environ.get("VISAFLOW_STRICT_PLUGINS", "") not in ("", "0", "false")


def _allowed(ep: md.EntryPoint) -> bool:
    selection = os.environ.get("VISAFLOW_LOAD_PLUGINS")
    if selection is None:
        return True
    names = {s.strip() for s in selection.split(",") if s.strip()}
    dist = ep.dist.name if ep.dist is not None else None
    return ep.name in names or (dist is not None and dist in names)


def plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager, loading entry points on first use."""
    global _pm
    if _pm is None:
        pm = pluggy.PluginManager(PROJECT)
        pm.add_hookspecs(hookspecs)
        _pm = pm
        for ep in md.entry_points(group=ENTRY_POINT_GROUP):
            if not _allowed(ep):
                continue
            dist = ep.dist.name if ep.dist is not None else None
            version = ep.dist.version if ep.dist is not None else None
            try:
                module = ep.load()
            except Exception as exc:  # a broken plugin must never break the CLI
                message = f"visaflow plugin {ep.name!r} ({dist}) failed to import and was skipped: {exc!r}"
                if _strict():
                    raise PluginError(message) from exc
                warnings.warn(message, PluginWarning, stacklevel=2)
                continue
            if pm.is_registered(module) or pm.has_plugin(ep.name):
                continue
            register_plugin(module, name=ep.name, distribution=dist, version=version)
    return _pm


def register_plugin(plugin: object, name: str | None = None, distribution: str | None = None,
                    version: str | None = None) -> str:
    """Register a plugin object or module; misspelled hook implementations raise PluginError."""
    pm = plugin_manager()
    plugin_name = pm.register(plugin, name=name)
    assert plugin_name is not None
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        pm.unregister(name=plugin_name)
        raise PluginError(
            f"visaflow plugin {plugin_name!r} implements a hook that does not exist ({exc}). "
            f"Valid hooks: {', '.join(KIND_HOOKS.values())}."
        ) from exc
    _dists[plugin_name] = (distribution, version)
    return plugin_name


def unregister_plugin(name: str) -> None:
    """Remove a plugin registered under `name` (tests use this to clean up)."""
    plugin_manager().unregister(name=name)
    _dists.pop(name, None)


def reset() -> None:
    """Forget all plugins; the next call reloads entry points (honours changed env vars)."""
    global _pm
    _pm = None
    _dists.clear()


def _check_kind(kind: str) -> str:
    if kind not in KIND_HOOKS:
        raise ValueError(f"Unknown plugin kind {kind!r}; kinds are: {', '.join(KINDS)}")
    return kind


def entries(kind: str | None = None) -> list[Entry]:
    """Every registered implementation (of one kind, or all), sorted by kind then name."""
    pm = plugin_manager()
    kinds = [_check_kind(kind)] if kind is not None else list(KINDS)
    found: dict[tuple[str, str], Entry] = {}
    for k in kinds:
        for impl in getattr(pm.hook, KIND_HOOKS[k]).get_hookimpls():
            dist, version = _dists.get(impl.plugin_name, (None, None))

            def register(name: str, factory: Callable[..., Any], _k=k, _impl=impl, _d=dist, _v=version):
                key = (_k, name)
                if key in found:
                    warnings.warn(
                        f"{_k} {name!r} from plugin {_impl.plugin_name!r} ignored: already registered by "
                        f"{found[key].plugin!r}",
                        PluginWarning,
                        stacklevel=2,
                    )
                    return
                if not callable(factory):
                    raise PluginError(f"plugin {_impl.plugin_name!r} registered a non-callable {_k} {name!r}")
                found[key] = Entry(_k, name, factory, _impl.plugin_name, _d, _v)

            impl.function(register=register)
    return sorted(found.values(), key=lambda e: (e.kind, e.name))


def names(kind: str) -> list[str]:
    """Sorted names registered for `kind`."""
    return [e.name for e in entries(kind)]


def get(kind: str, name: str) -> Entry:
    """The entry for `kind`/`name`, or UnknownPluginError listing what exists."""
    available = entries(kind)
    for entry in available:
        if entry.name == name:
            return entry
    raise UnknownPluginError(kind, name, [e.name for e in available])


def create(kind: str, name: str, **options: Any) -> Any:
    """Instantiate the `kind` plugin called `name` with `factory(**options)`."""
    return get(kind, name).factory(**options)
