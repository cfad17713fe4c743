import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from visaflow_core import hookimpl, hookspecs, registry

TRACKER_PLUGIN = """
from visaflow_core import hookimpl

class StillTracker:
    def __init__(self, tag="default"):
        self.tag = tag

@hookimpl
def register_trackers(register):
    register("outside-still", StillTracker)
"""


class FixturePlugin:
    """A plugin registered in a fixture, as datasette documents for testing plugins."""

    @hookimpl
    def register_trackers(self, register):
        register("fixture-tracker", lambda scale=1: {"scale": scale})

    @hookimpl
    def register_envs(self, register):
        register("fixture-env", dict)


@pytest.fixture
def fixture_plugin(fresh_registry):
    name = registry.register_plugin(FixturePlugin(), name="fixture-plugin")
    yield name
    registry.unregister_plugin(name)


def test_create_passes_options_to_factory(fixture_plugin):
    assert registry.create("tracker", "fixture-tracker", scale=3) == {"scale": 3}
    assert "fixture-tracker" in registry.names("tracker")
    assert "fixture-env" in registry.names("env")
    assert "fixture-tracker" not in registry.names("env")


def test_unknown_name_lists_available_names(fixture_plugin):
    with pytest.raises(registry.UnknownPluginError) as info:
        registry.create("tracker", "does-not-exist")
    message = str(info.value)
    assert "tracker" in message and "'does-not-exist'" in message
    assert "fixture-tracker" in message
    assert "visaflow plugins list" in message
    assert info.value.available == registry.names("tracker")


def test_unknown_kind_is_rejected(fresh_registry):
    with pytest.raises(ValueError, match="kinds are"):
        registry.names("widget")


def test_misspelled_hook_fails_loudly(fresh_registry):
    class Misspelled:
        @hookimpl
        def register_tracker(self, register):  # missing the final "s"
            register("x", object)

    with pytest.raises(registry.PluginError, match="register_tracker"):
        registry.register_plugin(Misspelled(), name="misspelled")
    assert not registry.plugin_manager().has_plugin("misspelled")


def test_outside_entry_point_is_listed_and_created(fresh_registry, outside_distribution):
    outside_distribution("visaflow-outside", {"outside": "outside_tracker_mod"}, {"outside_tracker_mod": TRACKER_PLUGIN})
    entry = registry.get("tracker", "outside-still")
    assert (entry.distribution, entry.version) == ("visaflow-outside", "1.2.3")
    tracker = registry.create("tracker", "outside-still", tag="x")
    assert type(tracker).__name__ == "StillTracker" and tracker.tag == "x"


def test_broken_plugin_warns_and_is_skipped(fresh_registry, outside_distribution):
    outside_distribution(
        "visaflow-broken",
        {"broken": "broken_mod", "outside": "outside_tracker_mod"},
        {"broken_mod": "raise ImportError('boom: missing dependency')", "outside_tracker_mod": TRACKER_PLUGIN},
    )
    with pytest.warns(registry.PluginWarning, match="boom: missing dependency"):
        found = registry.names("tracker")
    assert "outside-still" in found


def test_strict_mode_makes_broken_plugin_fatal(fresh_registry, outside_distribution, monkeypatch):
    outside_distribution("visaflow-broken", {"broken": "broken_mod"}, {"broken_mod": "raise ImportError('boom')"})
    monkeypatch.setenv("VISAFLOW_STRICT_PLUGINS", "1")
    with pytest.raises(registry.PluginError, match="boom"):
        registry.names("tracker")


def test_load_plugins_env_limits_entry_points(fresh_registry, outside_distribution, monkeypatch):
    outside_distribution("visaflow-outside", {"outside": "outside_tracker_mod"}, {"outside_tracker_mod": TRACKER_PLUGIN})
    monkeypatch.setenv("VISAFLOW_LOAD_PLUGINS", "")
    registry.reset()
    assert registry.entries() == []
    monkeypatch.setenv("VISAFLOW_LOAD_PLUGINS", "visaflow-outside")
    registry.reset()
    assert [e.name for e in registry.entries()] == ["outside-still"]


def test_duplicate_name_keeps_first_and_warns(fixture_plugin):
    class Duplicate:
        @hookimpl
        def register_trackers(self, register):
            register("fixture-tracker", lambda: "second")

    registry.register_plugin(Duplicate(), name="duplicate")
    try:
        with pytest.warns(registry.PluginWarning, match="already registered"):
            assert registry.create("tracker", "fixture-tracker") == {"scale": 1}
    finally:
        registry.unregister_plugin("duplicate")


def test_every_hookspec_is_documented_in_readme():
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    specs = [name for name in dir(hookspecs) if name.startswith("register_")]
    assert sorted(specs) == sorted([*hookspecs.KIND_HOOKS.values(), "register_commands"])  # commands: no registry kind
    for name in specs:
        argument = "cli" if name == "register_commands" else "register"
        assert re.search(rf"`{name}\({argument}\)`", readme), f"{name} is not documented in visaflow-core/README.md"
        assert getattr(hookspecs, name).__doc__, f"{name} has no docstring"


def test_plugins_list_json_shows_outside_plugin(tmp_path):
    """End to end through the CLI in a subprocess, with an outside distribution on PYTHONPATH."""
    (tmp_path / "outside_tracker_mod.py").write_text(TRACKER_PLUGIN)
    info = tmp_path / "visaflow_outside-1.2.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: visaflow-outside\nVersion: 1.2.3\n")
    (info / "entry_points.txt").write_text("[visaflow]\noutside = outside_tracker_mod\n")
    try:
        import visaflow_cli  # noqa: F401
    except ImportError:
        pytest.skip("visaflow-cli is not installed")
    out = subprocess.run(
        [sys.executable, "-c", "from visaflow_cli.main import cli; cli()", "plugins", "list", "--json"],
        capture_output=True, text=True, env={"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin",
                                             "VISAFLOW_LOAD_PLUGINS": "visaflow-outside"}, check=True,
    )
    rows = json.loads(out.stdout)
    assert rows == [{"kind": "tracker", "name": "outside-still", "distribution": "visaflow-outside", "version": "1.2.3"}]
