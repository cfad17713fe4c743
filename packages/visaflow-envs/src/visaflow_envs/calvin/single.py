"""Single-task evaluation: N one-subtask episodes per task, each from a seeded start where the task applies.

Episode e of task T: a CALVIN initial state is drawn among those needing the fewest preparatory tasks
for T (`recording._start_candidates`), the env is reset to a seeded layout of it and the scripted
expert runs the preparatory tasks (untimed, e.g. lift_red_block_table before place_in_drawer); the
robot's tcp is then moved by `start_noise_cm` in a random direction, and the policy gets T's validation
instruction for up to `ep_len` steps, judged by the task oracle after every step. `initial_states`
replaces the drawn start by given (scene_obs, robot_obs) pairs (e.g. demos' first frames).

Determinism: episode e of T uses `episode_seed(seed, T, e)` (np.random.SeedSequence) for its layout,
start noise, action noise and policy (`policy_factory(env, episode_seed)`), on a fresh env, so its
outcome does not depend on which other tasks or episodes ran. Outputs in `out_dir`: results.json,
results.md (task | successes/episodes | rate | 95% CI), per_task.png, videos/single_<task>_<e>.mp4 (first
`videos` episodes of each task), failures/<task>_<e>.png (last frame of each failed episode).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from visaflow_envs.calvin import metrics
from visaflow_envs.calvin.evaluate import (
    EP_LEN,
    EnvFactory,
    PolicyFactory,
    _json_default,
    protocol_for,
    subtask_observation,
)
from visaflow_envs.calvin.recording import move_tcp
from visaflow_envs.calvin.sequences import TASK_NAMES

PREP_ATTEMPTS = 5  # layouts tried per episode before the expert's preparation counts as broken
PREP_STEPS = 360  # steps per preparatory task (CALVIN's EP_LEN)
_LAYOUT, _START, _ACTION = 0, 1, 2  # seed streams of an episode


def episode_seed(seed: int, task: str, episode: int) -> int:
    """The seed of episode `episode` of `task` (32-bit), from SeedSequence([seed, task index, episode])."""
    return int(np.random.SeedSequence([seed, TASK_NAMES.index(task), episode]).generate_state(1)[0])


class _PrepFailed(RuntimeError):
    """The scripted expert did not finish a preparatory task in this layout."""


def _stream(seed: int, *keys: int) -> int:
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0])


def _prepare(env, proto, task: str, ep_seed: int) -> tuple[dict, list[str], dict]:
    """Reset to a drawn start state of `task` and run its preparatory tasks -> (obs, prep tasks, symbolic state)."""
    from visaflow_envs.calvin.recording import _start_state
    from visaflow_envs.playtable.env import PlaytableEnv
    from visaflow_envs.playtable.expert import ExpertPolicy

    for attempt in range(PREP_ATTEMPTS):
        layout = _stream(ep_seed, _LAYOUT, attempt)
        state, prep = _start_state(task, np.random.default_rng(layout))
        if prep and not isinstance(env, PlaytableEnv):
            raise ValueError(f"{task} needs preparatory tasks {prep}, run by the playtable's scripted expert; "
                             f"on {type(env).__name__} pass initial_states")
        obs, _ = proto.reset(state, layout)
        expert = ExpertPolicy(env=env, seed=layout)
        try:
            for sub in prep:
                expert.reset()
                start_info, instruction = proto.info(), proto.instruction(sub)
                for _ in range(PREP_STEPS):
                    obs, *_ = env.step(expert.step(obs, instruction))
                    if proto.success(start_info, proto.info(), sub):
                        break
                else:
                    raise _PrepFailed(sub)
            return obs, prep, state
        except (_PrepFailed, *proto.recoverable):  # try another layout
            continue
    raise RuntimeError(f"the scripted expert could not prepare {task} ({prep}) in {PREP_ATTEMPTS} layouts "
                       f"(episode seed {ep_seed})")


def _last_frame(env, obs: dict) -> np.ndarray | None:
    """rgb_static of the last obs, or rendered now on a non-rendering playtable (LED and lightbulb in default colours)."""
    if "rgb_static" in obs:
        return obs["rgb_static"]
    if hasattr(env, "render_static"):
        return env.render_static()["rgb_static"]
    return None


def _run_episode(env, policy_factory: PolicyFactory, task: str, e: int, seed: int, ep_len: int,
                 start_noise_cm: float, action_noise: float, start: tuple[int, dict] | None, out: Path | None,
                 video: bool) -> dict:
    """One episode -> its record; start: (index, {"scene_obs", "robot_obs"}) of a given initial state, or None."""
    from visaflow_core.video import VideoWriter

    ep_seed = episode_seed(seed, task, e)
    proto = protocol_for(env)
    record: dict[str, Any] = {"task": task, "episode": e, "seed": ep_seed, "success": False, "steps": 0,
                              "initial_state": None, "prep": [], "start_noise": None, "error": None, "last_frame": None,
                              "video": None}
    if start is None:
        obs, record["prep"], record["initial_state"] = _prepare(env, proto, task, ep_seed)
    else:
        record["initial_state"], given = start
        obs, _ = env.reset(seed=_stream(ep_seed, _LAYOUT, 0), scene_obs=given["scene_obs"], robot_obs=given["robot_obs"])
    if start_noise_cm > 0:
        direction = np.random.default_rng(_stream(ep_seed, _START)).normal(size=3)
        offset = direction / np.linalg.norm(direction) * start_noise_cm / 100
        obs, achieved = move_tcp(env, obs, offset)
        record["start_noise"] = {"offset_m": offset.tolist(), "achieved_m": achieved.tolist(),
                                 "achieved_cm": float(100 * np.linalg.norm(achieved))}
    noise_rng = np.random.default_rng(_stream(ep_seed, _ACTION))
    policy = policy_factory(env, ep_seed)
    if hasattr(policy, "reset"):
        policy.reset()
    instruction = proto.instruction(task)
    start_info = proto.info()
    obs = subtask_observation(proto, obs)
    writer = None
    if video and out is not None:
        record["video"] = f"videos/single_{task}_{e}.mp4"
        writer = VideoWriter(out / record["video"], fps=30)
        writer.write(obs["rgb_static"])
    try:
        for step in range(1, ep_len + 1):
            action = np.array(policy.step(obs, instruction), dtype=np.float64)
            if action_noise > 0:
                action[:6] = np.clip(action[:6] + noise_rng.normal(0.0, action_noise, 6), -1.0, 1.0)
            obs, *_ = env.step(action)
            record["steps"] = step
            if writer is not None:
                writer.write(obs["rgb_static"])
            if proto.success(start_info, proto.info(), task):
                record["success"] = True
                break
    except proto.recoverable as exc:  # the env broke: the episode fails
        record["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        if writer is not None:
            writer.close()
    if not record["success"] and out is not None:
        frame = _last_frame(env, obs)
        if frame is not None:
            import matplotlib.image

            record["last_frame"] = f"failures/{task}_{e}.png"
            (out / "failures").mkdir(exist_ok=True)
            matplotlib.image.imsave(out / record["last_frame"], frame)
    return record


def _counts(records: Sequence[dict]) -> dict:
    k, n = sum(r["success"] for r in records), len(records)
    return {"successes": int(k), "episodes": n, "rate": k / n, "ci95": list(metrics.wilson_interval(k, n))}


def evaluate_single(
    env_factory: EnvFactory,
    policy_factory: PolicyFactory,
    tasks: Sequence[str],
    episodes: int = 30,
    seed: int = 0,
    ep_len: int = EP_LEN,
    start_noise_cm: float = 0.0,
    action_noise: float = 0.0,
    initial_states: Sequence[dict] | None = None,
    out_dir: str | os.PathLike | None = None,
    videos: int = 0,
    progress: bool = True,
    render: bool = True,
    label: str = "policy",
) -> dict:
    """`episodes` one-subtask episodes of each task -> {"mode": "single", "per_task", "overall", "episodes", ...}.

    per_task / overall: {"successes", "episodes", "rate", "ci95" (Wilson 95%)}; "episodes": one record per
    episode (task, episode, seed, success, steps, initial_state (the drawn symbolic state or the index into
    initial_states), prep, start_noise, error, last_frame, video).
    env_factory(render=bool) / policy_factory(env, seed) as in `evaluate_multistep`. start_noise_cm: the tcp
    is moved by this many cm in a random direction before the policy starts (achieved offset recorded).
    action_noise: Gaussian std added to the 6 arm dims of every executed action (clipped to (-1, 1)).
    initial_states: [{"scene_obs" (24,), "robot_obs" (15,)}]; episode e starts from entry e % len.

    Every episode gets a fresh env: pybullet keeps solver state across resets, so a reused env would make an
    episode's outcome depend on the episodes before it. The cost is small: a playtable builds in ~0.07 s
    (15 state-only expert episodes: 1.8 s fresh vs 1.3 s reused on 2 CPU cores), under 1% of a rendered
    360-step episode (~40 ms a step). Episodes that record a video always render.
    """
    tasks = list(tasks)
    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown or not tasks:
        raise ValueError(f"unknown tasks {unknown}; tasks: {', '.join(TASK_NAMES)}" if unknown else "no tasks to evaluate")
    if episodes < 1 or ep_len < 1:
        raise ValueError(f"episodes and ep_len must be >= 1, got {episodes} and {ep_len}")
    if start_noise_cm < 0 or action_noise < 0:
        raise ValueError(f"start_noise_cm and action_noise must be >= 0, got {start_noise_cm} and {action_noise}")
    if initial_states is not None and not initial_states:
        raise ValueError("initial_states is empty")
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    from tqdm.auto import tqdm

    records: list[dict] = []
    bar = tqdm(total=len(tasks) * episodes, desc="episodes", unit="ep", disable=None if progress else True)
    try:
        for task in tasks:
            for e in range(episodes):
                video = e < videos and out is not None
                env = env_factory(render=render or video)
                try:
                    k = None if initial_states is None else e % len(initial_states)
                    start = None if k is None else (k, initial_states[k])
                    records.append(_run_episode(env, policy_factory, task, e, seed, ep_len, start_noise_cm,
                                                action_noise, start, out, video))
                finally:
                    env.close()
                bar.update(1)
                bar.set_postfix(task=task, rate=f"{np.mean([r['success'] for r in records]):.2f}")
    finally:
        bar.close()
    results = {
        "mode": "single", "label": label, "seed": seed, "ep_len": ep_len, "start_noise_cm": float(start_noise_cm),
        "action_noise": float(action_noise),
        "per_task": {t: _counts([r for r in records if r["task"] == t]) for t in tasks},
        "overall": _counts(records), "episodes": records,
    }
    if out is not None:
        write_single_outputs(results, out)
    return results


def markdown_table(results: dict) -> str:
    """| task | successes/episodes | rate | 95% CI | per task, then an overall row."""
    lines = ["| task | successes/episodes | rate | 95% CI |", "|---|---|---|---|"]
    rows = [*results["per_task"].items(), ("**overall**", results["overall"])]
    for task, c in rows:
        lo, hi = c["ci95"]
        lines.append(f"| {task} | {c['successes']}/{c['episodes']} | {100 * c['rate']:.1f}% | {100 * lo:.1f}-{100 * hi:.1f}% |")
    return "\n".join(lines) + "\n"


def plot_per_task(results: dict, path) -> None:
    """Bars of the per-task success rates with their Wilson 95% intervals, saved as PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = list(results["per_task"])
    rates = np.array([results["per_task"][t]["rate"] for t in names]) * 100
    ci = np.array([results["per_task"][t]["ci95"] for t in names]).reshape(-1, 2) * 100
    yerr = np.maximum(0.0, np.stack([rates - ci[:, 0], ci[:, 1] - rates]))
    fig, ax = plt.subplots(figsize=(max(4.0, 0.45 * len(names) + 1.5), 3.8), dpi=120)
    ax.bar(np.arange(len(names)), rates, yerr=yerr, capsize=3)
    ax.set_xticks(np.arange(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ov = results["overall"]
    ax.set_title(f"{results['label']}: {ov['successes']}/{ov['episodes']} ({100 * ov['rate']:.1f}%)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_single_outputs(results: dict, out: Path) -> None:
    """results.json, results.md and per_task.png in `out`."""
    from visaflow_envs.calvin.recording import _atomic_write

    _atomic_write(out / "results.json", lambda tmp: tmp.write_text(json.dumps(results, indent=2, default=_json_default)))
    n = results["overall"]["episodes"] // max(1, len(results["per_task"]))
    note = (f"{results['label']}: {n} episode(s) per task, seed {results['seed']}, EP_LEN {results['ep_len']}, "
            f"start noise {results['start_noise_cm']:g} cm, action noise {results['action_noise']:g}. "
            "95% intervals: Wilson.")
    (out / "results.md").write_text(markdown_table(results) + "\n" + note + "\n")
    plot_per_task(results, out / "per_task.png")
