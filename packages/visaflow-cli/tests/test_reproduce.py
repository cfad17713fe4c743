"""`visaflow reproduce`: its arms and fractions, the ABC recording order behind the 10% rule, and `--quick` end to end
(record, videos, every arm trained and evaluated, the three tables beside the paper's, then a rerun that resumes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from visaflow_cli.commands.reproduce import PAPER, recording_jobs, reproduce_arms


def _visaflow(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("visaflow")
    return subprocess.run([str(exe), *args], check=False, capture_output=True, text=True, timeout=timeout)


def test_arms_are_table_ii_at_the_fraction_and_table_iii_without_training_the_fraction_twice():
    arms = reproduce_arms(10)
    assert list(arms) == ["ViSA-Flow", "w/o pre", "w/o Seg", "w/o Trace", "w/o Hand", "5%", "50%"]
    assert {a: (s["variant"], s["pretrain"], s["percent"]) for a, s in arms.items()} == {
        "ViSA-Flow": ("full", True, 10.0), "w/o pre": ("full", False, 10.0), "w/o Seg": ("no_seg", True, 10.0),
        "w/o Trace": ("no_trace", True, 10.0), "w/o Hand": ("no_hand", True, 10.0), "5%": ("full", True, 5.0),
        "50%": ("full", True, 50.0)}
    assert [a for a in reproduce_arms(20) if a.endswith("%")] == ["5%", "10%", "50%"]


def test_recording_jobs_deal_tasks_to_folders_and_spread_the_largest_fraction_over_the_scenes(tmp_path):
    tasks = ["open_drawer", "close_drawer", "turn_on_led"]
    jobs = recording_jobs(tmp_path, ("A", "B", "C"), tasks, per_task=262, workers=2)
    assert [j["tasks"] for j in jobs] == [["open_drawer", "turn_on_led"], ["close_drawer"]]
    assert {j["per_scene"] for j in jobs} == {88} and len({j["out"] for j in jobs}) == 2  # ceil(262 / 3)
    assert recording_jobs(tmp_path, ("D",), tasks, per_task=52, workers=8)[0]["per_scene"] == 52


@pytest.mark.slow
def test_abc_recording_alternates_scenes_so_the_first_k_demos_of_a_task_cover_them(tmp_path):
    from visaflow_cli.commands.reproduce import record_task_group
    from visaflow_core.datasets.calvin import CalvinDataset, select_split

    job = recording_jobs(tmp_path, ("A", "B", "C"), ["turn_on_led"], per_task=6, workers=1)[0]
    record_task_group(job | {"seed": 0, "noise": 0.05})
    annotations = CalvinDataset(tmp_path / "robot-0", "training").annotations
    assert [a.scene for a in annotations] == ["A", "B", "C", "A", "B", "C"]  # annotation order: one round per rep
    assert sorted(a.scene for a in select_split(annotations, per_task=3)) == ["A", "B", "C"]  # the first K per task


@pytest.mark.slow
def test_reproduce_quick_writes_the_three_tables_and_a_rerun_resumes(tmp_path):
    out = tmp_path / "reproduce"
    done = _visaflow("reproduce", "--setting", "d-d", "--quick", "--out", str(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for title in ("Table I: ViSA-Flow (D->D)", "Table II: ablations (D->D)", "Table III: data scaling (D->D)"):
        assert title in done.stdout
    assert "| w/o pre, paper (ABC->D 10%) | 16.0% | 1.6% | 0.0% | 0.0% | 0.0% | 0.18 |" in done.stdout
    assert "| 50%, paper (ABC->D 50%) | 93.8% | 85.4% | 76.2% | 68.8% | 58.8% | 3.83 |" in done.stdout
    assert "wall time:" in done.stdout

    results = json.loads((out / "results.json").read_text())
    assert list(results["arms"]) == list(reproduce_arms(10))
    assert results["setting"] == "d-d" and results["fraction"] == 10.0 and results["paper"] == PAPER
    assert results["eval"]["sequences"] == 1 and results["eval"]["scene"] == "D"
    tables = results["tables"]
    assert [e["arm"] for e in tables["I"]] == ["ViSA-Flow"]
    assert [e["arm"] for e in tables["II"]] == ["w/o pre", "w/o Seg", "w/o Trace", "w/o Hand", "ViSA-Flow"]
    assert [(e["arm"], e["percent"]) for e in tables["III"]] == [("5%", 5.0), ("ViSA-Flow", 10.0), ("50%", 50.0)]
    for entry in (*tables["I"], *tables["II"], *tables["III"]):
        here = entry["here"]
        assert here["success_rates"] == results["arms"][entry["arm"]]["success_rates"]
        assert here["avg_len"] == pytest.approx(sum(here["success_rates"]))
        assert len(entry["paper"]["success_rates"]) == 5
    assert {"record", "videos", "extract", "pretrain", "finetune", "eval"} <= set(results["stage_totals"])
    markdown = (out / "results.md").read_text()
    assert "### Table III: data scaling (D->D)" in markdown and "wall time:" in markdown
    # one extraction per variant and the percentage it needs: the ablations do not extract the 50% arm's demos
    assert json.loads((out / "stages" / "extract-robot-full.json").read_text())["key"]["source"][2] == 50.0
    assert json.loads((out / "stages" / "extract-robot-no_seg.json").read_text())["key"]["source"][2] == 10.0
    assert not (out / "train" / "finetune-10pct").exists()  # Table III's 10% row is the ViSA-Flow arm

    again = _visaflow("reproduce", "--setting", "d-d", "--quick", "--out", str(out))
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert json.loads((out / "results.json").read_text())["arms"] == results["arms"]
    log = (out / "run.log").read_text()
    for stage in ("reproduce-robot", "reproduce-videos", "pretrain-no_seg", "finetune-50pct", "eval-visa-flow"):
        assert f"stage {stage} already finished" in log, stage
    other = _visaflow("reproduce", "--setting", "abc-d", "--quick", "--out", str(out))  # other inputs: refused
    assert other.returncode != 0 and "reproduce.setting: 'd-d' -> 'abc-d'" in other.stderr
