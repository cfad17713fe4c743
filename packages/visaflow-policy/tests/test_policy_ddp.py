"""A 2-process torchrun DDP run (gloo on CPU) through the trainer's command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import torch


def test_torchrun_two_processes_on_cpu(tmp_path, human_store, tiny_minilm_dir):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
           "-m", "visaflow_policy.trainer", "pretrain", "--store", str(human_store), "--out", str(out),
           "--max-steps", "6", "--batch-size", "8", "--checkpoint-every", "3", "--eval-windows", "16",
           "--language-weights", str(tiny_minilm_dir)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((out / "run.json").read_text())
    assert info["world_size"] == 2 and info["steps"] == 6
    assert info["steps_per_epoch"] == 12  # 192 windows / (8 per process x 2 processes)
    state = torch.load(out / "checkpoints" / "last" / "trainer_state.pt", weights_only=False)
    assert state["world_size"] == 2 and len(state["rng"]) == 2 and state["position"]["step"] == 6
    assert not torch.equal(state["rng"][0]["torch"], state["rng"][1]["torch"])  # per-rank noise streams
    assert (out / "model.safetensors").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["0000003", "0000006", "last"]
