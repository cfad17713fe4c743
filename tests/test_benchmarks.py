"""Smoke test of benchmarks/: the harness imports every benchmark and runs the cheapest (mask) at its quick size.

Timings are never asserted (these machines are noisy); the checks are on structure and on the mask
benchmark's own equality check of the fast and naive Eq. 1 + 2 paths.
"""

from __future__ import annotations

import importlib.util
import inspect
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def harness():
    spec = importlib.util.spec_from_file_location("visaflow_bench_run", BENCH / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_benchmark_file_is_listed_and_importable(harness):
    files = sorted(p.stem.removeprefix("bench_") for p in BENCH.glob("bench_*.py"))
    assert files == sorted(harness.ORDER)
    for name in harness.ORDER:
        module = harness.load(name)
        assert module.__doc__ and name in module.__doc__.split(":")[0]
        assert list(inspect.signature(module.run).parameters) == ["quick"]


def test_mask_benchmark_runs_quick_and_writes_json(harness, tmp_path, capsys):
    out, md = tmp_path / "bench.json", tmp_path / "bench.md"
    assert harness.main(["--only", "mask", "--quick", "--json", str(out), "--markdown", str(md)]) == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].split() == ["name", "baseline", "candidate", "unit", "ratio", "target", "met"]
    data = json.loads(out.read_text())
    assert data["quick"] is True and data["machine"]["cpus"] >= 1
    (row,) = data["results"]
    assert row["name"] == "mask" and "error" not in row
    assert row["details"]["identical_output"] is True
    assert row["ratio"] == pytest.approx(row["baseline_value"] / row["candidate_value"])
    assert isinstance(row["met"], bool) and row["unit"] == "ms"
    table = md.read_text()
    assert "| name | baseline | candidate | unit | ratio | target | met |" in table
    assert f"| mask | naive: {harness.fmt(row['baseline_value'])} |" in table and "- **mask**" in table


def test_unknown_benchmark_name_is_rejected(harness, capsys):
    with pytest.raises(SystemExit):
        harness.main(["--only", "nope"])
    assert "unknown benchmark" in capsys.readouterr().err


def test_failing_benchmark_is_reported_and_the_others_still_run(harness, monkeypatch, tmp_path, capsys):
    (tmp_path / "bench_broken.py").write_text(
        '"""broken: a benchmark whose stage API changed."""\n\n'
        "def run(quick=False):\n    raise RuntimeError('stage API changed')\n")
    (tmp_path / "bench_mask.py").write_text((BENCH / "bench_mask.py").read_text())
    monkeypatch.setattr(harness, "HERE", tmp_path)
    monkeypatch.setattr(harness, "ORDER", ["broken", "mask"])
    monkeypatch.syspath_prepend(str(BENCH))  # the copied mask benchmark imports benchmarks/_common.py
    assert harness.main(["--quick"]) == 1
    printed = capsys.readouterr().out
    assert "broken: ERROR RuntimeError: stage API changed" in printed
    assert any(line.startswith("mask ") for line in printed.splitlines())


def test_store_benchmark_runs_quick(harness, capsys):
    """store reads through the policy's WindowDataset API: an API change must fail here, not only in a final run."""
    assert harness.main(["--only", "store", "--quick"]) == 0
    assert "ERROR" not in capsys.readouterr().out
