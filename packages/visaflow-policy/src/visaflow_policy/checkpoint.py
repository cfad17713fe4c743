"""Checkpoints of a training run: written atomically, found through `last`, restored for exact resume.

A run folder (`run_training`'s `out_dir`):

    OUT/
    ├── train_config.json          stage, stores, init, resolved model + train configs, versions
    ├── metrics.jsonl              one JSON line every `log_every` steps
    ├── run.json                   the run info `run_training` returns
    ├── summary.md                 loss terms at the start and the end beside their trivial baselines
    ├── config.json                final model (save_pretrained), written when the run completes
    ├── model.safetensors
    ├── README.md                  the model card (config, train config, end-of-run evaluation)
    └── checkpoints/
        ├── 0000500/               one folder per saved step (7 digits), the newest `keep` of them
        │   ├── config.json
        │   ├── model.safetensors
        │   ├── README.md          its model card (model config)
        │   └── trainer_state.pt   optimizer, scheduler, rng (one entry per rank), position, world_size, train
        ├── 0001000/
        └── last -> 0001000        relative symlink, replaced atomically

A checkpoint is written to `checkpoints/.tmp-STEP/` and renamed, so a killed run leaves either the old or
the new checkpoint, never half of one. Only rank 0 writes; every rank's RNG state is gathered first.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file

from visaflow_policy.distributed import Dist, barrier, gather
from visaflow_policy.hub import WEIGHTS_NAME, HubModel

STATE_NAME = "trainer_state.pt"


class CheckpointMismatchError(ValueError):
    """The run folder's checkpoint belongs to another model configuration."""


def rng_state() -> dict[str, Any]:
    """This process's torch, numpy, python (and cuda) RNG states."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what `rng_state` returned (cuda only where saved and available)."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_dir(out_dir: Path, step: int) -> Path:
    """OUT/checkpoints/STEP (7 digits)."""
    return out_dir / "checkpoints" / f"{step:07d}"


def save_checkpoint(out_dir: Path, step: int, model: HubModel, optimizer, scheduler, position: dict,
                    train: dict[str, Any], d: Dist, keep: int) -> Path:
    """Write checkpoints/STEP, point `last` at it and keep the newest `keep` (all when keep <= 0).

    position: {"step", "epoch", "batch_in_epoch"}; train: the TrainConfig as a dict. Every rank calls it.
    """
    rngs = gather(rng_state(), d)
    final = checkpoint_dir(out_dir, step)
    if d.main:
        tmp = final.with_name(f".tmp-{final.name}")
        shutil.rmtree(tmp, ignore_errors=True)
        model.save_pretrained(tmp)
        torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "rng": rngs,
                    "position": position, "world_size": d.world, "train": train}, tmp / STATE_NAME)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        link = final.parent / "last"
        tmp_link = final.parent / ".last.tmp"
        tmp_link.unlink(missing_ok=True)
        tmp_link.symlink_to(final.name)
        os.replace(tmp_link, link)
        steps = sorted(p for p in final.parent.iterdir() if p.is_dir() and not p.is_symlink() and p.name.isdigit())
        for old in steps[:-keep] if keep > 0 else []:
            shutil.rmtree(old)
    barrier(d)
    return final


def latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """`OUT/checkpoints/last` resolved, or None when the run has no checkpoint yet."""
    link = Path(out_dir) / "checkpoints" / "last"
    return link.resolve() if link.exists() else None


def load_checkpoint(path: Path, model: HubModel, optimizer, scheduler, d: Dist) -> int:
    """Restore weights, optimizer, scheduler and this rank's RNG from checkpoint folder `path`; returns its step.

    model: a `VisaFlowModel` or any `HubModel` (the `diffusion` baseline's loop checkpoints the same way).

    Raises CheckpointMismatchError when it was trained with another model config than `model.config`, and
    ValueError when another number of processes wrote it (exact resume replays each rank's RNG stream).
    """
    saved = type(model.config).load(path)
    cfg = model.config
    if saved != cfg:
        diff = [f"{k}: {v!r} -> {cfg.to_dict()[k]!r}" for k, v in saved.to_dict().items() if cfg.to_dict().get(k) != v]
        raise CheckpointMismatchError(f"{path} was trained with another model config ({'; '.join(diff[:6])}); "
                                      "use a new --out folder or resume=False")
    state = torch.load(path / STATE_NAME, map_location="cpu", weights_only=False)
    if state["world_size"] != d.world:
        raise ValueError(f"{path} was written by {state['world_size']} processes, this run has {d.world}; "
                         f"exact resume needs the same number of processes")
    model.load_state_dict(load_file(str(path / WEIGHTS_NAME), device=str(d.device)))
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"][d.rank])
    return int(state["position"]["step"])


def checkpoint_position(path: Path) -> dict[str, Any]:
    """The `position` a checkpoint folder was saved with ({"step", "epoch", "batch_in_epoch"} and what the loop added)."""
    return torch.load(path / STATE_NAME, map_location="cpu", weights_only=False)["position"]
