"""Record scripted-expert demonstrations in CALVIN's on-disk layout (read back by visaflow_core.datasets.calvin).

One episode per (scene, task, repetition): a CALVIN initial state is drawn (seeded) among those from which
the task needs the fewest preparatory tasks (`sequences.plan_to`; e.g. place_in_drawer first runs
open_drawer / lift_*), the env is reset to a random layout of it, and the noisy expert runs the
preparatory tasks and then the task, each checked by the task oracle; with `start_noise_cm` the tcp first
moves by a seeded offset, so demonstrations start from varied robot poses. The whole episode is stored
(frames 0..T, the last one showing the result with a hold action); only the task's own part is
language-annotated, so each split holds exactly len(scenes) x 34 x per_task annotated windows.

Language: demonstration k = rep * len(scenes) + (scene's position in `scenes`) of a task is annotated with
paraphrase k mod n of a seeded shuffle of the task's n training paraphrases, so the demonstrations of a
task cover its paraphrases (all of them once len(scenes) x per_task >= n); the full lists go to the
sidecar lang_annotations/paraphrases.json ({task: [every training paraphrase]}, ignored by CALVIN's tools),
from which the readers give each clip meta["instructions"].

Per frame (`episode_%07d.npz`): rgb_static uint8 (200,200,3), rgb_gripper uint8 (84,84,3), actions
float64 (7,) absolute tcp target (xyz m, euler rad, gripper +1/-1) = obs tcp + rel * (1/50, 1/20),
rel_actions float64 (7,) the executed relative action, robot_obs (15,), scene_obs (24,), seg_static int16
(200,200) entity ids. Split files: ep_start_end_ids.npy, scene_info.npy, entities.json (id -> name),
lang_annotations/auto_lang_ann.npy (['language']['ann'|'task'|'emb'] with `minilm` 384-d embeddings,
['info']['indx'|'episodes']), lang_annotations/paraphrases.json, recording.json (the resumable manifest).

The files are written by the format's writers beside its reader (`visaflow_core.datasets.calvin.write_*`).
A demonstration's frames are written only once it succeeded, and the manifest and index files are then
replaced atomically, so a crash never lists a half-written episode; rerunning skips what is done.
"""

from __future__ import annotations

import functools
import json
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core.datasets import calvin as calvin_format

from visaflow_envs.calvin.sequences import TASK_NAMES, initial_states, plan_to

MANIFEST = "recording.json"
MAX_SUBTASK_STEPS = 360
FORMAT_VERSION = 1
MOVE_STEPS = 30  # most controller steps to reach a start offset
MOVE_TOL = 1e-3  # m


class RecordingError(RuntimeError):
    """A demonstration could not be recorded."""


def _paraphrase(seed: int, split: str, task: str, k: int) -> str:
    """Training paraphrase of the task's k-th demonstration: item k mod n of a shuffle seeded by (seed, split, task)."""
    from visaflow_core.datasets.calvin_tasks import TRAIN_INSTRUCTIONS

    paraphrases = TRAIN_INSTRUCTIONS[task]
    order = np.random.default_rng([seed, sum(map(ord, split)), TASK_NAMES.index(task)]).permutation(len(paraphrases))
    return paraphrases[int(order[k % len(paraphrases)])]


def _episode_seed(seed: int, split: str, scene: str, task: str, rep: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, sum(map(ord, split)), ord(scene[0]), TASK_NAMES.index(task), rep, attempt]).generate_state(1)[0])


@functools.cache
def _start_candidates(task: str) -> tuple[tuple[dict, tuple[str, ...]], ...]:
    for depth in range(4):  # iterative deepening: only the states with the shortest preparation
        options = []
        for state in initial_states():
            plan = plan_to(state, task, max_depth=depth)
            if plan is not None and len(plan) == depth:
                options.append((state, tuple(plan)))
        if options:
            return tuple(options)
    raise RecordingError(f"no CALVIN initial state leads to {task} within 3 preparatory tasks")


def _start_state(task: str, rng: np.random.Generator) -> tuple[dict, list[str]]:
    """A CALVIN initial state needing the fewest preparatory tasks for `task`, and those tasks."""
    candidates = _start_candidates(task)
    state, plan = candidates[int(rng.integers(len(candidates)))]
    return dict(state), list(plan)


