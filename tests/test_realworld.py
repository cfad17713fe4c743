"""`visaflow realworld --quick` end to end: the three settings x three arms, 12 trials each, in the issue's format."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

PNG = b"\x89PNG\r\n\x1a\n"
SETTINGS = ["move_container", "pick_eggplant", "move_container->pick_eggplant"]
ARMS = ["ViSA-Flow", "GR-MG", "Diffusion Policy"]


@pytest.mark.slow
def test_realworld_quick_writes_results_chart_and_one_video_per_arm_and_setting(tmp_path):
    out = tmp_path / "realworld"
    exe = Path(sys.executable).with_name("visaflow")
    done = subprocess.run([str(exe), "realworld", "--quick", "--out", str(out)], check=False, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "| setting | arm | successes |" in done.stdout

    results = json.loads((out / "results.json").read_text())
    assert list(results["settings"]) == SETTINGS
    for setting, arms in results["settings"].items():
        assert list(arms) == ARMS
        for arm, row in arms.items():
            assert row["trials"] == 12 and 0 <= row["successes"] <= 12, (setting, arm)
            names = setting.split("->")
            assert list(row["subtasks"]) == names and all(0 <= s["successes"] <= 12 for s in row["subtasks"].values())
            assert Path(results["videos"][setting][arm]).stat().st_size > 0
    assert "product" in results["settings"]["move_container->pick_eggplant"]["GR-MG"]
    assert (out / "real_world.png").read_bytes()[:8] == PNG
    assert "| move_container->pick_eggplant | Diffusion Policy |" in (out / "results.md").read_text()
    # one policy per setting, each trained on that setting's demos only
    for slug in ("move_container", "pick_eggplant", "move_container-then-pick_eggplant"):
        model = out / "settings" / slug / "train"
        assert {p.name for p in model.iterdir()} >= {"finetune-visa-flow", "finetune-gr-mg", "finetune-diffusion-policy"}
    assert (out / "settings" / "pick_eggplant" / "train" / "finetune-gr-mg" / "goals.safetensors").is_file()
    # realworld.overrides: ViSA-Flow's own model fields reach its stage 1 and stage 2, and no other arm
    def model_config(folder: Path) -> dict:
        return json.loads((folder / "config.json").read_text())

    visa = model_config(out / "settings" / "pick_eggplant" / "train" / "finetune-visa-flow")
    assert (visa["flow_tokens"], visa["flow_axis"], visa["z_dropout"], visa["temporal_ensemble"]) == (True, True, 0.5, 0.01)
    assert len(visa["flow_mean"]) == len(visa["flow_std"]) == visa["flow_slots"] * 8  # 6 features + the axis
    assert model_config(out / "train" / "pretrain-full")["flow_axis"] is True
    grmg = model_config(out / "settings" / "pick_eggplant" / "train" / "finetune-gr-mg")
    assert (grmg["flow_tokens"], grmg["flow_axis"], grmg["z_dropout"], grmg["temporal_ensemble"]) == (False, False, 0.0, None)

    # a trained baseline is evaluated by `visaflow eval` too, its flow settings from the model's flow.json
    model = out / "settings" / "pick_eggplant" / "train" / "finetune-diffusion-policy"
    evaluated = subprocess.run([str(exe), "eval", "--env", "franka", "--policy", "diffusion", "-o", f"run_dir={model}",
                                "--tasks", "pick_eggplant", "--ep-len", "2", "--out", str(tmp_path / "eval")],
                               check=False, capture_output=True, text=True, timeout=300)
    assert evaluated.returncode == 0, evaluated.stdout[-3000:] + evaluated.stderr[-3000:]
    assert "| pick_eggplant | diffusion | " in evaluated.stdout
    assert (tmp_path / "eval" / "videos" / "pick_eggplant.mp4").is_file()
