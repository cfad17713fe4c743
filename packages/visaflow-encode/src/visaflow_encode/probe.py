"""Probing a frozen encoder: does its representation carry the robot and scene state?

`probe_encoder(encoder, roots)` reads CALVIN-layout folders (`DIR/training/episode_%07d.npz` with
rgb_static, robot_obs, scene_obs and `ep_start_end_ids.npy`), encodes every `stride`-th frame, holds
out a seeded fraction of the EPISODES (no episode has frames on both sides), trains a probe on the
training episodes (early stopping on a validation part of them) and reports R^2 on the held-out
episodes for three target groups:

- robot_obs (18): tcp xyz, tcp euler as sin/cos (6), gripper width, 7 joints, gripper action;
- scene_obs (33): slider, drawer, button, switch, lightbulb, green led, then per block (red, blue,
  pink) xyz + euler as sin/cos of BLOCK_ANGLE_FOLD x the angle (a block's pose is seen only up to its
  symmetry: the playtable's cube looks the same every 90 degrees of yaw, its cuboids every 180, so the raw
  angle is not a function of the image; 4 x the angle is, for every shape);
- blocks_xyz (9): the three blocks' xyz (scene_obs 6:9, 12:15, 18:21).

A group's R^2 is the mean over its varying dimensions (train and test std above a physical resolution:
5 mm for positions, ~2 degrees for angles; see `resolution`) of the per-dimension
R^2 = 1 - SSE/SST on the test set (sklearn's definition). The very same probe is trained on raw pixels
(downsampled to `pixels` x `pixels` RGB, cut into a grid of `pixel_patch`-px "tokens") as a baseline.

Probes (`probe=`): "ridge" (ridge regression on all tokens flattened, the regularisation chosen on the
validation episodes; the default, see the README for the measurements behind it) and "attention"
(learned queries attend over all tokens with their (x, y) centres, then an MLP).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

BLOCKS = ("red", "blue", "pink")
_EULER = ("roll", "pitch", "yaw")
#: Block angles enter the targets as sin/cos of this multiple of the angle: the largest rotation
#: symmetry every block shape shares (a cube's 90 degrees), so the target is a function of the image.
BLOCK_ANGLE_FOLD = 4
ROBOT_NAMES = (
    ("tcp_x", "tcp_y", "tcp_z")
    + tuple(f"tcp_{a}_{f}" for a in _EULER for f in ("sin", "cos"))
    + ("gripper_width",) + tuple(f"joint_{i}" for i in range(1, 8)) + ("gripper_action",)
)
SCENE_NAMES = (
    ("slider", "drawer", "button", "switch", "lightbulb", "green_led")
    + tuple(f"{b}_{k}" for b in BLOCKS
            for k in ("x", "y", "z") + tuple(f"{a}_x{BLOCK_ANGLE_FOLD}_{f}" for a in _EULER for f in ("sin", "cos")))
)
#: Columns of scene_targets() holding the blocks' xyz.
BLOCK_XYZ_COLUMNS = tuple(6 + 9 * b + k for b in range(3) for k in range(3))
#: scene_obs indices of the blocks' xyz.
BLOCK_XYZ_INDICES = (6, 7, 8, 12, 13, 14, 18, 19, 20)
GROUPS = ("robot_obs", "scene_obs", "blocks_xyz")
PROBES = ("ridge", "attention")


def _sincos(angles: np.ndarray) -> np.ndarray:
    """angles (N, k) radians -> (N, 2k): sin, cos of each angle in turn."""
    return np.stack([np.sin(angles), np.cos(angles)], axis=-1).reshape(len(angles), -1)


def robot_targets(robot_obs: np.ndarray) -> np.ndarray:
    """CALVIN robot_obs (N, 15) -> targets (N, 18) named ROBOT_NAMES: tcp xyz, tcp euler as sin/cos,
    gripper width, 7 joints, gripper action."""
    r = np.asarray(robot_obs, np.float64)
    if r.ndim != 2 or r.shape[1] != 15:
        raise ValueError(f"robot_obs must be (N, 15), got {r.shape}")
    return np.concatenate([r[:, 0:3], _sincos(r[:, 3:6]), r[:, 6:15]], axis=1)


def scene_targets(scene_obs: np.ndarray) -> np.ndarray:
    """CALVIN scene_obs (N, 24) -> targets (N, 33) named SCENE_NAMES: the 6 articulation / light states,
    then per block (red, blue, pink) xyz and sin/cos of BLOCK_ANGLE_FOLD x each euler angle."""
    s = np.asarray(scene_obs, np.float64)
    if s.ndim != 2 or s.shape[1] != 24:
        raise ValueError(f"scene_obs must be (N, 24), got {s.shape}")
    blocks = [np.concatenate([s[:, i:i + 3], _sincos(BLOCK_ANGLE_FOLD * s[:, i + 3:i + 6])], axis=1)
              for i in (6, 12, 18)]
    return np.concatenate([s[:, 0:6], *blocks], axis=1)


def blocks_xyz(scene_obs: np.ndarray) -> np.ndarray:
    """CALVIN scene_obs (N, 24) -> the three blocks' xyz (N, 9) (red, blue, pink)."""
    return np.asarray(scene_obs, np.float64)[:, list(BLOCK_XYZ_INDICES)]


