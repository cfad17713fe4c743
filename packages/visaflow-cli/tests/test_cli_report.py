"""Reports: results.json / results.md / success plot from metrics, training curves, the flow overlay."""

from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner
from visaflow_cli.config import resolve
from visaflow_cli.experiment.checks import missing_paths
from visaflow_cli.main import cli
from visaflow_cli.report import draw_overlay, paired_difference, training_curves, write_results
from visaflow_envs.calvin.metrics import summarize

PNG = b"\x89PNG\r\n\x1a\n"


def test_write_results_has_the_papers_table(tmp_path):
    # six failed sequences: the Wilson lower bound of a zero rate is 2.8e-17, which must not break the plot
    rows = {"ViSA-Flow": summarize([5, 3, 1, 0]), "w/o pre": summarize([1, 0, 0, 0]), "baseline": summarize([0] * 6)}
    config = resolve(overrides=["eval.sequences=4"])
    table = write_results(tmp_path, "ablate", rows, config, {"wall_s": 1.0}, notes=["a note"])
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["arms"]["ViSA-Flow"]["success_rates"] == [0.75, 0.5, 0.5, 0.25, 0.25]
    assert data["arms"]["ViSA-Flow"]["avg_len"] == 2.25 and data["experiment"] == "ablate"
    # each arm also carries CALVIN's own keys
    assert data["arms"]["ViSA-Flow"]["avg_seq_len"] == 2.25
    assert data["arms"]["w/o pre"]["chain_sr"] == {"1": 0.25, "2": 0.0, "3": 0.0, "4": 0.0, "5": 0.0}
    md = (tmp_path / "results.md").read_text()
    assert table in md and "| ViSA-Flow | 75.0% | 50.0% | 50.0% | 25.0% | 25.0% | 2.25 |" in md
    assert "4 sequences of 5 subtasks, EP_LEN 360" in md and "a note" in md
    assert (tmp_path / "success_rates.png").read_bytes()[:8] == PNG


