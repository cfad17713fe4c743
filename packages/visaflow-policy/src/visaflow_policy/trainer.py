"""The trainer behind `pretrain` (stage 1, Eq. 3) and `finetune` (stage 2, Eq. 4).

AdamW, linear warmup + cosine decay, gradient clipping, optional bf16 autocast, seeding, a tqdm bar with
the loss, metrics as JSON lines, checkpoints with exact resume (`checkpoint.py`, which draws the run
folder), a NaN/inf guard, and torch.distributed DDP under torchrun (`distributed.py`). `train_step` is one
optimisation step; `run_training` the loop around it. The command line has one option per TrainConfig field:

    torchrun --nproc_per_node 2 -m visaflow_policy.trainer pretrain --store STORE --out RUN --preset tiny

Data order is a function of (seed, epoch) only, so a run stopped after any step and resumed replays the
same batches with the same RNG streams and ends with the same weights as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import sys
import time
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visaflow_policy.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from visaflow_policy.configuration import VisaFlowConfig
from visaflow_policy.datasets import (
    WindowDataset,
    clip_task,
    clips_past,
    collect_clips,
    open_stores,
    split_holdout,
    z_shape,
)
from visaflow_policy.distributed import Dist, all_mean, barrier, setup_distributed
from visaflow_policy.hub import WEIGHTS_NAME
from visaflow_policy.language import create_language_encoder
from visaflow_policy.loggers import make_logger
from visaflow_policy.losses import LossWeights, finetune_loss, pretrain_loss
from visaflow_policy.modeling import VisaFlowModel


class NonFiniteLossError(FloatingPointError):
    """The training loss became NaN or inf."""


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping; defaults follow GR-MG (see `for_stage`).

    The schedule is sized in epochs (`max_steps` caps it); warm-up is `warmup_fraction` of all steps.
    `holdout`: fraction of each task's clips (tasks with >= `holdout_min_clips` clips) held out of training
    and scored at the start and the end; with none held out the training clips are scored (run.json says which).
    """

    epochs: float = 50.0
    max_steps: int | None = None
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_fraction: float = 0.03
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0
    bf16: bool = False
    seed: int = 0
    device: str = "auto"
    num_workers: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    eval_windows: int = 256
    holdout: float = 0.1
    holdout_min_clips: int = 10
    resume: bool = True
    stop_after: int | None = None
    progress_bar: bool | None = None
    logger: str | None = None  # "tensorboard": OUT/tensorboard beside metrics.jsonl (loggers.py)
    loss: LossWeights = field(default_factory=LossWeights)

    @classmethod
    def for_stage(cls, stage: str, **overrides: Any) -> TrainConfig:
        """GR-MG defaults: stage 1 (video, forward prediction only) lr 3.6e-4; stage 2 lr 1e-3."""
        base = {"pretrain": {"lr": 3.6e-4}, "finetune": {"lr": 1e-3}}
        if stage not in base:
            raise ValueError(f"stage must be 'pretrain' or 'finetune', got {stage!r}")
        return cls(**{**base[stage], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ----- schedule and data order --------------------------------------------------------------------------
def _lr_lambda(warmup: int, total: int, min_ratio: float):
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    return factor


def _epoch_batches(n: int, batch: int, world: int, rank: int, seed: int, epoch: int) -> list[list[int]]:
    """This rank's batches of one epoch: a (seed, epoch)-seeded permutation, wrapped to fill the last step."""
    g = torch.Generator().manual_seed(seed * 100003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    per_step = batch * world
    steps = max(1, math.ceil(n / per_step))
    perm = (perm * math.ceil(steps * per_step / n))[: steps * per_step]
    return [perm[s * per_step:(s + 1) * per_step][rank::world] for s in range(steps)]


def schedule_steps(train: TrainConfig, windows: int, world: int = 1, rank: int = 0) -> tuple[int, int, int]:
    """(steps per epoch, total steps, warm-up steps) of `train` over `windows` training windows: the schedule is
    sized in epochs, `max_steps` caps it, warm-up is `warmup_fraction` of all steps (at least 1)."""
    steps_per_epoch = len(_epoch_batches(windows, train.batch_size, world, rank, train.seed, 0))
    total = max(1, math.ceil(train.epochs * steps_per_epoch))
    total = min(total, train.max_steps) if train.max_steps else total
    return steps_per_epoch, total, min(total, max(1, round(train.warmup_fraction * total)))


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _forward(model, batch: dict[str, torch.Tensor], stage: str, weights: LossWeights,
             posterior: bool = True) -> dict[str, torch.Tensor]:
    """Loss terms of one batch; posterior=False decodes actions from the CVAE prior (what the agent executes)."""
    if stage == "pretrain":
        out = model(batch["z"], batch["lang"], valid=batch["valid"], with_actions=False, flow=batch.get("flow"),
                    goal=batch.get("goal"))
        return pretrain_loss(out, batch, weights)
    out = model(batch["z"], batch["lang"], state=batch["state"], valid=batch["valid"],
                actions=batch["actions"] if posterior else None, action_mask=batch["action_mask"],
                z_gripper=batch.get("z_gripper"), flow=batch.get("flow"), goal=batch.get("goal"))
    return finetune_loss(out, batch, weights)


def task_mean_actions(dataset: WindowDataset) -> dict[str, torch.Tensor]:
    """{task: mean EE-frame action (7,)} over every frame of the dataset's clips (the task-mean baseline)."""
    sums: dict[str, torch.Tensor] = {}
    counts: dict[str, int] = {}
    for c, (_, _, info) in enumerate(dataset.clips):
        actions = dataset.clip_actions(c).double()
        task = clip_task(info)
        sums[task] = sums.get(task, torch.zeros(actions.shape[-1], dtype=torch.float64)) + actions.sum(0)
        counts[task] = counts.get(task, 0) + len(actions)
    return {t: (sums[t] / counts[t]).float() for t in sums}


def state_statistics(dataset: WindowDataset, min_std: float = 1e-2) -> dict[str, list[float]]:
    """{"state_mean", "state_std"}: per-dimension statistics of the state's first state_dim - 1 values over every
    frame of the dataset's clips (std floored at `min_std`, so a constant dimension is centred, not blown up)."""
    states = np.concatenate([dataset.clip_states(c)[:, :-1] for c in range(len(dataset.clips))])
    return {"state_mean": states.mean(0).tolist(), "state_std": np.maximum(states.std(0), min_std).tolist()}


def flow_statistics(dataset: WindowDataset, min_std: float = 1e-2) -> dict[str, list[float]]:
    """{"flow_mean", "flow_std"}: per-feature statistics of the flow token's flow_slots x flow_features values over
    every frame of the dataset's clips (std floored at `min_std`: an absent slot's zeros are centred, not blown up)."""
    flows = np.concatenate([dataset.clip_flow(c).reshape(-1, dataset.config.flow_slots * dataset.config.flow_features)
                            for c in range(len(dataset.clips))])
    return {"flow_mean": flows.mean(0).tolist(), "flow_std": np.maximum(flows.std(0), min_std).tolist()}


def z_statistics(dataset: WindowDataset, min_std: float = 1e-3) -> dict[str, list[list[float]]]:
    """{"z_mean", "z_std"}: per-feature statistics of z over every frame of the dataset's clips, one row for the CLS
    token and one for the patch tokens (config.z_rows; std floored at `min_std`)."""
    cfg = dataset.config
    sums = np.zeros((cfg.z_rows, cfg.z_dim))
    squares = np.zeros((cfg.z_rows, cfg.z_dim))
    counts = np.zeros((cfg.z_rows, 1))
    for store, cid, _ in dataset.clips:
        z = np.asarray(store.load(cid, keys=["z"])["z"], np.float64)  # (T, z_tokens, z_dim)
        parts = [z[:, 0], z[:, 1:]] if cfg.z_has_cls else [z]
        for row, part in enumerate(parts):
            flat = part.reshape(-1, cfg.z_dim)
            sums[row] += flat.sum(0)
            squares[row] += (flat ** 2).sum(0)
            counts[row] += len(flat)
    mean = sums / counts
    std = np.sqrt(np.maximum(squares / counts - mean ** 2, 0.0))
    return {"z_mean": mean.tolist(), "z_std": np.maximum(std, min_std).tolist()}


def _baselines(batch: dict[str, torch.Tensor], stage: str, action_means: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """Trivial predictors scored like the model: copy-current z for [OBS]; no motion for the flow forecast;
    task-mean action (B, 7) for [ACT]."""
    import torch.nn.functional as F

    from visaflow_policy.losses import _masked_mean, masked_mse

    current = batch["obs_current"][:, :, None].expand_as(batch["obs_target"])
    out = {"obs_copy_current_z": masked_mse(current, batch["obs_target"], batch["obs_mask"])}
    if "flow_target" in batch:
        out["flow_still"] = _masked_mean(batch["flow_target"].float() ** 2, batch["flow_mask"])
    if stage == "finetune" and action_means is not None:
        target, mask = batch["actions"], batch["action_mask"]
        mean = action_means[:, None, None].expand_as(target)
        out["arm_task_mean"] = _masked_mean(F.smooth_l1_loss(mean[..., :-1], target[..., :-1], reduction="none"), mask)
        p = mean[..., -1].clamp(1e-4, 1 - 1e-4)
        out["gripper_task_mean"] = _masked_mean(F.binary_cross_entropy(p, target[..., -1], reduction="none"), mask)
    return out


@torch.no_grad()
def evaluate(model: VisaFlowModel, dataset: WindowDataset, stage: str, weights: LossWeights,
             device: torch.device, max_windows: int = 256, batch_size: int = 32,
             action_means: dict[str, torch.Tensor] | None = None) -> dict[str, float]:
    """Mean loss terms over a fixed, evenly spaced subset of windows, beside the trivial baselines.

    Eval mode (no dropout) and actions decoded from the CVAE prior (latent 0), as the agent runs: the
    posterior would see the target actions. `baseline_*` terms: copy-current z for [OBS] and, with
    `action_means` ({task: (7,)}, from the training clips), the task-mean action for arm and gripper.
    """
    was_training = model.training
    model.eval()
    idx = np.unique(np.linspace(0, len(dataset) - 1, min(max_windows, len(dataset))).astype(int)).tolist()
    sums: dict[str, float] = {}
    fallback = torch.stack(list(action_means.values())).mean(0) if action_means else None  # a task not trained on
    for i in range(0, len(idx), batch_size):
        chunk = idx[i:i + batch_size]
        batch = _to(torch.utils.data.default_collate([dataset[j] for j in chunk]), device)
        terms = _forward(model, batch, stage, weights, posterior=False)
        means = None
        if action_means:
            tasks = [clip_task(dataset.clips[dataset.index[j][0]][2]) for j in chunk]
            means = torch.stack([action_means.get(t, fallback) for t in tasks]).to(device)
        terms.update({f"baseline_{k}": v for k, v in _baselines(batch, stage, means).items()})
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(chunk)
    model.train(was_training)
    return {k: v / len(idx) for k, v in sums.items()}


# ----- one optimisation step ---------------------------------------------------------------------------
def train_step(net: torch.nn.Module, batch: dict[str, torch.Tensor], stage: str, train: TrainConfig,
               optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
               d: Dist) -> tuple[dict[str, float], float]:
    """One optimisation step on `batch` (already on `d.device`): forward and loss (bf16 autocast with
    `train.bf16`), the loss terms averaged over ranks, the NaN/inf guard, backward, gradient clipping at
    `train.grad_clip` (0: off), the optimizer step and the scheduler step.

    net: the VisaFlowModel or its DDP wrapper. Returns ({term: value averaged over ranks}, gradient norm
    before clipping, nan with clipping off). A non-finite loss raises NonFiniteLossError naming the terms
    before any gradient or weight changes (on every rank alike, the terms being averaged).
    """
    with torch.autocast(device_type=d.device.type, dtype=torch.bfloat16, enabled=train.bf16):
        losses = _forward(net, batch, stage, train.loss)
    values = all_mean({k: float(v.detach()) for k, v in losses.items()}, d)
    if not math.isfinite(values["loss"]):
        raise NonFiniteLossError(", ".join(f"{k}={v:.4g}" for k, v in values.items()))
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    grad_norm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), train.grad_clip)) \
        if train.grad_clip > 0 else float("nan")
    optimizer.step()
    scheduler.step()
    return values, grad_norm


# ----- the training run ---------------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for name in ("torch", "transformers", "visaflow-core", "visaflow-policy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def _untrained_modules(model: VisaFlowModel) -> list[str]:
    """Top-level modules none of whose parameters received a gradient in the last step."""
    used: dict[str, bool] = {}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        used[top] = used.get(top, False) or p.grad is not None
    return sorted(k for k, u in used.items() if not u)


def _summary(info: dict[str, Any]) -> str:
    """Markdown table of every loss term at the start and the end of the run, beside its trivial baseline."""
    start, end = info.get("eval_start") or {}, info["eval_end"]
    baseline = {"obs": "baseline_obs_copy_current_z", "flow": "baseline_flow_still", "arm": "baseline_arm_task_mean",
                "gripper": "baseline_gripper_task_mean"}
    rows = []
    for k, v in end.items():
        if k.startswith("baseline_"):
            continue
        ref = f"{end[baseline[k]]:.4g} ({baseline[k][9:]})" if baseline.get(k) in end else ""
        rows.append(f"| {k} | {start.get(k, float('nan')):.4g} | {v:.4g} | {ref} |")
    return (f"# visaflow {info['stage']}: {info['steps']} steps ({info.get('epochs', 0):.1f} epochs), "
            f"{info['windows']} windows of {info['clips']} clips\n\n"
            f"Scored on {info.get('eval_on', 'the training clips')}; actions from the CVAE prior (latent 0).\n\n"
            "| loss term | start | end | trivial baseline |\n|---|---|---|---|\n" + "\n".join(rows) + "\n")


def _resolve_config(config: VisaFlowConfig | str | None, init_config: VisaFlowConfig | None) -> VisaFlowConfig:
    if config is None:
        return init_config if init_config is not None else VisaFlowConfig.preset("tiny")
    return VisaFlowConfig.preset(config) if isinstance(config, str) else config


def run_training(
    stage: str,
    store_dirs: str | os.PathLike | Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: VisaFlowConfig | str | None = None,
    train: TrainConfig | None = None,
    init: str | os.PathLike | None = None,
    language: Any = None,
    per_task: int | None = None,
    domain: str | None = None,
    window_stride: int = 1,
    holdout_past: int | None = None,
    init_blend: float = 1.0,
    init_only: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Train g_psi for `stage` on the feature stores; writes the run folder and returns the run info.

    config: a VisaFlowConfig or preset name; None = the `init` checkpoint's architecture (else tiny).
    With `init`, every tensor whose name and shape match is loaded and the rest reported; `init_blend` < 1 starts
    each loaded tensor at init_blend * stage 1 + (1 - init_blend) * the fresh initialisation of `train.seed` (a
    shrink-and-perturb start, Ash & Adams 2020; 0 = from scratch with the same seed, 1 = the paper's warm start).
    `init_only`: the modules whose tensors `init` gives (e.g. the image pathway: z_norm, cls_proj, resampler,
    latent_proj); the others keep the fresh initialisation of `train.seed` (None: every module).
    language: a LanguageEncoder object (default: built from config.language).
    per_task: train on the first K clips of each task. holdout_past (>= per_task): train on all of those and score
    the clips past each task's first `holdout_past` instead of holding out `train.holdout` of the K (learning curves
    at few demos, all scored on one held-out set).
    """
    if holdout_past is not None and (per_task is None or holdout_past < per_task):
        raise ValueError(f"holdout_past={holdout_past} needs per_task <= {holdout_past} (got per_task={per_task}): "
                         f"otherwise the held-out clips would be trained on")
    train = train or TrainConfig.for_stage(stage)
    out_dir = Path(out_dir)
    init_dir = Path(init) if init is not None else None
    if init_dir is not None and not (init_dir / WEIGHTS_NAME).is_file():
        raise FileNotFoundError(f"init={init_dir} holds no {WEIGHTS_NAME}; pass a stage-1 run folder or checkpoint")
    d = setup_distributed(train.device)
    started = time.time()
    random.seed(train.seed)
    np.random.seed(train.seed)
    torch.manual_seed(train.seed)

    stores = open_stores(store_dirs)
    n_tokens, z_dim = z_shape(stores)
    init_cfg = VisaFlowConfig.load(init_dir) if init_dir is not None else None
    cfg = _resolve_config(config, init_cfg)
    if language is None:
        language = create_language_encoder(cfg.language, **cfg.language_options)
    else:
        cfg = cfg.replace(language=getattr(language, "name", cfg.language))
    lang_dim = int(np.asarray(language.encode(["probe"])).shape[-1])
    if init_cfg is not None and (init_cfg.z_tokens, init_cfg.z_dim, init_cfg.lang_dim) != (n_tokens, z_dim, lang_dim):
        raise ValueError(
            f"the stage-1 checkpoint {init_dir} expects z ({init_cfg.z_tokens}, {init_cfg.z_dim}) and language "
            f"{init_cfg.lang_dim}-d, "
            f"the stores give z ({n_tokens}, {z_dim}) and the language encoder {lang_dim}-d; extract both stages' "
            f"features with the same encoder and use the same language encoder"
        )
    cfg = cfg.replace(z_tokens=n_tokens, z_dim=z_dim, lang_dim=lang_dim)

    clips = collect_clips(stores, stage, per_task=per_task, domain=domain, gripper=cfg.gripper_stream)
    if holdout_past is None:
        train_clips, held_out = split_holdout(clips, train.holdout, train.holdout_min_clips)
        no_holdout = f"no task has {train.holdout_min_clips} clips to hold some out"
    else:
        every = collect_clips(stores, stage, domain=domain, gripper=cfg.gripper_stream)
        train_clips, held_out = clips, clips_past(every, holdout_past)
        no_holdout = f"no task has more than {holdout_past} clips"
    dataset = WindowDataset(train_clips, cfg, language, stage, window_stride=window_stride, sample_language=True)
    eval_set = WindowDataset(held_out or train_clips, cfg, language, stage)
    if stage == "finetune" and cfg.state_mean is None:
        cfg = cfg.replace(**state_statistics(dataset))
    if cfg.flow_tokens and cfg.flow_normalise:  # every stage its own clips' (stage 1's hands are not the gripper)
        cfg = cfg.replace(**flow_statistics(dataset))
    if cfg.z_standardise:  # every stage its own clips' too: hand video and robot frames at one scale
        cfg = cfg.replace(**z_statistics(dataset))
    model = VisaFlowModel(cfg)
    init_report = None
    if init_dir is not None:
        from safetensors.torch import load_file

        report = model.load_matching(load_file(str(init_dir / WEIGHTS_NAME)), blend=init_blend, only=init_only)
        init_run = init_dir / "run.json"
        untrained = json.loads(init_run.read_text()).get("untrained_modules") if init_run.is_file() else None
        init_report = {"from": str(init_dir), "loaded": len(report["loaded"]), "new": report["new"],
                       "mismatched": report["mismatched"], "unused": report["unused"],
                       "not_trained_by_init": untrained, "blend": init_blend,
                       "only": None if init_only is None else list(init_only)}
    model.to(d.device)
    torch.manual_seed(train.seed + 7919 * (d.rank + 1))  # per-rank dropout / CVAE noise streams

    action_means = task_mean_actions(dataset) if stage == "finetune" else None
    steps_per_epoch, total, warmup = schedule_steps(train, len(dataset), d.world, d.rank)

    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "emb" not in n]
    no_decay = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "emb" not in n)]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": train.weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}], lr=train.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(warmup, total, train.min_lr_ratio))

    start_step, resumed_from = 0, None
    last = latest_checkpoint(out_dir) if train.resume else None
    if last is not None:
        start_step, resumed_from = load_checkpoint(last, model, optimizer, scheduler, d), str(last)

    eval_start = evaluate(model, eval_set, stage, train.loss, d.device, train.eval_windows, action_means=action_means) \
        if d.main and resumed_from is None else None
    barrier(d)

    net = model
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[d.device.index] if d.device.type == "cuda" else None,
                                      find_unused_parameters=stage == "pretrain")
    if d.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "train_config.json").write_text(json.dumps(
            {"stage": stage, "stores": [str(s.root) for s in stores], "init": str(init_dir) if init_dir else None,
             "per_task": per_task, "holdout_past": holdout_past, "domain": domain, "window_stride": window_stride,
             "world_size": d.world,
             "model": cfg.to_dict(), "train": train.to_dict(), "versions": _versions()}, indent=2))

    from tqdm.auto import tqdm

    disable = True if not d.main else (None if train.progress_bar is None else not train.progress_bar)
    bar = tqdm(total=total, initial=start_step, desc=f"visaflow {stage}", unit="step", disable=disable,
               dynamic_ncols=True)
    metrics_path = out_dir / "metrics.jsonl"
    logger = make_logger(train.logger, out_dir, stage) if d.main else None
    window: dict[str, float] = {}
    model.train()
    step, stopped_at = start_step, None
    while step < total:
        epoch, offset = divmod(step, steps_per_epoch)
        batches = _epoch_batches(len(dataset), train.batch_size, d.world, d.rank, train.seed, epoch)[offset:]
        batches = batches[: total - step]
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=batches, num_workers=train.num_workers,
                                             generator=torch.Generator().manual_seed(train.seed + epoch))
        for batch in loader:
            try:
                values, grad_norm = train_step(net, _to(batch, d.device), stage, train, optimizer, scheduler, d)
            except NonFiniteLossError as err:
                raise NonFiniteLossError(
                    f"{stage}: non-finite loss at step {step + 1} ({err}); last good checkpoint: "
                    f"{latest_checkpoint(out_dir) or 'none'}. Lower lr, keep grad_clip on or check the features."
                ) from err
            step += 1
            for k, v in values.items():
                window[k] = window.get(k, 0.0) + v
            window["_n"] = window.get("_n", 0.0) + 1
            bar.update(1)
            bar.set_postfix(loss=f"{values['loss']:.4f}")
            if d.main and (step % train.log_every == 0 or step == total):
                n = window.pop("_n")
                record = {"step": step, "epoch": step / steps_per_epoch, "lr": scheduler.get_last_lr()[0],
                          "grad_norm": grad_norm, **{k: v / n for k, v in window.items()},
                          "time_s": round(time.time() - started, 3)}
                with open(metrics_path, "a") as f:
                    f.write(json.dumps(record) + "\n")
                if logger is not None:
                    logger.log(record, step)
                window = {}
            position = {"step": step, "epoch": epoch, "batch_in_epoch": step - epoch * steps_per_epoch}
            stop = train.stop_after is not None and step >= train.stop_after and step < total
            if step % train.checkpoint_every == 0 or step == total or stop:
                save_checkpoint(out_dir, step, model, optimizer, scheduler, position, train.to_dict(), d,
                                train.keep_checkpoints)
            if stop:
                stopped_at = step
                break
        if stopped_at is not None:
            break
    bar.close()

    info: dict[str, Any] = {
        "stage": stage, "out_dir": str(out_dir), "steps": step, "total_steps": total,
        "steps_per_epoch": steps_per_epoch, "epochs": step / steps_per_epoch, "windows": len(dataset),
        "clips": len(dataset.clips), "eval_on": f"{len(held_out)} held-out clips" if held_out else
        f"the {len(train_clips)} training clips ({no_holdout})",
        "held_out_clips": [cid for _, cid, _ in held_out],
        "tasks": len(dataset.tasks), "world_size": d.world, "parameters": model.num_parameters(),
        "init": init_report, "resumed_from": resumed_from, "stopped_at": stopped_at,
        "checkpoint": str(latest_checkpoint(out_dir)) if d.main else None,
        "untrained_modules": _untrained_modules(model) if step > start_step else None,
    }
    if stopped_at is None:
        if d.main:
            info["eval_start"] = eval_start
            info["eval_end"] = evaluate(model, eval_set, stage, train.loss, d.device, train.eval_windows,
                                        action_means=action_means)
            if logger is not None:
                logger.log(info["eval_end"], step, "eval_end")
            model.save_pretrained(out_dir, model_card_kwargs={"train_config": {"stage": stage, **train.to_dict()},
                                                              "results": info["eval_end"]})
        info["wall_s"] = round(time.time() - started, 3)
        if d.main:
            previous = json.loads((out_dir / "run.json").read_text()) if (out_dir / "run.json").exists() else {}
            if info["eval_start"] is None:  # resumed: keep the start evaluation of the first launch
                info["eval_start"] = previous.get("eval_start")
            (out_dir / "run.json").write_text(json.dumps(info, indent=2))
            (out_dir / "summary.md").write_text(_summary(info))
    elif d.main:
        (out_dir / "run.json").write_text(json.dumps({**info, "eval_start": eval_start}, indent=2))
    if logger is not None:
        logger.close()
    barrier(d)
    return info


def pretrain(store_dirs, out_dir, config: VisaFlowConfig | str | None = "tiny", train: TrainConfig | None = None,
             **options: Any) -> dict[str, Any]:
    """Stage 1 (Eq. 3): [OBS] prediction only on source-video features, conditioned on the label's embedding."""
    return run_training("pretrain", store_dirs, out_dir, config=config,
                        train=train or TrainConfig.for_stage("pretrain"), **options)


def finetune(store_dirs, out_dir, init: str | os.PathLike | None = None, config: VisaFlowConfig | str | None = None,
             train: TrainConfig | None = None, **options: Any) -> dict[str, Any]:
    """Stage 2 (Eq. 4) on robot features; `init` = a stage-1 run folder (None: from scratch).

    config None: the stage-1 architecture (tiny from scratch); a different config loads what matches.
    """
    return run_training("finetune", store_dirs, out_dir, config=config, init=init,
                        train=train or TrainConfig.for_stage("finetune"), **options)


# ----- command line (torchrun) -------------------------------------------------------------------------
def _config_fields(cls: type = TrainConfig, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], type]]:
    """(path, type) of every setting of `cls`; a dataclass-valued field gives its own fields (("loss", "arm"), ...)."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = next((a for a in typing.get_args(hints[f.name]) if a is not type(None)), hints[f.name])
        path = (*prefix, f.name)
        out += _config_fields(kind, path) if dataclasses.is_dataclass(kind) else [(path, kind)]
    return out


def _setting(config: Any, path: tuple[str, ...]) -> Any:
    """The value at `path` (from `_config_fields`) of `config`."""
    for name in path:
        config = getattr(config, name)
    return config


def _with_setting(config: Any, path: tuple[str, ...], value: Any) -> Any:
    """A copy of `config` with the value at `path` replaced."""
    inner = value if len(path) == 1 else _with_setting(getattr(config, path[0]), path[1:], value)
    return dataclasses.replace(config, **{path[0]: inner})


def _add_train_options(parser: argparse.ArgumentParser) -> None:
    """--NAME per TrainConfig field, --loss-NAME per LossWeights field (booleans also --no-NAME); an unset
    option keeps the stage's default (`TrainConfig.for_stage`)."""
    group = parser.add_argument_group("training (TrainConfig; unset: the stage's default)")
    stages = [TrainConfig.for_stage(stage) for stage in ("pretrain", "finetune")]
    for path, kind in _config_fields():
        pre, fine = (_setting(cfg, path) for cfg in stages)
        default = f"{pre}" if pre == fine else f"pretrain {pre}, finetune {fine}"
        parse: dict[str, Any] = {"action": argparse.BooleanOptionalAction} if kind is bool else \
            {"type": kind, "metavar": kind.__name__.upper()}
        group.add_argument("--" + "-".join(path).replace("_", "-"), dest=".".join(path), default=None,
                           help=f"TrainConfig.{'.'.join(path)} (default {default})", **parse)


