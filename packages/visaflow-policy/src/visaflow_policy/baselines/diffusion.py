"""`diffusion`: a visuomotor Diffusion Policy (Chi et al. 2023, CNN-based) over the same frozen encoder's features.

Observation: the last `obs_horizon` (To = 2) steps of z (CLS token and the mean patch token, layer-normalised)
and the policy state (`geometry.state_features`, normalised by training statistics), plus the instruction's
embedding -> a global condition (FiLM). Action: a chunk of `pred_horizon` (Tp = 16) EE-frame actions from the
current step (`geometry.world_to_ee_actions`, arm 6 in [-1, 1], gripper mapped to +-1), denoised by a 1-D
conditional U-Net (residual Conv1d + GroupNorm + Mish blocks, FiLM from the diffusion step and the condition).
Training: DDPM (diffusers' `DDPMScheduler`, squaredcos_cap_v2, 100 steps, epsilon prediction). Inference: DDIM
(diffusers' `DDIMScheduler`, `inference_steps`), and the first `action_horizon` (Ta = 8) actions are executed
before the policy samples again (receding horizon).

Data: the trainer's `WindowDataset` over the same feature stores (history To, chunk Tp), so the windows, state
features and EE-frame actions are the ViSA-Flow policy's; the optimiser and schedule are the trainer's
(AdamW, warm-up + cosine, gradient clipping, `TrainConfig`). The loop is this module's own: the loss is DP's.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from visaflow_policy.agent import FeaturizedAgent
from visaflow_policy.configuration import CONFIG_NAME
from visaflow_policy.geometry import STATE_DIM, ee_to_world_action, state_features
from visaflow_policy.hub import HubModel

MODEL_TYPE = "diffusion-policy"
MODEL_CARD = """---
{{ card_data }}
---

# Diffusion Policy (visaflow baseline)

A visuomotor Diffusion Policy (Chi et al. 2023: 1-D conditional U-Net over action chunks, DDPM training, DDIM
sampling; {{ parameters }} parameters) over frozen-encoder features, trained with
[visaflow](https://visaflow-web.github.io/ViSAFLOW) as the `diffusion` policy plugin. Load it with

```python
from visaflow_policy.baselines.diffusion import DiffusionPolicy
model = DiffusionPolicy.from_pretrained("{{ repo_id | default('path/to/this/folder', true) }}")
```

{{ details }}
"""


@dataclass
class DiffusionConfig:
    """Diffusion Policy sizes; `z_tokens`, `z_dim`, `lang_dim` and the state statistics are filled by training."""

    z_tokens: int = 17
    z_dim: int = 64
    z_has_cls: bool = True
    lang_dim: int = 384
    language: str = "minilm"
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    action_dim: int = 7
    state_dim: int = STATE_DIM
    cond_dim: int = 128
    down_dims: list[int] = field(default_factory=lambda: [64, 128])
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    train_timesteps: int = 100
    inference_steps: int = 10
    state_mean: list[float] | None = None
    state_std: list[float] | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.action_horizon <= self.pred_horizon:
            raise ValueError(f"action_horizon must be in 1..pred_horizon ({self.pred_horizon}), got {self.action_horizon}")
        if self.pred_horizon % (2 ** (len(self.down_dims) - 1)):
            raise ValueError(f"pred_horizon ({self.pred_horizon}) must be divisible by 2**(len(down_dims) - 1)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, directory: str | os.PathLike) -> Path:
        path = Path(directory) / CONFIG_NAME
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"model_type": MODEL_TYPE, **self.to_dict()}, indent=2))
        return path

    @classmethod
    def load(cls, directory: str | os.PathLike) -> DiffusionConfig:
        path = Path(directory) / CONFIG_NAME
        if not path.is_file():
            raise FileNotFoundError(f"no {CONFIG_NAME} in {directory}: not a diffusion policy folder")
        data = json.loads(path.read_text())
        kind = data.pop("model_type", None)
        if kind != MODEL_TYPE:
            raise ValueError(f"{path} describes a {kind!r} model, not a {MODEL_TYPE!r} one: pass a folder written by "
                             "train_diffusion / DiffusionPolicy.save_pretrained")
        return cls(**data)

    def scheduler_config(self) -> dict[str, Any]:
        """Keyword arguments shared by the DDPM (training) and DDIM (inference) schedulers."""
        return {"num_train_timesteps": self.train_timesteps, "beta_schedule": "squaredcos_cap_v2", "clip_sample": True,
                "prediction_type": "epsilon"}


# ----- the 1-D conditional U-Net (Chi et al.'s ConditionalUnet1D, smaller) -------------------------------------------
class _Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class _ResidualBlock(nn.Module):
    """Two conv blocks; FiLM (scale, bias) from the condition between them; 1x1 residual."""

    def __init__(self, c_in: int, c_out: int, cond: int, kernel: int, groups: int):
        super().__init__()
        self.block1, self.block2 = _Conv1dBlock(c_in, c_out, kernel, groups), _Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, c_in, T), cond (B, cond) -> (B, c_out, T)."""
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        return self.block2(self.block1(x) * scale + bias) + self.residual(x)


def _step_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps t (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device) / (half - 1))
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], -1)


