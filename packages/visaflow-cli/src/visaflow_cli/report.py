"""Run-folder reports: results.json / results.md, plots, flow-overlay rollouts and the Fig. 5 retrieval picture.

    results.json    {"arms": {ARM: {"success_rates": [s1..s5], "avg_len": x, "ci95": ..., ...}}, ...}
    results.md      the paper's table (1..5 in a row, Avg. Len.) plus how it was measured
    success_rates.png, training_curves.png, fig5_<arm>.png, videos/overlay_<arm>_<i>.mp4
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_encode.pipeline import StreamingFlow


def draw_overlay(frame: np.ndarray, points: np.ndarray, visible: np.ndarray, radius: float) -> np.ndarray:
    """frame uint8 (H, W, 3), points (N, 2), visible (N,) -> uint8 (H, W, 3): Eq. 1 mask tinted, points dotted."""
    import cv2
    from visaflow_encode.mask import amplification_mask

    mask = amplification_mask(points[None], visible[None], frame.shape[:2], radius)[0][..., None]
    tint = np.array([255, 120, 0], np.float32)
    out = (frame.astype(np.float32) * (1 - 0.45 * mask) + 0.45 * mask * tint).astype(np.uint8)
    for (x, y), v in zip(points, visible):
        cv2.circle(out, (round(float(x)), round(float(y))), 1, (0, 255, 0) if v else (255, 0, 0), -1)
    return out


class OverlayAgent:
    """Wraps a policy over a StreamingFlow; `frames` collects [rgb_static | flow overlay] per step."""

    def __init__(self, agent: Any, featurizer: StreamingFlow):
        self.agent, self.featurizer = agent, featurizer
        self.entity_names = None
        self.frames: list[np.ndarray] = []

    def reset(self) -> None:
        self.agent.reset()

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        action = self.agent.step(obs, instruction)
        frame = np.asarray(obs["rgb_static"])
        f = self.featurizer
        overlay = draw_overlay(frame, f.last_points, f.last_visible, f.pipeline.radius) \
            if f.last_points is not None else frame
        self.frames.append(np.concatenate([frame, overlay], axis=1))
        return action


def overlay_rollouts(env_factory, factory, sequences: int, seed: int, ep_len: int, out_dir: str | os.PathLike,
                     label: str, tasks: Sequence[str] | None = None, length: int = 5) -> list[str]:
    """Re-run the first `sequences` evaluation sequences (same states, tasks and seeds) in process and write
    videos/overlay_<label>_<i>.mp4 of [camera | ViSA-Flow overlay]; returns the paths (relative to out_dir).
    tasks / length: the evaluation's task subset and sequence length (`get_sequences`)."""
    from visaflow_core.video import write_video
    from visaflow_envs.calvin.evaluate import SEED_STRIDE, SequenceRunner
    from visaflow_envs.calvin.sequences import get_sequences

    out = Path(out_dir)
    paths = []
    runner = SequenceRunner(env_factory, factory, ep_len, True, None)
    try:
        for i, (state, chain) in enumerate(get_sequences(sequences, seed, length, tasks)[:sequences]):
            result = runner.run(i, state, chain, seed * SEED_STRIDE + i, False)
            agent = factory._agent
            if agent.frames:
                rel = Path("videos") / f"overlay_{label}_{i:03d}.mp4"
                write_video(out / rel, np.stack(agent.frames), fps=30)
                paths.append({"video": str(rel), "tasks": list(chain), "completed": result["completed"]})
            agent.frames = []
    finally:
        runner.close()
    return paths