def _absolute_action(robot_obs: np.ndarray, rel: np.ndarray) -> np.ndarray:
    from visaflow_envs.playtable.env import MAX_REL_ORN, MAX_REL_POS

    pos = robot_obs[:3] + rel[:3] * MAX_REL_POS
    euler = (robot_obs[3:6] + rel[3:6] * MAX_REL_ORN + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([pos, euler, [1.0 if rel[6] >= 0 else -1.0]])


def _frame(obs: dict, rel: np.ndarray) -> dict[str, np.ndarray]:
    rel = np.clip(np.asarray(rel, dtype=np.float64), -1.0, 1.0)
    robot_obs = np.asarray(obs["robot_obs"], dtype=np.float64)
    frame = {
        "rgb_static": obs["rgb_static"], "actions": _absolute_action(robot_obs, rel), "rel_actions": rel,
        "robot_obs": robot_obs, "scene_obs": np.asarray(obs["scene_obs"], dtype=np.float64),
        "seg_static": np.asarray(obs["seg_static"], dtype=np.int16),
    }
    if "rgb_gripper" in obs:  # an env made with gripper_camera=False has none
        frame["rgb_gripper"] = obs["rgb_gripper"]
    return frame


def move_tcp(env, obs: dict, offset: np.ndarray) -> tuple[dict, np.ndarray]:
    """Drive the tcp by `offset` (3,) m with the env's own relative controller (gripper and orientation held)
    -> (obs, achieved offset (3,)). Works on any CALVIN-action env and keeps a grasped block in hand."""
    from visaflow_envs.playtable.env import MAX_REL_POS

    start = np.asarray(obs["robot_obs"][:3], dtype=np.float64)
    goal = start + offset
    for _ in range(MOVE_STEPS):
        delta = goal - np.asarray(obs["robot_obs"][:3])
        if np.linalg.norm(delta) < MOVE_TOL:
            break
        action = np.zeros(7)
        action[:3] = np.clip(delta / MAX_REL_POS, -1.0, 1.0)
        action[6] = 1.0 if obs["robot_obs"][14] >= 0 else -1.0
        obs, *_ = env.step(action)
    return obs, np.asarray(obs["robot_obs"][:3]) - start


def start_offset(rng: np.random.Generator, radius_cm: float) -> np.ndarray:
    """A tcp start offset (3,) m: uniform direction, length uniform in [0, radius_cm] cm."""
    direction = rng.normal(size=3)
    return direction / np.linalg.norm(direction) * rng.uniform(0.0, radius_cm) / 100


def _run_subtask(env, proto, expert, obs: dict, task: str) -> tuple[list[dict], dict] | None:
    """The expert runs `task` from `obs` until the oracle reports success -> (its frames, the obs after it), or
    None after MAX_SUBTASK_STEPS steps."""
    instruction = proto.instruction(task)
    expert.reset()
    start_info, frames = proto.info(), []
    for _ in range(MAX_SUBTASK_STEPS):
        action = expert.step(obs, instruction)
        frames.append(_frame(obs, action))
        obs, *_ = env.step(action)
        if proto.success(start_info, proto.info(), task):
            return frames, obs
    return None


def first_success(attempt: Callable[..., Any], seeds: Sequence[int], failure: str) -> tuple[Any, int, int]:
    """attempt(seed=s) for each of `seeds` in turn until one returns a result -> (that result, its seed, the failed
    attempts before it); RecordingError(failure) when every attempt returned None."""
    for failed, seed in enumerate(seeds):
        result = attempt(seed=seed)
        if result is not None:
            return result, seed, failed
    raise RecordingError(failure)


def record_episode(env, task: str, seed: int, noise: float, start_noise_cm: float = 0.0) -> tuple[list[dict], int] | None:
    """One demonstration of `task` -> (frames, first frame of the task's own part), or None if it failed.

    start_noise_cm > 0: before the first frame the tcp is driven by `start_offset` (not recorded), so the
    demonstrations start from varied robot poses as chained CALVIN subtasks do.
    """
    from visaflow_envs.calvin.evaluate import protocol_for
    from visaflow_envs.playtable.expert import ExpertPolicy

    rng = np.random.default_rng(seed)
    state, prefix = _start_state(task, rng)
    proto = protocol_for(env)
    obs, _ = proto.reset(state, seed)
    if start_noise_cm > 0:
        obs, _ = move_tcp(env, obs, start_offset(rng, start_noise_cm))
    expert = ExpertPolicy(env=env, noise=noise, seed=seed)
    frames: list[dict] = []
    task_start = 0
    for sub in [*prefix, task]:
        if sub == task:
            task_start = len(frames)
        done = _run_subtask(env, proto, expert, obs, sub)
        if done is None:
            return None
        sub_frames, obs = done
        frames += sub_frames
    hold = np.zeros(7)
    hold[6] = frames[-1]["rel_actions"][6]
    frames.append(_frame(obs, hold))
    return frames, task_start


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


class _Embedder:
    """Instruction -> embedding via the registered `language` encoder (zeros with a warning if missing)."""

    def __init__(self, name: str | None):
        self.encoder, self.cache = None, {}
        if name:
            from visaflow_core import registry

            try:
                self.encoder = registry.create("language", name)
            except Exception as exc:  # noqa: BLE001 - any failure degrades to zero embeddings, loudly
                warnings.warn(f"language encoder {name!r} unavailable ({exc}); writing zero embeddings", stacklevel=2)

    def __call__(self, texts: list[str]) -> np.ndarray:
        if self.encoder is None:
            return np.zeros((len(texts), 1, 384), np.float32)
        missing = sorted({t for t in texts if t not in self.cache})
        if missing:
            self.cache.update(zip(missing, np.asarray(self.encoder.encode(missing), dtype=np.float32)))
        return np.stack([self.cache[t] for t in texts])[:, None, :]


def _write_index(split_dir: Path, manifest: dict, embed: _Embedder, entity_names: dict[int, str]) -> None:
    """The split's index files (visaflow_core.datasets.calvin writers), then the manifest that lists them."""
    from visaflow_core.datasets.calvin_tasks import TRAIN_INSTRUCTIONS

    episodes = manifest["episodes"]
    calvin_format.write_episode_ids(split_dir, [[e["start"], e["end"]] for e in episodes])
    # a resumed run that went back to a scene gives that scene a list of ranges
    calvin_format.write_scene_info(split_dir, [(e["scene"], e["start"], e["end"]) for e in episodes])
    anns = [e["instruction"] for e in episodes]
    calvin_format.write_language_annotations(
        split_dir, anns, [e["task"] for e in episodes], embed(anns) if anns else np.zeros((0, 1, 384), np.float32),
        [(e["ann_start"], e["end"]) for e in episodes],
    )
    calvin_format.write_paraphrases(split_dir, {t: TRAIN_INSTRUCTIONS[t] for t in dict.fromkeys(e["task"] for e in episodes)})
    calvin_format.write_entity_names(split_dir, entity_names)
    _atomic_write(split_dir / MANIFEST, lambda p: p.write_text(json.dumps(manifest, indent=1)))


def record_split(
    out: str | os.PathLike,
    split: str = "training",
    scenes: Sequence[str] = ("A", "B", "C"),
    per_task: int = 1,
    tasks: Sequence[str] | None = None,
    seed: int = 0,
    noise: float = 0.05,
    language: str | None = "minilm",
    env_name: str = "playtable",
    max_attempts: int = 6,
    progress: bool = True,
    start_noise_cm: float = 0.0,
) -> dict:
    """Record `per_task` demonstrations of each task in each scene into `out/<split>/` (resumable).

    start_noise_cm: each demonstration starts with the tcp moved by up to this many cm (`record_episode`).

    Returns {"split", "episodes", "frames", "failed_attempts", "path"}.
    """
    from tqdm.auto import tqdm
    from visaflow_core import registry

    tasks = list(TASK_NAMES if tasks is None else tasks)
    unknown = sorted(set(tasks) - set(TASK_NAMES))
    if unknown:
        raise ValueError(f"unknown tasks {unknown}; tasks: {', '.join(TASK_NAMES)}")
    if per_task < 1:
        raise ValueError(f"per_task must be >= 1, got {per_task}")
    if start_noise_cm < 0:
        raise ValueError(f"start_noise_cm must be >= 0, got {start_noise_cm}")
    split_dir = Path(out) / split
    split_dir.mkdir(parents=True, exist_ok=True)
    manifest_path = split_dir / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {"version": FORMAT_VERSION, "episodes": []}
    recorded_noise = manifest.setdefault("start_noise_cm", float(start_noise_cm) if not manifest["episodes"] else 0.0)
    if recorded_noise != float(start_noise_cm):
        raise RecordingError(f"{split_dir} was recorded with start noise {recorded_noise:g} cm; resuming it with "
                             f"{start_noise_cm:g} cm would mix two distributions (use another --out)")
    done = {(e["scene"], e["task"], e["rep"]) for e in manifest["episodes"]}
    next_frame = max((e["end"] + 1 for e in manifest["episodes"]), default=0)
    todo = [(sc, t, k) for sc in scenes for t in tasks for k in range(per_task) if (sc, t, k) not in done]
    embed = _Embedder(language)
    failed = 0
    bar = tqdm(total=len(todo), desc=f"record {split}", unit="demo", disable=None if progress else True)
    env, env_scene = None, None
    try:
        for scene, task, rep in todo:
            if env_scene != scene:
                if env is not None:
                    env.close()
                env, env_scene = registry.create("env", env_name, scene=scene, render=True), scene
            (frames, task_start), ep_seed, failures = first_success(
                functools.partial(record_episode, env, task, noise=noise, start_noise_cm=start_noise_cm),
                [_episode_seed(seed, split, scene, task, rep, attempt) for attempt in range(max_attempts)],
                f"the expert failed {task} in scene {scene} {max_attempts} times (rep {rep}); lower --noise")
            failed += failures
            for i, fr in enumerate(frames):
                calvin_format.write_frame(split_dir, next_frame + i, fr)
            manifest["episodes"].append({
                "scene": scene, "task": task, "rep": rep, "seed": ep_seed, "start": next_frame,
                "end": next_frame + len(frames) - 1, "ann_start": next_frame + task_start,
                "instruction": _paraphrase(seed, split, task, rep * len(scenes) + list(scenes).index(scene)),
            })
            next_frame += len(frames)
            _write_index(split_dir, manifest, embed, env.entity_names)
            bar.update(1)
        if not todo:
            names = registry.create("env", env_name, scene=scenes[0], render=False)
            _write_index(split_dir, manifest, embed, names.entity_names)
            names.close()
    finally:
        bar.close()
        if env is not None:
            env.close()
    return {"split": split, "episodes": len(manifest["episodes"]), "frames": next_frame, "failed_attempts": failed, "path": str(split_dir)}


#: training chains are drawn with this offset on the seed, so they never coincide with an evaluation's sequences
CHAIN_SEED_OFFSET = 7_919


def record_chain(env, tasks: Sequence[str], state: dict, seed: int, noise: float) -> list[list[dict]] | None:
    """The noisy expert runs `tasks` one after another from a layout of symbolic `state`, as CALVIN's
    multistep evaluation chains them -> one frame list per task (each ending with the result and a hold
    action; task k+1 starts where task k ended), or None when a task failed."""
    from visaflow_envs.calvin.evaluate import protocol_for
    from visaflow_envs.playtable.expert import ExpertPolicy

    proto = protocol_for(env)
    obs, _ = proto.reset(state, seed)
    expert = ExpertPolicy(env=env, noise=noise, seed=seed)
    segments: list[list[dict]] = []
    for task in tasks:
        done = _run_subtask(env, proto, expert, obs, task)
        if done is None:
            return None
        frames, obs = done
        hold = np.zeros(7)
        hold[6] = frames[-1]["rel_actions"][6]
        segments.append([*frames, _frame(obs, hold)])
    return segments


def record_chains(
    out: str | os.PathLike,
    chains: int,
    tasks: Sequence[str],
    length: int,
    split: str = "training",
    scene: str = "D",
    seed: int = 0,
    noise: float = 0.05,
    language: str | None = "minilm",
    env_name: str = "playtable",
    env_options: dict | None = None,
    max_attempts: int = 6,
    progress: bool = True,
    shard: tuple[int, int] = (0, 1),
) -> dict:
    """Record `chains` expert runs of CALVIN-style sequences (`length` tasks of the subset `tasks`, drawn by
    `sequences.get_sequences` with seed `seed + CHAIN_SEED_OFFSET`) in one scene into `out/<split>/`: the
    analogue of CALVIN's language-annotated play data, where every task starts where the previous one ended
    (the robot pose and scene a chained evaluation subtask starts from). Each task of a chain is one
    annotated episode; a chain is written only once all its tasks succeeded (retried with new seeds up to
    `max_attempts` times), so rerunning resumes at the next chain. env_options go to the env (e.g.
    static_size, gripper_camera=False; with segmentation="on_demand" seg_static is still recorded at every
    frame). shard=(k, n): only the chains c with c % n == k (n folders recorded by n processes hold the same
    chains as one).

    Returns {"split", "episodes", "chains", "frames", "failed_attempts", "path"}.
    """
    from tqdm.auto import tqdm
    from visaflow_core import registry

    from visaflow_envs.calvin.sequences import get_sequences

    if chains < 1:
        raise ValueError(f"chains must be >= 1, got {chains}")
    pairs = get_sequences(chains, seed + CHAIN_SEED_OFFSET, length, tasks)
    split_dir = Path(out) / split
    split_dir.mkdir(parents=True, exist_ok=True)
    manifest_path = split_dir / MANIFEST
    settings = {"chains": {"tasks": sorted(tasks), "length": int(length), "scene": scene, "seed": int(seed),
                           "noise": float(noise), "env_options": dict(env_options or {}), "count": int(chains),
                           "shard": list(shard)}}
    manifest = (json.loads(manifest_path.read_text()) if manifest_path.is_file()
                else {"version": FORMAT_VERSION, "start_noise_cm": 0.0, "episodes": [], **settings})
    if manifest.get("chains") != settings["chains"]:
        raise RecordingError(f"{split_dir} holds a recording of other settings ({manifest.get('chains')}); "
                             "use another --out")
    done = {e["chain"] for e in manifest["episodes"]}
    next_frame = max((e["end"] + 1 for e in manifest["episodes"]), default=0)
    counts: dict[str, int] = {}
    for e in manifest["episodes"]:
        counts[e["task"]] = counts.get(e["task"], 0) + 1
    k_shard, n_shards = shard
    if not 0 <= k_shard < n_shards:
        raise ValueError(f"shard must be (k, n) with 0 <= k < n, got {shard}")
    todo = [c for c in range(k_shard, chains, n_shards) if c not in done]
    embed = _Embedder(language)
    failed = 0
    options = dict(env_options or {})
    if options.get("segmentation") == "on_demand":  # the recorder reads seg_static at every frame
        options["segmentation"] = True
    env = registry.create("env", env_name, scene=scene, render=True, **options)
    bar = tqdm(total=len(todo), desc=f"record {split} chains", unit="chain", disable=None if progress else True)
    try:
        for c in todo:
            state, sequence = pairs[c]
            segments, ep_seed, failures = first_success(
                functools.partial(record_chain, env, sequence, state, noise=noise),
                [int(np.random.SeedSequence([seed, sum(map(ord, split)), ord(scene[0]), c, attempt, 99]).generate_state(1)[0])
                 for attempt in range(max_attempts)],
                f"the expert failed chain {c} ({', '.join(sequence)}) in scene {scene} {max_attempts} times; lower --noise")
            failed += failures
            for position, (task, frames) in enumerate(zip(sequence, segments)):
                for i, fr in enumerate(frames):
                    calvin_format.write_frame(split_dir, next_frame + i, fr)
                k = counts.get(task, 0)
                counts[task] = k + 1
                manifest["episodes"].append({
                    "scene": scene, "task": task, "rep": k, "chain": c, "position": position, "seed": ep_seed,
                    "start": next_frame, "end": next_frame + len(frames) - 1, "ann_start": next_frame,
                    "instruction": _paraphrase(seed, split, task, k),
                })
                next_frame += len(frames)
            _write_index(split_dir, manifest, embed, env.entity_names)
            bar.update(1)
        if not todo:
            _write_index(split_dir, manifest, embed, env.entity_names)
    finally:
        bar.close()
        env.close()
    return {"split": split, "episodes": len(manifest["episodes"]), "chains": len(done) + len(todo), "frames": next_frame,
            "failed_attempts": failed, "path": str(split_dir)}