class ConditionalUnet1D(nn.Module):
    """Noisy action chunk (B, Tp, action_dim), diffusion steps (B,), global condition (B, cond) -> noise estimate."""

    def __init__(self, config: DiffusionConfig):
        super().__init__()
        c = config
        self.step_dim = c.step_embed_dim
        self.step_mlp = nn.Sequential(nn.Linear(c.step_embed_dim, 4 * c.step_embed_dim), nn.Mish(),
                                      nn.Linear(4 * c.step_embed_dim, c.step_embed_dim))
        cond = c.step_embed_dim + c.cond_dim
        dims = [c.action_dim, *c.down_dims]
        k, g = c.kernel_size, c.n_groups
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(itertools.pairwise(dims)):
            last = i == len(dims) - 2
            self.down.append(nn.ModuleList([_ResidualBlock(a, b, cond, k, g), _ResidualBlock(b, b, cond, k, g),
                                            nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]))
        mid = dims[-1]
        self.mid = nn.ModuleList([_ResidualBlock(mid, mid, cond, k, g), _ResidualBlock(mid, mid, cond, k, g)])
        self.up = nn.ModuleList()
        for a, b in reversed(list(itertools.pairwise(dims[1:]))):
            self.up.append(nn.ModuleList([_ResidualBlock(2 * b, a, cond, k, g), _ResidualBlock(a, a, cond, k, g),
                                          nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(_Conv1dBlock(dims[1], dims[1], k, g), nn.Conv1d(dims[1], c.action_dim, 1))

    def forward(self, sample: torch.Tensor, steps: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = sample.transpose(1, 2)
        cond = torch.cat([self.step_mlp(_step_embedding(steps, self.step_dim)), cond], -1)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, up in self.up:
            x = torch.cat([x, skips.pop()], 1)
            x = up(res2(res1(x, cond), cond))
        return self.final(x).transpose(1, 2)


class DiffusionPolicy(nn.Module, HubModel, library_name="visaflow", tags=["robotics", "visaflow", "diffusion-policy"],
                      model_card_template=MODEL_CARD):
    """Observation encoder (frozen-feature summary + state + language -> condition) and the denoising U-Net.

    save_pretrained / from_pretrained (a folder or a hub id) / push_to_hub come from `HubModel` (visaflow_policy.hub).
    """

    config_class = DiffusionConfig

    def __init__(self, config: DiffusionConfig):
        super().__init__()
        c = self.config = config
        self.z_norm = nn.LayerNorm(c.z_dim)
        n_state = c.state_dim - 1
        self.register_buffer("state_mean", torch.tensor(c.state_mean or [0.0] * n_state), persistent=False)
        self.register_buffer("state_std", torch.tensor(c.state_std or [1.0] * n_state), persistent=False)
        per_step = 2 * c.z_dim + c.state_dim
        self.obs_mlp = nn.Sequential(nn.Linear(c.obs_horizon * per_step + c.lang_dim, 2 * c.cond_dim), nn.Mish(),
                                     nn.Linear(2 * c.cond_dim, c.cond_dim))
        self.unet = ConditionalUnet1D(c)

    def condition(self, z: torch.Tensor, state: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """z (B, To, z_tokens, z_dim), state (B, To, state_dim), lang (B, lang_dim) -> condition (B, cond_dim)."""
        zn = self.z_norm(z)
        cls, patches = (zn[:, :, 0], zn[:, :, 1:]) if self.config.z_has_cls else (zn.mean(2), zn)
        arm = (state[..., :-1] - self.state_mean) / self.state_std
        steps = torch.cat([cls, patches.mean(2), arm, state[..., -1:]], -1)
        return self.obs_mlp(torch.cat([steps.flatten(1), lang], -1))

    def loss(self, batch: dict[str, torch.Tensor], scheduler) -> torch.Tensor:
        """DDPM loss on a WindowDataset batch (history To, chunk Tp): MSE of the predicted noise, masked past the clip."""
        valid = batch["valid"][:, :, None, None]
        state_valid = batch["valid"][:, :, None]
        cond = self.condition(batch["z"] * valid, batch["state"] * state_valid, batch["lang"])
        target = to_diffusion_actions(batch["actions"][:, -1])
        mask = batch["action_mask"][:, -1]
        noise = torch.randn_like(target)
        steps = torch.randint(0, scheduler.config.num_train_timesteps, (target.shape[0],), device=target.device)
        noisy = scheduler.add_noise(target, noise, steps)
        err = F.mse_loss(self.unet(noisy, steps, cond), noise, reduction="none").mean(-1)
        return (err * mask).sum() / mask.sum().clamp_min(1)

    @torch.no_grad()
    def sample(self, z: torch.Tensor, state: torch.Tensor, lang: torch.Tensor, scheduler,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """DDIM sampling -> EE-frame action chunk (B, Tp, 7) (arm in [-1, 1], gripper 1 open / 0 closed)."""
        c = self.config
        cond = self.condition(z, state, lang)
        x = torch.randn(z.shape[0], c.pred_horizon, c.action_dim, generator=generator).to(z.device)
        scheduler.set_timesteps(c.inference_steps)
        for t in scheduler.timesteps:
            steps = torch.full((z.shape[0],), int(t), device=z.device, dtype=torch.long)
            x = scheduler.step(self.unet(x, steps, cond), t, x).prev_sample
        return from_diffusion_actions(x)


def to_diffusion_actions(actions: torch.Tensor) -> torch.Tensor:
    """EE-frame actions (..., 7) with gripper {0, 1} -> the diffused space (gripper +-1)."""
    return torch.cat([actions[..., :-1], 2 * actions[..., -1:] - 1], -1)


def from_diffusion_actions(x: torch.Tensor) -> torch.Tensor:
    """Diffused actions (..., 7) -> EE-frame actions, arm clipped to [-1, 1], gripper {0, 1}."""
    return torch.cat([x[..., :-1].clamp(-1, 1), (x[..., -1:] > 0).to(x.dtype)], -1)


def ddpm_scheduler(config: DiffusionConfig):
    from diffusers import DDPMScheduler

    return DDPMScheduler(**config.scheduler_config())


def ddim_scheduler(config: DiffusionConfig):
    from diffusers import DDIMScheduler

    return DDIMScheduler(**config.scheduler_config())


# ----- training ------------------------------------------------------------------------------------------------------
def train_diffusion(store_dirs, out_dir: str | os.PathLike, config: DiffusionConfig | None = None, train=None,
                    language: Any = None, per_task: int | None = None) -> dict[str, Any]:
    """Train a Diffusion Policy on the feature stores' robot clips -> run info; writes the model folder `out_dir`.

    train: a `visaflow_policy.trainer.TrainConfig` (epochs / max_steps, batch_size, lr, weight_decay, warm-up,
    grad_clip, seed, log_every, checkpoint_every, keep_checkpoints, resume, stop_after); language: an encoder (default:
    config.language). metrics.jsonl and run.json beside the weights, and checkpoints/ as the trainer writes them
    (`visaflow_policy.checkpoint`): a killed run resumes from its last checkpoint and ends with the same weights.
    """
    from visaflow_policy.checkpoint import (
        checkpoint_position,
        latest_checkpoint,
        load_checkpoint,
        save_checkpoint,
    )
    from visaflow_policy.configuration import VisaFlowConfig
    from visaflow_policy.datasets import WindowDataset, collect_clips, open_stores, z_shape
    from visaflow_policy.distributed import Dist
    from visaflow_policy.language import create_language_encoder
    from visaflow_policy.trainer import (
        TrainConfig,
        _epoch_batches,
        _lr_lambda,
        schedule_steps,
        state_statistics,
    )

    train = train or TrainConfig.for_stage("finetune")
    config = config or DiffusionConfig()
    out_dir = Path(out_dir)
    started = time.time()
    torch.manual_seed(train.seed)
    stores = open_stores(store_dirs)
    n_tokens, z_dim = z_shape(stores)
    language = language or create_language_encoder(config.language)
    lang_dim = int(np.asarray(language.encode(["probe"])).shape[-1])
    window = VisaFlowConfig(z_tokens=n_tokens, z_dim=z_dim, lang_dim=lang_dim, history=config.obs_horizon,
                            chunk=config.pred_horizon, z_has_cls=config.z_has_cls)
    clips = collect_clips(stores, "finetune", per_task=per_task)
    dataset = WindowDataset(clips, window, language, "finetune", sample_language=True)
    config = dataclasses.replace(config, z_tokens=n_tokens, z_dim=z_dim, lang_dim=lang_dim,
                                 language=getattr(language, "name", config.language), **state_statistics(dataset))
    model = DiffusionPolicy(config)
    scheduler = ddpm_scheduler(config)
    steps_per_epoch, total, warmup = schedule_steps(train, len(dataset))
    optimizer = torch.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    lr = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(warmup, total, train.min_lr_ratio))
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = out_dir / "metrics.jsonl"
    step, resumed_from, saved = 0, None, {"loss_start": None, "loss_end": None}
    last = latest_checkpoint(out_dir) if train.resume else None
    if last is not None:
        step, resumed_from = load_checkpoint(last, model, optimizer, lr, Dist()), str(last)
        saved = checkpoint_position(last)
        kept = [line for line in metrics.read_text().splitlines() if json.loads(line)["step"] <= step] \
            if metrics.is_file() else []
        metrics.write_text("".join(line + "\n" for line in kept))
    else:
        metrics.write_text("")
    model.train()
    losses, stopped_at = [], None
    while step < total and stopped_at is None:
        epoch, offset = divmod(step, steps_per_epoch)
        batches = _epoch_batches(len(dataset), train.batch_size, 1, 0, train.seed, epoch)[offset:]
        for indices in batches[: total - step]:
            batch = torch.utils.data.default_collate([dataset[i] for i in indices])
            loss = model.loss(batch, scheduler)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"diffusion policy: non-finite loss at step {step + 1}; last good checkpoint: "
                                         f"{latest_checkpoint(out_dir) or 'none'}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), train.grad_clip)
            optimizer.step()
            lr.step()
            step += 1
            losses.append(float(loss.detach()))
            if step % train.log_every == 0 or step == total:
                with open(metrics, "a") as f:
                    f.write(json.dumps({"step": step, "loss": float(np.mean(losses[-train.log_every:])),
                                        "lr": lr.get_last_lr()[0], "time_s": round(time.time() - started, 3)}) + "\n")
            stop = train.stop_after is not None and train.stop_after <= step < total
            if step % train.checkpoint_every == 0 or step == total or stop:
                position = {"step": step, "epoch": epoch, "batch_in_epoch": step - epoch * steps_per_epoch,
                            "loss_start": saved["loss_start"] if resumed_from else losses[0],
                            "loss_end": float(np.mean(losses[-10:]))}
                save_checkpoint(out_dir, step, model, optimizer, lr, position, train.to_dict(), Dist(),
                                train.keep_checkpoints)
            if stop:
                stopped_at = step
                break
    info = {"policy": "diffusion", "steps": step, "epochs": step / steps_per_epoch, "windows": len(dataset),
            "clips": len(dataset.clips), "loss_start": saved["loss_start"] if resumed_from else losses[0],
            "loss_end": float(np.mean(losses[-10:])) if losses else saved["loss_end"],
            "parameters": model.num_parameters(), "resumed_from": resumed_from, "stopped_at": stopped_at,
            "wall_s": round(time.time() - started, 3)}
    if stopped_at is not None:
        return info
    model.save_pretrained(out_dir, model_card_kwargs={"train_config": {"stage": "finetune", **train.to_dict()}})
    (out_dir / "run.json").write_text(json.dumps(info, indent=2))
    return info


# ----- closed loop ---------------------------------------------------------------------------------------------------
class DiffusionAgent(FeaturizedAgent):
    """Closed-loop Diffusion Policy over a featurizer (the no-flow StreamingFlow: z of the raw frame).

    step(obs, instruction): a new instruction re-grounds and clears the history and the action queue; the
    featurizer is stepped every frame; with the queue empty a chunk is sampled (DDIM) from the last To steps
    (left-padded by repeating the first, as Chi et al. do) and its first Ta actions are queued. Each queued
    EE-frame action is converted to CALVIN's world-frame relative action with the robot_obs of its step.
    """

    def __init__(self, run_dir: str | os.PathLike, featurizer: Any, language: Any = None, device: str = "cpu",
                 entity_names: dict[int, str] | None = None, seed: int = 0):
        if featurizer is None or not all(hasattr(featurizer, m) for m in ("reset", "step")):
            raise TypeError("DiffusionAgent needs a featurizer with reset(frame, instruction, **context) and "
                            "step(frame, **context) (visaflow-encode's StreamingFlow; `visaflow eval` builds one)")
        from visaflow_policy.language import create_language_encoder

        self.run_dir, self.device = Path(run_dir), torch.device(device)
        self.model = DiffusionPolicy.from_pretrained(self.run_dir, map_location=self.device).eval()
        cfg = self.model.config
        self.featurizer, self.entity_names = featurizer, entity_names
        self.language = language if language is not None else create_language_encoder(cfg.language)
        self.scheduler = ddim_scheduler(cfg)
        self.generator = torch.Generator().manual_seed(seed)
        self._z: deque[np.ndarray] = deque(maxlen=cfg.obs_horizon)
        self._state: deque[np.ndarray] = deque(maxlen=cfg.obs_horizon)
        self._queue: deque[np.ndarray] = deque()
        self._instruction: str | None = None
        self._lang: torch.Tensor | None = None

    @classmethod
    def from_pretrained(cls, run_dir: str | os.PathLike, featurizer: Any = None, **options: Any) -> DiffusionAgent:
        return cls(run_dir, featurizer, **options)

    def reset(self) -> None:
        self._z.clear()
        self._state.clear()
        self._queue.clear()
        self._instruction = None

    def _stacked(self, history: deque[np.ndarray]) -> torch.Tensor:
        items = [history[0]] * (self.model.config.obs_horizon - len(history)) + list(history)
        return torch.from_numpy(np.stack(items).astype(np.float32))[None].to(self.device)

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """obs with rgb_static uint8 (H, W, 3) and robot_obs (15,) -> CALVIN relative action float32 (7,)."""
        frame, robot_obs = np.asarray(obs["rgb_static"]), np.asarray(obs["robot_obs"], np.float64)
        cfg = self.model.config
        self._z.append(self._observe(frame, obs, instruction))
        self._state.append(state_features(robot_obs))
        if not self._queue:
            chunk = self.model.sample(self._stacked(self._z), self._stacked(self._state), self._lang, self.scheduler,
                                      self.generator)[0].cpu().numpy()
            self._queue.extend(chunk[: cfg.action_horizon])
        action = self._queue.popleft()
        return ee_to_world_action(robot_obs, action[:6], bool(action[6] > 0.5))