def fig5(model_dir: str | os.PathLike, store_dir: str | os.PathLike, clips: Sequence[Any], language: Any,
         path: str | os.PathLike, rows: int = 4) -> dict[str, float]:
    """The paper's Fig. 5 by nearest-frame retrieval: for rows of one clip, [o_t | frame whose z is nearest to
    the predicted z^_{t+1} | actual o_{t+1}]. The bank is every frame of `clips` (their z from the store, in
    the model's pooled [OBS] target space). Returns retrieval numbers over every step of the first clip."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import torch
    from visaflow_core.featurestore import FeatureStore
    from visaflow_policy.geometry import state_features
    from visaflow_policy.modeling import VisaFlowModel, pool_obs_targets

    model = VisaFlowModel.from_pretrained(model_dir).eval()
    cfg = model.config
    store = FeatureStore(store_dir)
    clips = [c for c in clips if c.clip_id in store]
    if not clips:
        raise ValueError(f"none of the given clips is in the feature store {store_dir}")
    bank, frames, owner = [], [], []
    for c, clip in enumerate(clips):
        z = torch.from_numpy(store.load(clip.clip_id, keys=["z"])["z"])
        bank.append(pool_obs_targets(z, cfg).flatten(1))
        frames.extend(clip.frames)
        owner.extend((c, t) for t in range(len(z)))
    bank_t = torch.cat(bank)
    first = clips[0]
    z = torch.from_numpy(store.load(first.clip_id, keys=["z"])["z"])
    robot_obs = np.asarray(first.extras["robot_obs"], np.float32)
    state = torch.from_numpy(state_features(robot_obs))
    lang = torch.from_numpy(np.asarray(language.encode([first.instruction]), np.float32))
    h, length = cfg.history, len(z)
    hits, ranks, picks = 0, [], []
    with torch.no_grad():
        for t in range(length - 1):
            pos = torch.arange(t - h + 1, t + 1)
            valid = pos >= 0
            p = pos.clamp_min(0)
            out = model(z[p][None] * valid[None, :, None, None], lang, state=state[p][None] * valid[None, :, None],
                        valid=valid[None])
            pred = out["obs"][0, -1, 0].flatten()
            dist = ((bank_t - pred) ** 2).sum(1)
            best = int(dist.argmin())
            truth = t + 1  # the first clip's frames open the bank
            ranks.append(int((dist < dist[truth]).sum()))
            hits += int(owner[best][0] == 0 and abs(owner[best][1] - (t + 1)) <= 2)
            picks.append(best)
    steps = np.unique(np.linspace(0, length - 2, min(rows, length - 1)).round().astype(int))
    fig, axes = plt.subplots(len(steps), 3, figsize=(6.6, 2.2 * len(steps)), dpi=110, squeeze=False)
    for r, t in enumerate(steps):
        c, tb = owner[picks[t]]
        for ax, img, title in zip(axes[r], (first.frames[t], frames[picks[t]], first.frames[t + 1]),
                                  (f"input o_t (t={t})", f"nearest to predicted z_t+1\n(clip {c}, t={tb})",
                                   f"actual o_t+1 (t={t + 1})")):
            ax.imshow(img)
            ax.set_title(title, fontsize=7)
            ax.axis("off")
    fig.suptitle(f"{first.instruction!r}: predicted vs actual next observation (nearest-frame retrieval)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return {"steps": length - 1, "bank_frames": len(frames), "within_2_frames": hits / max(1, length - 1),
            "median_rank_of_true_next": float(np.median(ranks)) if ranks else float("nan")}


def action_predictions(model_dir: str | os.PathLike, store_dir: str | os.PathLike, clip_ids: Sequence[str],
                       language: Any, path: str | os.PathLike, label: str = "held-out clips") -> dict[str, Any]:
    """action_predictions.png: predicted (CVAE prior, as executed) vs expert actions over whole clips, one column
    per clip, one row per action dimension (EE frame), titled with `label` -> {"r2": {clip_id: R^2 per dimension},
    "pooled": R^2 per dimension over all the clips' steps together} (a clip whose expert barely moves along a
    dimension can give that dimension a large negative R^2 of its own; the pooled one weighs every step alike)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from visaflow_policy.datasets import WindowDataset, collect_clips, open_stores
    from visaflow_policy.diagnostics import ACTION_DIMS, predict_clip_actions, r2_per_dim
    from visaflow_policy.modeling import VisaFlowModel

    model = VisaFlowModel.from_pretrained(model_dir).eval()
    wanted = set(clip_ids)
    clips = [c for c in collect_clips(open_stores(store_dir), "finetune", gripper=model.config.gripper_stream)
             if c[1] in wanted]
    if not clips:
        raise ValueError(f"none of the clips {sorted(wanted)} is in the feature store {store_dir}")
    dataset = WindowDataset(clips, model.config, language, "finetune")
    runs = [predict_clip_actions(model, dataset, c) for c in range(len(clips))]
    fig, axes = plt.subplots(len(ACTION_DIMS), len(runs), figsize=(3.2 * len(runs), 1.3 * len(ACTION_DIMS)), dpi=110,
                             squeeze=False, sharex="col")
    scores = {}
    for col, run in enumerate(runs):
        scores[run["clip_id"]] = r2 = r2_per_dim(run["predicted"], run["expert"])
        for row, name in enumerate(ACTION_DIMS):
            ax = axes[row, col]
            ax.plot(run["expert"][:, row], color="black", lw=1.2, label="expert")
            ax.plot(run["predicted"][:, row], color="tab:red", lw=1.0, label="predicted")
            ax.set_ylabel(f"{name}\nR2 {r2[name]:.2f}", fontsize=6)
            ax.tick_params(labelsize=5)
        axes[0, col].set_title(f"{run['clip_id']}\n{run['instruction']!r}", fontsize=6)
        axes[-1, col].set_xlabel("step", fontsize=6)
    axes[0, 0].legend(fontsize=5, loc="upper right")
    fig.suptitle(f"first action of the chunk at every step ({label}; gripper as P(open))", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    pooled = r2_per_dim(np.concatenate([r["predicted"] for r in runs]), np.concatenate([r["expert"] for r in runs]))
    return {"r2": scores, "pooled": pooled}


def training_curves(train_dirs: dict[str, Path], path: str | os.PathLike) -> None:
    """Loss vs step from each training folder's metrics.jsonl (stage 1 left, stage 2 right) -> PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=110)
    for name, folder in train_dirs.items():
        file = Path(folder) / "metrics.jsonl"
        if not file.is_file():
            continue
        records = [json.loads(line) for line in file.read_text().splitlines() if line.strip()]
        if not records:
            continue
        ax = axes[0] if name.startswith("pretrain") else axes[1]
        ax.plot([r["step"] for r in records], [r["loss"] for r in records], label=name)
    for ax, title in zip(axes, ("stage 1: video pre-training (Eq. 3)", "stage 2: robot fine-tuning (Eq. 4)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def amplification_distance(amplified_store: str | os.PathLike, raw_store: str | os.PathLike,
                           max_clips: int = 64) -> dict[str, float]:
    """How much Eq. 1/2's amplification changes z: over the clips both stores hold (the same frames encoded
    amplified and raw), the mean per-frame distance ||z_amp - z_raw|| relative to ||z_raw|| and relative to
    the clip's own spread (mean ||z_raw,t - mean_t z_raw||: > 1 means the mask moves z more than the clip's
    motion does)."""
    from visaflow_core.featurestore import FeatureStore

    amp, raw = FeatureStore(amplified_store), FeatureStore(raw_store)
    held = set(raw.clip_ids)
    common = [c for c in amp.clip_ids if c in held][:max_clips]
    if not common:
        raise ValueError(f"{amplified_store} and {raw_store} share no clips")
    rel_norm, rel_spread = [], []
    for clip in common:
        za = amp.load(clip, ["z"])["z"].astype(np.float64)
        zr = raw.load(clip, ["z"])["z"].astype(np.float64)
        dist = np.linalg.norm((za - zr).reshape(len(zr), -1), axis=1)
        rel_norm.append(float(np.mean(dist / np.linalg.norm(zr.reshape(len(zr), -1), axis=1))))
        spread = np.linalg.norm((zr - zr.mean(axis=0)).reshape(len(zr), -1), axis=1).mean()
        rel_spread.append(float(dist.mean() / spread))
    return {"clips": len(common), "relative_to_norm": float(np.mean(rel_norm)),
            "relative_to_clip_spread": float(np.mean(rel_spread))}


def _completed(folder: str | os.PathLike) -> dict[tuple, int]:
    """{(sequence index, its tasks): subtasks completed} of an evaluation folder's sequences.json."""
    runs = json.loads((Path(folder) / "sequences.json").read_text())
    return {(r["index"], tuple(r["tasks"])): int(r["completed"]) for r in runs}


