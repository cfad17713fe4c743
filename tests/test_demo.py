"""`visaflow demo --quick` end to end (the issue's "Done when"): a run folder with results.json, results.md, PNGs."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest
from visaflow_cli.experiment.catalogue import EXPERIMENTS, NO_IMAGE

PNG = b"\x89PNG\r\n\x1a\n"


def _visaflow(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("visaflow")
    return subprocess.run([str(exe), *args], check=False, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_demo_quick_writes_a_complete_run_folder(tmp_path):
    out = tmp_path / "demo"
    done = _visaflow("demo", "--quick", "--out", str(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "| Method | 1 | 2 | 3 | 4 | 5 | Avg. Len. |" in done.stdout  # the table is printed at the end

    results = json.loads((out / "results.json").read_text())
    assert list(results["arms"]) == EXPERIMENTS["demo"]
    for arm, metrics in results["arms"].items():
        rates = metrics["success_rates"]
        assert len(rates) == 5 and all(0.0 <= r <= 1.0 for r in rates), arm
        assert all(a >= b for a, b in itertools.pairwise(rates)), arm  # i in a row implies i-1 in a row
        assert metrics["avg_len"] == pytest.approx(sum(rates))  # Avg. Len. = sum_i P(len >= i)
        assert metrics["sequences"] == results["eval"]["sequences"] == 2
        assert metrics["ep_len"] == 12
    assert results["eval"]["tasks"] == ["open_drawer", "turn_on_led"] and results["eval"]["length"] == 2
    amp = results["amplification"]  # Eq. 1/2 visibly changes z: amplified vs raw features of the same frames
    assert amp["clips"] > 0 and amp["relative_to_norm"] > 0 and amp["relative_to_clip_spread"] > 0
    paired = results["paired"]  # ViSA-Flow minus w/o pre over the sequences both ran, as the table's note says
    assert paired["arms"] == ["ViSA-Flow", "w/o pre"] and paired["sequences"] == 2
    lengths = {arm: m["avg_len"] for arm, m in results["arms"].items()}
    assert paired["mean"] == pytest.approx(lengths["ViSA-Flow"] - lengths["w/o pre"])
    assert paired["ci95"][0] <= paired["mean"] <= paired["ci95"][1] and "paired over their 2 common" in done.stdout
    gain = results["image_gain"]  # every arm minus the policy without image features, paired
    assert gain["baseline"] == NO_IMAGE and list(gain["arms"]) == EXPERIMENTS["demo"][:-1]
    for arm, d in gain["arms"].items():
        assert d["mean"] == pytest.approx(lengths[arm] - lengths[NO_IMAGE]) and d["sequences"] == 2
    assert f"Each arm minus {NO_IMAGE}" in done.stdout
    fig5 = results["fig5"]["ViSA-Flow"]
    assert fig5["steps"] > 0 and 0.0 <= fig5["within_2_frames"] <= 1.0

    table = (out / "results.md").read_text()
    assert "| Method | 1 | 2 | 3 | 4 | 5 | Avg. Len. |" in table
    assert all(f"| {arm} |" in table for arm in EXPERIMENTS["demo"])
    for png in ("success_rates.png", "training_curves.png", "fig5_visa-flow.png"):
        assert (out / png).read_bytes()[:8] == PNG, png
    video = out / results["videos"]["ViSA-Flow"][0]["video"]
    assert video.suffix == ".mp4" and video.stat().st_size > 1000
    for name in ("config.toml", "config.json", "versions.json", "run.log"):
        assert (out / name).is_file()
    for model in ("pretrain-full", "finetune-visa-flow", "finetune-wo-pre", "finetune-no-flow-gr-1-style",
                  "finetune-no-image-language-state"):
        assert (out / "train" / model / "model.safetensors").is_file()
        assert (out / "train" / model / "metrics.jsonl").is_file()
        if model.startswith("finetune"):  # predicted vs expert actions, drawn after every stage 2
            assert (out / "train" / model / "action_predictions.png").read_bytes()[:8] == PNG
            predictions = json.loads((out / "train" / model / "action_predictions.json").read_text())
            dims = {"x", "y", "z", "roll", "pitch", "yaw", "gripper"}
            assert predictions["r2"] and all(set(r) == dims for r in predictions["r2"].values())
            assert set(predictions["pooled"]) == dims  # R^2 over all the clips' steps together
    # the two flow arms forecast the entities' motion (config.DEMO's overrides), the no-flow arm does not
    for model, forecasts in (("pretrain-full", True), ("finetune-visa-flow", True), ("finetune-wo-pre", True),
                             ("finetune-no-flow-gr-1-style", False)):
        assert json.loads((out / "train" / model / "config.json").read_text())["flow_forecast"] == 4 * forecasts
        assert ("| flow |" in (out / "train" / model / "summary.md").read_text()) == forecasts, model
    blind = json.loads((out / "train" / "finetune-no-image-language-state" / "config.json").read_text())
    assert blind["z_dropout"] == 1.0 and blind["flow_forecast"] == 4  # the catalogue's override under the run's

    journal = (out / "eval" / "visa-flow" / "sequences.jsonl").read_text().splitlines()  # the eval's resume journal
    assert len(journal) == 1 + results["arms"]["ViSA-Flow"]["sequences"]
    again = _visaflow("demo", "--quick", "--out", str(out))  # resumable: every finished stage is skipped
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((out / "results.json").read_text())["arms"] == results["arms"]
    log = (out / "run.log").read_text()
    assert "stage finetune-visa-flow already finished" in log and "stage eval-wo-pre already finished" in log
    # --arm: a subset of the arms, the others' stages left as they are; nothing is trained or evaluated again
    two = _visaflow("demo", "--quick", "--out", str(out), "--arm", "w/o pre", "--arm", "ViSA-Flow")
    assert two.returncode == 0, two.stderr[-3000:]
    subset = json.loads((out / "results.json").read_text())
    assert list(subset["arms"]) == ["ViSA-Flow", "w/o pre"]  # the demo's order, not the flags'
    assert subset["arms"]["w/o pre"] == results["arms"]["w/o pre"] and subset["paired"] == results["paired"]
    assert "image_gain" not in subset and (out / "eval" / "no-image-language-state" / "sequences.json").is_file()
    assert (out / "run.log").read_text().count("stage finetune-wo-pre: starting") == 1
    before = (out / "results.json").read_bytes()
    other = _visaflow("demo", "--quick", "--out", str(out), "--set", "finetune.steps=31")  # other inputs: refused
    assert other.returncode != 0 and "finetune.steps: 30 -> 31" in other.stderr and "--force" in other.stderr
    assert "Traceback" not in other.stderr and (out / "results.json").read_bytes() == before

    # the trained agent is also evaluated by `visaflow eval`, which takes the flow settings from the model's
    # flow.json (the embedded MAE, 32 points); a flag that agrees is accepted, one that disagrees is refused
    model = out / "train" / "finetune-visa-flow"
    assert json.loads((model / "flow.json").read_text())["spec"]["num_points"] == 32
    wrong = _visaflow("eval", "--policy", "visaflow", "-o", f"run_dir={model}", "-o", "tracker.win_size=15",
                      "--sequences", "1", "--ep-len", "3", "--videos", "0")
    assert wrong.returncode != 0 and "tracker_options.win_size" in wrong.stderr
    typo = _visaflow("eval", "--policy", "visaflow", "-o", f"run_dir={model}", "-o", "temporal_ensembl=0.5")
    assert typo.returncode != 0 and "temporal_ensembl: not an option of --policy visaflow" in typo.stderr
    # ACT's temporal ensemble over the predicted chunks, an option of the agent
    ev = _visaflow("eval", "--policy", "visaflow", "-o", f"run_dir={model}", "-o", "temporal_ensemble=0.5",
                   "--chain-tasks", "open_drawer,turn_on_led",
                   "--length", "2", "--env-arg", "static_size=128", "--env-arg", "gripper_camera=false",
                   "--env-arg", "segmentation=on_demand",
                   "--sequences", "1", "--ep-len", "3", "--videos", "0", "--json", str(tmp_path / "eval.json"))
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert len(json.loads((tmp_path / "eval.json").read_text())["success_rates"]) == 5

    # --data-from: another model setting trained and evaluated on this run's recording, which is not made again
    paired = tmp_path / "paired"
    refused = _visaflow("demo", "--quick", "--data-from", str(out), "--seed", "1", "--out", str(paired))
    assert refused.returncode != 0 and "seed: 0 -> 1" in refused.stderr and "Traceback" not in refused.stderr
    assert not paired.exists()  # refused before the run folder is made
    done = _visaflow("demo", "--quick", "--data-from", str(out), "--out", str(paired),
                     "--set", "policy.overrides.act_reads_obs=true", "--set", "eval.sequences=1")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert not (paired / "data").exists() and f"recorded by {out}" in (paired / "results.md").read_text()
    config = json.loads((paired / "config.json").read_text())
    assert config["data"]["source"] == str(out / "data" / "hand")
    assert config["data"]["robot"] == [str(out / "data" / "robot-D-0")]
    for stage in ("demo-videos", "demo-robot"):
        assert json.loads((paired / "stages" / f"{stage}.json").read_text())["result"]["from"] == str(out)
    trained = json.loads((paired / "train" / "finetune-visa-flow" / "config.json").read_text())
    assert trained["act_reads_obs"] is True
    assert json.loads((paired / "results.json").read_text())["arms"]["ViSA-Flow"]["sequences"] == 1


def test_demo_checks_the_warm_start_settings_before_recording_anything(tmp_path):
    out = tmp_path / "demo"
    done = _visaflow("demo", "--quick", "--out", str(out), "--set", 'finetune.init_only=["blocks", "flow_haed"]')
    assert done.returncode == 1
    assert "no module 'flow_haed' in the policy of any warm-started arm" in done.stderr + done.stdout
    assert not (out / "data").exists()  # nothing recorded
    done = _visaflow("demo", "--quick", "--out", str(out), "--set", "finetune.init_blend=1.5")
    assert done.returncode == 1
    assert "finetune.init_blend must lie in [0, 1]" in done.stderr + done.stdout
    assert not (out / "data").exists()
    done = _visaflow("demo", "--quick", "--out", str(out), "--arm", "w/o Seg")  # the ablation's arm, not the demo's
    assert done.returncode == 2 and "'w/o Seg' is not an arm of the demo; its arms: 'ViSA-Flow'" in done.stderr
    assert not (out / "data").exists()