def split_folder(root: str | Path) -> Path:
    """DIR or DIR/training -> the folder holding episode_*.npz and ep_start_end_ids.npy."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"robot data folder {root} does not exist (record one with `visaflow data generate`)")
    for folder in (root, root / "training"):
        if (folder / "ep_start_end_ids.npy").is_file():
            return folder
    raise FileNotFoundError(f"{root} is not a CALVIN-layout folder: neither it nor {root / 'training'} "
                            "holds ep_start_end_ids.npy (record one with `visaflow data generate`)")


@dataclass
class ProbeData:
    """Frames and states of the probed frames: frames uint8 (N, H, W, 3), robot_obs (N, 15),
    scene_obs (N, 24), episode (N,) index into `episodes` (labels "folder:k")."""

    frames: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    episode: np.ndarray
    episodes: list[str]


def load_probe_data(roots: Sequence[str | Path], stride: int = 4, max_frames: int | None = None,
                    seed: int = 0) -> ProbeData:
    """Every `stride`-th frame of every episode of `roots`; above `max_frames`, a seeded random subset."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if not roots:
        raise ValueError("give at least one robot data folder")
    files, episode, labels = [], [], []
    for root in roots:
        folder = split_folder(root)
        ranges = np.load(folder / "ep_start_end_ids.npy").reshape(-1, 2)
        for k, (start, end) in enumerate(ranges):
            ids = range(int(start), int(end) + 1, stride)
            files += [folder / f"episode_{i:07d}.npz" for i in ids]
            episode += [len(labels)] * len(ids)
            labels.append(f"{root}:{k}")
    if not files:
        raise ValueError(f"no episodes in {', '.join(map(str, roots))} (ep_start_end_ids.npy is empty)")
    keep = np.arange(len(files))
    if max_frames is not None and len(files) > max_frames:
        keep = np.sort(np.random.default_rng(seed).choice(len(files), max_frames, replace=False))
    frames, robot, scene = [], [], []
    for i in keep:
        if not files[i].is_file():
            raise FileNotFoundError(f"{files[i]} is missing (listed by ep_start_end_ids.npy; is the recording complete?)")
        with np.load(files[i]) as data:
            missing = [k for k in ("rgb_static", "robot_obs", "scene_obs") if k not in data.files]
            if missing:
                raise ValueError(f"{files[i]} lacks {', '.join(missing)}")
            frames.append(data["rgb_static"]), robot.append(data["robot_obs"]), scene.append(data["scene_obs"])
    return ProbeData(np.stack(frames), np.stack(robot), np.stack(scene), np.asarray(episode)[keep], labels)