def paired_difference(first: str | os.PathLike, second: str | os.PathLike) -> dict[str, Any]:
    """Avg. Len. of one evaluation minus another's over the sequences both ran (same index and tasks, so the same
    start state: a paired comparison), with a seeded percentile bootstrap over those sequences.

    first / second: evaluation folders holding sequences.json -> {"mean", "ci95": [lo, hi], "sequences", "ahead",
    "behind"} (ahead / behind: sequences where `first` completed more / fewer subtasks)."""
    from visaflow_envs.calvin.metrics import bootstrap_interval

    diff = _paired(_completed(first), _completed(second), first, second)
    return {"mean": float(diff.mean()), "ci95": list(bootstrap_interval(diff)), "sequences": len(diff),
            "ahead": int((diff > 0).sum()), "behind": int((diff < 0).sum())}


def _paired(a: dict[tuple, int], b: dict[tuple, int], first: str | os.PathLike, second: str | os.PathLike
            ) -> np.ndarray:
    """(n,) subtasks completed in `a` minus `b` (`_completed` of the evaluation folders `first`, `second`) over the n
    sequences both ran."""
    common = sorted(a.keys() & b.keys())
    if not common:
        raise ValueError(f"{first} and {second} share no evaluation sequence")
    return np.array([a[k] - b[k] for k in common], dtype=np.float64)