def parse_command_line(argv: Sequence[str] | None = None) -> tuple[argparse.Namespace, TrainConfig]:
    """The arguments of `python -m visaflow_policy.trainer` and the TrainConfig they give."""
    p = argparse.ArgumentParser(prog="python -m visaflow_policy.trainer", description=__doc__.split("\n")[0])
    p.add_argument("stage", choices=["pretrain", "finetune"])
    p.add_argument("--store", action="append", required=True, help="feature-store folder (repeatable)")
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default=None, help="model preset (default: the --init checkpoint's, else tiny)")
    p.add_argument("--init", default=None, help="stage-1 run folder (finetune)")
    p.add_argument("--per-task", type=int, default=None, help="train on the first K clips of each task")
    p.add_argument("--holdout-past", type=int, default=None,
                   help="score the clips past each task's first N (N >= --per-task) instead of holding out of the K")
    p.add_argument("--init-blend", type=float, default=1.0,
                   help="with --init: start at B * stage 1 + (1 - B) * the fresh initialisation (default 1)")
    p.add_argument("--init-only", action="append", default=None, metavar="MODULE",
                   help="with --init: load only this module's stage-1 weights (repeatable; default: every module)")
    p.add_argument("--language", default=None, help="language encoder name (default: the preset's, minilm)")
    p.add_argument("--language-weights", default=None, help="local folder or hub id of the language encoder")
    _add_train_options(p)
    a = p.parse_args(argv)
    train = TrainConfig.for_stage(a.stage)
    for path, _ in _config_fields():
        if (value := getattr(a, ".".join(path))) is not None:
            train = _with_setting(train, path, value)
    return a, train


def main(argv: Sequence[str] | None = None) -> None:
    """Command line for torchrun: `python -m visaflow_policy.trainer {pretrain,finetune} --store S --out O`."""
    a, cfg = parse_command_line(argv)
    model_cfg = VisaFlowConfig.preset(a.preset or "tiny") if a.preset or not a.init else None
    if model_cfg is not None and (a.language or a.language_weights):
        model_cfg = model_cfg.replace(language=a.language or model_cfg.language,
                                      language_options={"weights": a.language_weights} if a.language_weights else {})
    info = run_training(a.stage, a.store, a.out, config=model_cfg, train=cfg, init=a.init, per_task=a.per_task,
                        holdout_past=a.holdout_past, init_blend=a.init_blend, init_only=a.init_only)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(info, indent=2))
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