def test_training_curves_from_metrics_jsonl(tmp_path):
    for name, scale in (("pretrain-full", 1.0), ("finetune-visa-flow", 2.0)):
        folder = tmp_path / name
        folder.mkdir()
        lines = [json.dumps({"step": s, "loss": scale / s}) for s in range(1, 11)]
        (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    (tmp_path / "empty").mkdir()  # a folder without metrics is skipped
    training_curves({p.name: p for p in tmp_path.iterdir()}, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:8] == PNG


def test_overlay_tints_the_mask_and_marks_lost_points():
    frame = np.full((40, 50, 3), 100, np.uint8)
    points = np.array([[10.0, 10.0], [30.0, 20.0]], np.float32)
    out = draw_overlay(frame, points, np.array([True, False]), radius=4.0)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert tuple(out[10, 10]) == (0, 255, 0)  # a visible point
    assert tuple(out[20, 30]) == (255, 0, 0)  # a lost point is drawn but lights no mask
    assert out[10, 13, 0] > 100 and out[10, 13, 2] < 100  # orange tint inside the radius of the visible point
    assert tuple(out[20, 34]) == (100, 100, 100)


def test_missing_paths_tells_paths_from_hub_ids(tmp_path):
    (tmp_path / "w.pth").write_bytes(b"")
    options = {"weights": "facebook/cotracker3", "checkpoint": str(tmp_path / "w.pth"),
               "config": str(tmp_path / "none.py"), "text_encoder": "./bert", "mode": "offline"}
    assert missing_paths(options) == [("config", str(tmp_path / "none.py")), ("text_encoder", "./bert")]
    assert missing_paths({"weights": "random"}) == []


def test_paired_difference_compares_the_same_sequences(tmp_path):
    def evaluation(name, completed):
        folder = tmp_path / name
        folder.mkdir()
        runs = [{"index": i, "tasks": ["open_drawer", f"t{i}"], "completed": c} for i, c in enumerate(completed)]
        (folder / "sequences.json").write_text(json.dumps(runs))
        return folder

    a, b = evaluation("a", [3, 1, 0, 2]), evaluation("b", [1, 1, 2, 0, 3])  # b's fifth sequence: a never ran it
    d = paired_difference(a, b)
    assert d["sequences"] == 4 and d["mean"] == (2 + 0 - 2 + 2) / 4 and (d["ahead"], d["behind"]) == (2, 1)
    assert d["ci95"][0] < d["mean"] < d["ci95"][1]
    assert paired_difference(a, a) == {"mean": 0.0, "ci95": [0.0, 0.0], "sequences": 4, "ahead": 0, "behind": 0}


def run_folder(root, completed, config=None):
    """A run folder as the demo writes it: results.json's arms, each arm's eval/<slug>/sequences.json, config.json."""
    for arm, done in completed.items():
        folder = root / "eval" / {"ViSA-Flow": "visa-flow", "w/o pre": "wo-pre"}[arm]
        folder.mkdir(parents=True)
        runs = [{"index": i, "tasks": ["open_drawer", f"t{i}"], "completed": c} for i, c in enumerate(done)]
        (folder / "sequences.json").write_text(json.dumps(runs))
    (root / "results.json").write_text(json.dumps({"arms": {arm: {} for arm in completed}}))
    if config is not None:
        (root / "config.json").write_text(json.dumps(config))
    return root


def test_compare_pairs_the_arms_of_two_run_folders(tmp_path):
    more = run_folder(tmp_path / "more", {"ViSA-Flow": [3, 2, 1], "w/o pre": [1, 1, 1]})
    base = run_folder(tmp_path / "base", {"ViSA-Flow": [1, 2, 1], "w/o pre": [1, 1, 1]})
    out = tmp_path / "compare.json"
    result = CliRunner().invoke(cli, ["compare", str(more), str(base), "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "ViSA-Flow: Avg. Len. +0.67" in result.output and "w/o pre: Avg. Len. +0.00" in result.output
    report = json.loads(out.read_text())
    assert report["ViSA-Flow"]["sequences"] == 3 and report["ViSA-Flow"]["ahead"] == 1
    one = CliRunner().invoke(cli, ["compare", str(more / "eval" / "visa-flow"), str(more / "eval" / "wo-pre")])
    assert one.exit_code == 0 and "Avg. Len. +1.00" in one.output  # two evaluation folders
    unknown = CliRunner().invoke(cli, ["compare", str(more), str(base), "--arm", "no-flow"])
    assert unknown.exit_code == 2 and "both have: 'ViSA-Flow', 'w/o pre'" in unknown.output
    mixed = CliRunner().invoke(cli, ["compare", str(more), str(tmp_path)])
    assert mixed.exit_code == 2 and "is not a run folder" in mixed.output
    eval_and_run = CliRunner().invoke(cli, ["compare", str(more / "eval" / "visa-flow"), str(base)])
    assert eval_and_run.exit_code == 2 and "is not a run folder" in eval_and_run.output


def test_pool_gives_each_arm_over_training_seeds_and_the_difference_paired_within_each(tmp_path):
    seeds = [run_folder(tmp_path / f"ft{t}", arms, {"seed": 7, "finetune": {"seed": t}}) for t, arms in [
        (1, {"ViSA-Flow": [2, 2, 1, 1], "w/o pre": [1, 1, 1, 1]}),
        (2, {"ViSA-Flow": [0, 1, 0, 1], "w/o pre": [1, 0, 1, 0]}),
        (3, {"ViSA-Flow": [2, 1, 2, 1], "w/o pre": [0, 0, 1, 1]})]]
    for root, (loss, on) in zip(seeds, [(0.004, "128 held-out clips"), (0.005, "training windows")]):
        (root / "train" / "finetune-visa-flow").mkdir(parents=True)
        (root / "train" / "finetune-visa-flow" / "run.json").write_text(json.dumps({"eval_on": on, "eval_end": {"arm": loss}}))
    out = tmp_path / "pool.json"
    result = CliRunner().invoke(cli, ["pool", *map(str, seeds), "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "(seed 7, stage 2 seed 2)" in result.output
    assert "| ViSA-Flow | 1.50 | 0.50 | 1.50 | 1.17 | 0.58 |" in result.output
    assert "| ViSA-Flow minus w/o pre | +0.50 | +0.00 | +1.00 | +0.50 |" in result.output
    assert "ViSA-Flow minus w/o pre: ahead in 2 of 3 runs, behind in 0" in result.output
    pooled = json.loads(out.read_text())
    lo, hi = pooled["arms"]["ViSA-Flow"]["ci95"]
    assert lo < 1.17 < hi and pooled["runs"] == 3
    assert pooled["differences"]["ViSA-Flow minus w/o pre"]["runs"] == [0.5, 0.0, 1.0]
    # stage 2's offline score beside it, only where it was scored on held-out clips
    assert "ViSA-Flow: stage 2's held-out arm Smooth L1 per run (offline): 0.0040, -, -" in result.output
    assert pooled["arms"]["ViSA-Flow"]["held_out_arm_loss"] == [0.004, None, None]
    assert "w/o pre: stage 2's held-out" not in result.output
    reversed_ = CliRunner().invoke(cli, ["pool", *map(str, seeds), "--arm", "w/o pre", "--arm", "ViSA-Flow"])
    assert reversed_.exit_code == 0 and "| w/o pre minus ViSA-Flow | -0.50 | +0.00 | -1.00 | -0.50 |" in reversed_.output
    partial = run_folder(tmp_path / "partial", {"ViSA-Flow": [1, 1, 1, 1]})
    missing = CliRunner().invoke(cli, ["pool", str(seeds[0]), str(partial), "--arm", "w/o pre"])
    assert missing.exit_code == 2 and "not in every run folder; all have: 'ViSA-Flow'" in missing.output