def split_episodes(episode: np.ndarray, test_fraction: float = 0.2, val_fraction: float = 0.2,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame masks (train, val, test), each (N,) bool, from a seeded split of the EPISODES.

    round(test_fraction * E) episodes (at least 1) are held out for testing, then round(val_fraction *
    remaining) (at least 1) of the others validate early stopping; the rest train.
    """
    if not 0 < test_fraction < 1 or not 0 < val_fraction < 1:
        raise ValueError(f"test_fraction and val_fraction must be in (0, 1), got {test_fraction}, {val_fraction}")
    ids = np.unique(episode)
    if len(ids) < 3:
        raise ValueError(f"probing needs at least 3 episodes (train, validation, test), got {len(ids)}")
    ids = np.random.default_rng(seed).permutation(ids)
    n_test = min(max(1, round(test_fraction * len(ids))), len(ids) - 2)
    n_val = min(max(1, round(val_fraction * (len(ids) - n_test))), len(ids) - n_test - 1)
    test, val = ids[:n_test], ids[n_test:n_test + n_val]
    is_test, is_val = np.isin(episode, test), np.isin(episode, val)
    return ~(is_test | is_val), is_val, is_test


def pixel_tokens(frames: np.ndarray, size: int = 32, patch: int = 4) -> np.ndarray:
    """frames uint8 (N, H, W, 3) -> area-downsampled size x size RGB in [0, 1] as a raster grid of
    patch x patch tokens, float32 (N, (size / patch)^2, patch * patch * 3)."""
    import torch
    import torch.nn.functional as F

    if size % patch:
        raise ValueError(f"pixels {size} must be a multiple of the pixel patch {patch}")
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    x = F.adaptive_avg_pool2d(x, size)  # (N, 3, size, size)
    g = size // patch
    x = x.reshape(len(x), 3, g, patch, g, patch).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(len(x), g * g, patch * patch * 3).numpy()


def r2_per_dim(y_true: np.ndarray, y_pred: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-dimension R^2 = 1 - SSE/SST (SST about the test mean), NaN where not `valid`: (N, K) -> (K,)."""
    sse = ((y_true - y_pred) ** 2).sum(0)
    sst = ((y_true - y_true.mean(0)) ** 2).sum(0)
    return np.where(valid, 1.0 - sse / np.where(valid, sst, 1.0), np.nan)


def _standardise(x_train: np.ndarray, *xs: np.ndarray, axes=(0,)) -> list[np.ndarray]:
    """Centre and scale by the statistics of x_train over `axes` (std floored to 1 where ~0)."""
    mean = x_train.mean(axis=axes, keepdims=True, dtype=np.float64)
    std = x_train.std(axis=axes, keepdims=True, dtype=np.float64)
    std = np.where(std > 1e-6, std, 1.0)
    return [((x - mean) / std).astype(np.float32) for x in (x_train, *xs)]


def fit_ridge(x_train: np.ndarray, y_train: np.ndarray, x_val: np.ndarray, y_val: np.ndarray,
              x_test: np.ndarray, val_dims: np.ndarray, seed: int = 0) -> tuple[np.ndarray, dict[str, Any]]:
    """Ridge on all tokens flattened: tokens (N, T, D), standardised targets (N, K) -> test predictions
    (N_test, K). Solved in the dual (Gram matrix) for alphas on a log grid; each target takes the alpha
    with its lowest validation MSE (targets not in `val_dims` (K,) bool take the one best over all of
    `val_dims`), as sklearn's RidgeCV(alpha_per_target=True) does, and is refit on train + val."""
    flat = [x.reshape(len(x), -1) for x in (x_train, x_val, x_test)]
    x_tr, x_va, x_te = _standardise(*flat)
    alphas = np.logspace(-3, 4, 15) * x_tr.shape[1]

    def solve(x: np.ndarray, y: np.ndarray, x_new: np.ndarray):
        """-> predict(alpha) (N_new, K) of the ridge fitted on (x, y); one eigendecomposition serves all."""
        x64 = x.astype(np.float64)
        s, u = np.linalg.eigh(x64 @ x64.T)
        kernel_u = (x_new.astype(np.float64) @ x64.T) @ u
        uty, mean = u.T @ (y - y.mean(0)), y.mean(0)
        return lambda alpha: kernel_u @ (uty / (np.maximum(s, 0) + alpha)[:, None]) + mean

    predict = solve(x_tr, y_train, x_va)
    val_mse = np.stack([((predict(a) - y_val) ** 2).mean(0) for a in alphas])  # (n_alphas, K)
    overall = int(np.argmin(val_mse[:, val_dims].mean(1)))
    choice = np.where(val_dims, val_mse.argmin(0), overall)
    predict = solve(np.concatenate([x_tr, x_va]), np.concatenate([y_train, y_val]), x_te)
    pred = np.zeros((len(x_te), y_train.shape[1]))
    for i in np.unique(choice):
        pred[:, choice == i] = predict(alphas[i])[:, choice == i]
    chosen = alphas[choice]
    return pred, {"alpha_per_target": True, "alpha_median": float(np.median(chosen[val_dims])),
                  "alpha_range": [float(chosen[val_dims].min()), float(chosen[val_dims].max())],
                  "alphas_per_feature": [float(a) for a in alphas / x_tr.shape[1]],
                  "val_mse": float(val_mse[choice, np.arange(len(choice))][val_dims].mean())}


def token_coordinates(n_tokens: int) -> np.ndarray:
    """Raster-order token centres in [-1, 1] (x, y), float32 (n_tokens, 2): a g x g grid, or CLS + g x g
    (the CLS token sits at the centre, 0, 0)."""
    cls = 0 if math.isqrt(n_tokens) ** 2 == n_tokens else 1
    g = math.isqrt(n_tokens - cls)
    if g * g + cls != n_tokens:
        raise ValueError(f"{n_tokens} tokens are neither a square grid nor CLS + a square grid")
    c = (np.arange(g) + 0.5) / g * 2 - 1
    yy, xx = np.meshgrid(c, c, indexing="ij")
    grid = np.stack([xx.ravel(), yy.ravel()], axis=1)
    return np.concatenate([np.zeros((cls, 2)), grid]).astype(np.float32)


def _attention_probe(coords: np.ndarray, dim: int, n_out: int, width: int, queries: int, hidden: int,
                     dropout: float):
    import torch
    from torch import nn

    class AttentionProbe(nn.Module):
        """tokens (B, T, D) -> predictions (B, n_out). Each learned query attends (one head) over keys made
        of the token content plus a linear map of its (x, y) centre; it reads the content AND the
        attention-weighted mean (x, y), so "where is the red block" is a soft argmax over tokens that
        holds for positions never seen in training. An MLP maps the query outputs to the targets."""

        def __init__(self):
            super().__init__()
            self.register_buffer("coords", torch.from_numpy(coords))
            self.proj = nn.Linear(dim, width)
            self.pos = nn.Linear(2, width)
            self.norm = nn.LayerNorm(width)
            self.key = nn.Linear(width, width)
            self.queries = nn.Parameter(torch.randn(queries, width) / width ** 0.5)
            self.head = nn.Sequential(nn.Linear(queries * (width + 2), hidden), nn.GELU(), nn.Dropout(dropout),
                                      nn.Linear(hidden, n_out))

        def forward(self, x):
            content = self.norm(self.proj(x))  # (B, T, W)
            keys = self.key(content + self.pos(self.coords))
            attn = torch.softmax(torch.einsum("qw,btw->bqt", self.queries, keys) / keys.shape[-1] ** 0.5, dim=-1)
            values = torch.cat([content, self.coords.expand(len(x), -1, -1)], dim=-1)  # (B, T, W + 2)
            return self.head(torch.einsum("bqt,btv->bqv", attn, values).flatten(1))

    return AttentionProbe()


def fit_attention(x_train: np.ndarray, y_train: np.ndarray, x_val: np.ndarray, y_val: np.ndarray,
                  x_test: np.ndarray, val_dims: np.ndarray, seed: int = 0, *, width: int = 64, queries: int = 8,
                  hidden: int = 256, dropout: float = 0.1, lr: float = 1e-3, weight_decay: float = 0.05,
                  batch_size: int = 64, max_epochs: int = 200, patience: int = 20) -> tuple[np.ndarray, dict[str, Any]]:
    """Attention-pooling probe: tokens (N, T, D), standardised targets (N, K) -> test predictions
    (N_test, K). AdamW on the MSE; stops when the validation MSE (over the `val_dims` (K,) bool
    columns) has not improved for `patience`
    epochs and keeps the best epoch's weights."""
    import torch

    torch.manual_seed(seed)
    x_tr, x_va, x_te = (torch.from_numpy(x) for x in _standardise(x_train, x_val, x_test, axes=(0, 1)))
    y_tr, y_va = torch.from_numpy(y_train.astype(np.float32)), torch.from_numpy(y_val.astype(np.float32))
    model = _attention_probe(token_coordinates(x_tr.shape[1]), x_tr.shape[2], y_tr.shape[1], width, queries,
                             hidden, dropout)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    generator = torch.Generator().manual_seed(seed)
    cols = torch.from_numpy(np.asarray(val_dims, bool))
    best, best_state, best_epoch, epoch = float("inf"), None, 0, 0
    for epoch in range(1, max_epochs + 1):
        model.train()
        for idx in torch.randperm(len(x_tr), generator=generator).split(batch_size):
            loss = torch.nn.functional.mse_loss(model(x_tr[idx]), y_tr[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            val = float(((model(x_va) - y_va)[:, cols] ** 2).mean())
        if val < best:
            best, best_epoch = val, epoch
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        elif epoch - best_epoch >= patience:
            break
    model.load_state_dict(best_state)
    with torch.no_grad():
        pred = torch.cat([model(x) for x in x_te.split(256)]).numpy()
    return pred.astype(np.float64), {"epochs": epoch, "best_epoch": best_epoch, "val_mse": best,
                                     "width": width, "queries": queries, "hidden": hidden}


def resolution(k: int) -> np.ndarray:
    """Per-target std (K,) below which a dimension counts as not varying: 5 mm / 0.005 rad (or 0.005 of a
    joint's or light's range) for positions, joints and articulations, 0.03 (~2 degrees) for the sin/cos of
    an angle (BLOCK_ANGLE_FOLD x 0.03 for a folded block angle: still ~2 degrees of the block's rotation).
    Targets in ROBOT_NAMES + SCENE_NAMES order; other widths (tests) get 1e-6."""
    names = ROBOT_NAMES + SCENE_NAMES
    if k != len(names):
        return np.full(k, 1e-6)
    return np.array([0.03 * BLOCK_ANGLE_FOLD if f"_x{BLOCK_ANGLE_FOLD}_" in n else 0.03 if n.endswith(("_sin", "_cos")) else 0.005
                     for n in names])


def run_probe(kind: str, tokens: np.ndarray, targets: np.ndarray, masks: tuple[np.ndarray, np.ndarray, np.ndarray],
              seed: int = 0, min_std_ratio: float = 0.1) -> tuple[np.ndarray, dict[str, Any]]:
    """Train the `kind` probe on tokens (N, T, D) -> targets (N, K) with masks (train, val, test) and
    return the per-dimension test R^2 (K,) and details.

    A dimension is scored where its train and test std exceed its `resolution` and its test std is at
    least `min_std_ratio` x its train std; otherwise it is NaN (simulator jitter on an otherwise still
    block, or a tcp tilt the expert holds fixed, would make 1 - SSE/SST arbitrarily negative)."""
    train, val, test = masks
    y_mean, y_std = targets[train].mean(0), targets[train].std(0)
    valid_train = y_std > 1e-6
    y = (targets - y_mean) / np.where(valid_train, y_std, 1.0)
    y[:, ~valid_train] = 0.0  # constant on train: nothing to learn, excluded from R^2
    floor = resolution(targets.shape[1])

    def varies(mask: np.ndarray) -> np.ndarray:
        std = targets[mask].std(0)
        return valid_train & (std > floor) & (std >= min_std_ratio * y_std)

    fit = {"attention": fit_attention, "ridge": fit_ridge}[kind]
    pred, info = fit(tokens[train], y[train], tokens[val], y[val], tokens[test], varies(val), seed)
    valid = varies(test)
    return r2_per_dim(y[test], pred, valid), info


def _groups(r2: np.ndarray) -> dict[str, float | None]:
    """Per-dimension R^2 over ROBOT_NAMES + SCENE_NAMES (51,) -> the mean of each group's valid dims."""
    n = len(ROBOT_NAMES)
    cols = {"robot_obs": range(n), "scene_obs": range(n, len(r2)), "blocks_xyz": [n + c for c in BLOCK_XYZ_COLUMNS]}
    out = {}
    for name, c in cols.items():
        values = r2[list(c)]
        out[name] = float(np.nanmean(values)) if np.isfinite(values).any() else None
    return out


def _per_dim(r2: np.ndarray) -> dict[str, float | None]:
    return {name: (float(v) if np.isfinite(v) else None) for name, v in zip(ROBOT_NAMES + SCENE_NAMES, r2)}


def probe_encoder(encoder: Any, roots: Sequence[str | Path], *, stride: int = 4, max_frames: int | None = 3000,
                  test_fraction: float = 0.2, val_fraction: float = 0.2, seed: int = 0, probe: str = "ridge",
                  pixels: int = 32, pixel_patch: int = 4, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """R^2 on held-out episodes of a probe reading the robot and scene state from `encoder.encode` tokens,
    and of the same probe on raw pixels. Returns the JSON-ready report (see the module docstring)."""
    if probe not in PROBES:
        raise ValueError(f"probe must be one of {', '.join(PROBES)}, got {probe!r}")
    log = log or (lambda _: None)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    data = load_probe_data(roots, stride=stride, max_frames=max_frames, seed=seed)
    masks = split_episodes(data.episode, test_fraction, val_fraction, seed)
    targets = np.concatenate([robot_targets(data.robot_obs), scene_targets(data.scene_obs)], axis=1)
    seconds["load"] = time.perf_counter() - t0
    log(f"{len(data.frames)} frames of {len(np.unique(data.episode))} episodes: "
        f"{int(masks[0].sum())} train / {int(masks[1].sum())} val / {int(masks[2].sum())} test")

    t0 = time.perf_counter()
    tokens = np.asarray(encoder.encode(data.frames), np.float32)
    seconds["encode"] = time.perf_counter() - t0
    log(f"encoded: tokens {tokens.shape[1]} x {tokens.shape[2]} in {seconds['encode']:.1f} s")
    t0 = time.perf_counter()
    r2, info = run_probe(probe, tokens, targets, masks, seed)
    seconds["probe"] = time.perf_counter() - t0
    token_shape = list(tokens.shape[1:])
    del tokens
    log(f"{probe} probe on encoder tokens: {seconds['probe']:.1f} s")

    t0 = time.perf_counter()
    raw = pixel_tokens(data.frames, pixels, pixel_patch)
    base_r2, base_info = run_probe(probe, raw, targets, masks, seed)
    seconds["baseline"] = time.perf_counter() - t0
    log(f"{probe} probe on raw pixels: {seconds['baseline']:.1f} s")

    episodes = {name: sorted({data.episodes[e] for e in data.episode[m]}) for name, m in zip(("train", "val", "test"), masks)}
    return {
        "r2": _groups(r2),
        "baseline_r2": _groups(base_r2),
        "n_train": int(masks[0].sum()), "n_val": int(masks[1].sum()), "n_test": int(masks[2].sum()),
        "r2_per_dim": _per_dim(r2),
        "baseline_r2_per_dim": _per_dim(base_r2),
        "probe": {"kind": probe, **info},
        "baseline": {"pixels": pixels, "pixel_patch": pixel_patch, "tokens": list(raw.shape[1:]), "probe": base_info},
        "encoder": {"class": type(encoder).__name__, "tokens": token_shape},
        "episodes": episodes,
        "roots": [str(r) for r in roots],
        "stride": stride, "max_frames": max_frames, "test_fraction": test_fraction, "val_fraction": val_fraction,
        "seed": seed,
        "seconds": {k: round(v, 2) for k, v in seconds.items()},
    }