def pooled_arms(evaluations: dict[str, Sequence[Path]]) -> dict[str, Any]:
    """Arms evaluated in several runs (training seeds, or data seeds) pooled: per arm its Avg. Len. in each run, the
    mean over runs, their SD and a two-level bootstrap interval (runs, then sequences); per arm after the first, the
    first arm minus it, paired within each run over the sequences both ran, with the same two-level interval.

    evaluations: {arm: [its evaluation folder in run 1, ..., run R]} (every arm in the same runs, in the same order).
    -> {"arms": {arm: {"runs": [R], "mean", "sd", "ci95"}}, "differences": {"A minus B": {"runs": [R], "mean",
    "ci95", "ahead_runs", "behind_runs"}}, "runs": R}."""
    from visaflow_envs.calvin.metrics import two_level_bootstrap_interval

    names = list(evaluations)
    if not names or len({len(f) for f in evaluations.values()}) != 1 or not evaluations[names[0]]:
        raise ValueError("pooled_arms needs at least one arm, each evaluated in the same runs")
    completed = {arm: [_completed(f) for f in folders] for arm, folders in evaluations.items()}
    arms = {}
    for arm, runs in completed.items():
        lengths = [np.array(list(c.values()), dtype=np.float64) for c in runs]
        per_run = [float(x.mean()) for x in lengths]
        arms[arm] = {"runs": per_run, "mean": float(np.mean(per_run)),
                     "sd": float(np.std(per_run, ddof=1)) if len(per_run) > 1 else 0.0,
                     "ci95": list(two_level_bootstrap_interval(lengths))}
    differences = {}
    for arm in names[1:]:
        diffs = [_paired(a, b, first, second) for a, b, first, second in
                 zip(completed[names[0]], completed[arm], evaluations[names[0]], evaluations[arm])]
        per_run = [float(d.mean()) for d in diffs]
        differences[f"{names[0]} minus {arm}"] = {
            "runs": per_run, "mean": float(np.mean(per_run)), "ci95": list(two_level_bootstrap_interval(diffs)),
            "ahead_runs": sum(d > 0 for d in per_run), "behind_runs": sum(d < 0 for d in per_run)}
    return {"arms": arms, "differences": differences, "runs": len(evaluations[names[0]])}


def write_results(root: str | os.PathLike, experiment: str, rows: dict[str, dict[str, Any]],
                  config: dict[str, Any], extra: dict[str, Any] | None = None, notes: Sequence[str] = ()) -> str:
    """results.json, results.md and success_rates.png in `root`; returns the Markdown table."""
    from visaflow_envs.calvin.metrics import markdown_table, plot_success_rates

    root = Path(root)
    table = markdown_table(rows)
    payload = {"experiment": experiment, "arms": rows, "eval": config["eval"], "seed": config["seed"], **(extra or {})}
    tmp = root / "results.json.tmp"
    tmp.write_text(json.dumps(payload, indent=2, default=_default))
    tmp.replace(root / "results.json")
    ev = config["eval"]
    subset = f" of the tasks {', '.join(ev['tasks'])}" if ev.get("tasks") else ""
    protocol = (f"CALVIN multistep protocol on {ev['env']} scene {ev['scene']}: {ev['sequences']} sequences of "
                f"{ev.get('length', 5)} subtasks{subset}, EP_LEN {ev['ep_len']}, seed {config['seed']}.")
    lines = [f"# {experiment}", "", table, protocol, ""]
    for arm, m in rows.items():
        lo, hi = m["ci95"]["avg_len"]
        lines.append(f"- {arm}: Avg. Len. {m['avg_len']:.2f} (95% bootstrap CI {lo:.2f}-{hi:.2f}); first subtask "
                     f"{100 * m['success_rates'][0]:.1f}% (Wilson 95% {100 * m['ci95']['success_rates'][0][0]:.1f}-"
                     f"{100 * m['ci95']['success_rates'][0][1]:.1f}%)")
    lines += [""] + list(notes)
    (root / "results.md").write_text("\n".join(lines).rstrip() + "\n")
    plot_success_rates(rows, root / "success_rates.png")
    return table


def _default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (np.ndarray, Path)):
        return value.tolist() if isinstance(value, np.ndarray) else str(value)
    raise TypeError(f"cannot serialise {type(value).__name__}")
