import textwrap

import pytest
from visaflow_core import registry


@pytest.fixture
def fresh_registry(monkeypatch):
    """A registry reloaded from entry points, reset again afterwards."""
    monkeypatch.delenv("VISAFLOW_LOAD_PLUGINS", raising=False)
    monkeypatch.delenv("VISAFLOW_STRICT_PLUGINS", raising=False)
    registry.reset()
    yield registry
    registry.reset()


@pytest.fixture
def outside_distribution(tmp_path, monkeypatch):
    """Install (onto sys.path) a fake distribution with `visaflow` entry points; returns a maker."""

    def make(dist: str, entry_points: dict[str, str], modules: dict[str, str]):
        for name, source in modules.items():
            (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
        info = tmp_path / f"{dist.replace('-', '_')}-1.2.3.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.2.3\n")
        lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
        (info / "entry_points.txt").write_text(f"[visaflow]\n{lines}\n")
        monkeypatch.syspath_prepend(str(tmp_path))
        registry.reset()
        return tmp_path

    return make
