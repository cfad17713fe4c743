"""Fixed-position evaluation of the Franka tasks, reported like the paper's real-world figure.

Three settings, 12 fixed initial layouts each (:func:`visaflow_envs.franka.tasks.initial_scenes`):

- single-stage ``move_container`` and ``pick_eggplant``: success rate over the 12 layouts;
- long-horizon ``move_container->pick_eggplant``: subtask 1 from each layout, then subtask 2 from the
  state subtask 1 left. Where subtask 1 failed, subtask 2 is still attempted, from the pick_eggplant
  layout of the same index (the container in the target region), so each subtask gets 12 trials as in
  the paper's figure. Reported: both subtask rates, ``sequence`` (both done in one chained episode) and
  ``product`` (rate 1 x rate 2, the paper's whole-sequence number: 9/12 and 9/12 give 56.3 %).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from visaflow_envs.franka.check import run_subtask
from visaflow_envs.franka.tasks import EPISODE_LENGTH, SEQUENCE, SEQUENCE_NAME, TASKS, initial_scenes

N_POSITIONS = 12


def _jittered(scene: np.ndarray, rng: np.random.Generator | None, jitter: float) -> np.ndarray:
    """scene_obs (24,) with the container and eggplant xy moved by up to `jitter` metres."""
    if rng is None or jitter <= 0:
        return scene
    scene = scene.copy()
    for sl in (slice(0, 2), slice(6, 8)):
        scene[sl] += rng.uniform(-jitter, jitter, 2)
    return scene


def _slug(setting: str) -> str:
    return setting.replace("->", "-then-")


class _Recorder:
    """on_step callback collecting rgb_static frames while `on` (the first trial of a setting)."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []
        self.on = False

    def __call__(self, obs: dict) -> None:
        if self.on and "rgb_static" in obs:
            self.frames.append(np.asarray(obs["rgb_static"]))

    def save(self, path: Path) -> Path | None:
        from visaflow_core.video import write_video

        self.on = False
        if not self.frames:
            return None
        path.parent.mkdir(parents=True, exist_ok=True)
        write_video(path, np.stack(self.frames))
        self.frames = []
        return path


def evaluate_franka(
    policy_factory: Callable[[str], Any],
    out_dir: str | Path,
    seed: int = 0,
    progress: bool = True,
    horizon: int = EPISODE_LENGTH,
    jitter: float = 0.0,
    render: bool = True,
    settings: Sequence[str] | None = None,
    videos: bool = False,
) -> dict[str, Any]:
    """Evaluate policies on the 12 fixed initial positions of every setting -> results dict.

    policy_factory(setting) -> Policy is called once per setting ("move_container", "pick_eggplant",
    "move_container->pick_eggplant"; `settings` picks some, default all), as the paper trains one policy per
    single-stage task and one for the long-horizon task. jitter (metres, default 0: the exact fixed positions)
    perturbs the objects' start xy, seeded by seed. render=False only suits state-based policies (the scripted
    expert). videos: the first trial of each setting as out_dir/videos/<setting>.mp4 (results["videos"]).
    Writes out_dir/franka_results.json and out_dir/franka_results.png.
    """
    from visaflow_envs.franka.env import FrankaEnv

    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    settings = list((*TASKS, SEQUENCE_NAME) if settings is None else settings)
    unknown = sorted(set(settings) - {*TASKS, SEQUENCE_NAME})
    if unknown or not settings:
        raise ValueError(f"unknown franka settings {unknown or '(none)'}; settings: {', '.join((*TASKS, SEQUENCE_NAME))}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed) if jitter > 0 else None
    env = FrankaEnv(render=render, seed=seed)
    results: dict[str, Any] = {
        "env": "franka",
        "positions": N_POSITIONS,
        "horizon": horizon,
        "seed": seed,
        "jitter": jitter,
    }
    recorder = _Recorder()
    saved: dict[str, str] = {}
    bar = tqdm(total=N_POSITIONS * len(settings), desc="franka eval", disable=not progress)
    try:
        for task in [t for t in TASKS if t in settings]:
            policy = policy_factory(task)
            wins, steps = [], []
            for i, scene in enumerate(initial_scenes(task)):
                env.reset(scene_obs=_jittered(scene, rng, jitter), task=task)
                recorder.on = videos and i == 0
                ok, n = run_subtask(env, policy, task, horizon, on_step=recorder)
                wins.append(ok)
                steps.append(n)
                bar.update(1)
                if recorder.on and (path := recorder.save(out_dir / "videos" / f"{_slug(task)}.mp4")):
                    saved[task] = str(path)
            results[task] = {"success": wins, "rate": float(np.mean(wins)), "steps": steps}
        if SEQUENCE_NAME in settings:
            policy = policy_factory(SEQUENCE_NAME)
            first, second = SEQUENCE
            chained, sub = [], {first: [], second: []}
            for i, scene in enumerate(initial_scenes(SEQUENCE_NAME)):
                env.reset(scene_obs=_jittered(scene, rng, jitter), task=first)
                recorder.on = videos and i == 0
                ok1, _ = run_subtask(env, policy, first, horizon, on_step=recorder)
                if not ok1:
                    env.reset(scene_obs=_jittered(initial_scenes(second)[i], rng, jitter), task=second)
                ok2, _ = run_subtask(env, policy, second, horizon, on_step=recorder)
                sub[first].append(ok1)
                sub[second].append(ok2)
                chained.append(ok1 and ok2)
                bar.update(1)
                if recorder.on and (path := recorder.save(out_dir / "videos" / f"{_slug(SEQUENCE_NAME)}.mp4")):
                    saved[SEQUENCE_NAME] = str(path)
            rates = {t: float(np.mean(v)) for t, v in sub.items()}
            results[SEQUENCE_NAME] = {
                "subtasks": {t: {"success": v, "rate": rates[t]} for t, v in sub.items()},
                "sequence": {"success": chained, "rate": float(np.mean(chained))},
                "product": float(np.prod(list(rates.values()))),
            }
    finally:
        bar.close()
        env.close()
    if videos:
        results["videos"] = saved
    (out_dir / "franka_results.json").write_text(json.dumps(results, indent=2))
    plot_results(results, out_dir / "franka_results.png")
    return results


def plot_results(results: dict[str, Any], path: str | Path) -> Path:
    """Bar chart like the paper's real-world figure: single-stage tasks (left), long-horizon (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = results["positions"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    names = {"move_container": "MoveContainer", "pick_eggplant": "PickEggplant"}
    single = [results[t]["rate"] for t in TASKS if t in results]
    left.bar([names[t] for t in TASKS if t in results], single, color=["#4a7ab7", "#7b4a9e"][: len(single)])
    left.set_title("single-stage tasks")
    left.set_ylabel(f"success rate ({n} initial positions)")
    values: list[float] = []
    if SEQUENCE_NAME in results:
        seq = results[SEQUENCE_NAME]
        labels = ["Subtask 1\nMoveContainer", "Subtask 2\nPickEggplant", "whole\nsequence"]
        values = [
            seq["subtasks"][SEQUENCE[0]]["rate"],
            seq["subtasks"][SEQUENCE[1]]["rate"],
            seq["sequence"]["rate"],
        ]
        right.bar(labels, values, color=["#4a7ab7", "#7b4a9e", "#d9a520"])
        right.set_title(f"long-horizon (product of subtasks {seq['product']:.1%})")
    for ax, vals in ((left, single), (right, values)):
        ax.set_ylim(0, 1.08)
        for x, v in enumerate(vals):
            ax.text(x, v + 0.02, f"{round(v * n)}/{n}", ha="center", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
