"""Record the Franka scripted experts in CALVIN's on-disk layout (read back by visaflow_core.datasets.calvin).

Settings (the paper's real-world experiment): ``move_container`` (46 demos), ``pick_eggplant`` (54) and the
two-stage ``move_container->pick_eggplant`` (50; ``move_container+pick_eggplant`` is accepted too). One episode
per (setting, repetition): a seeded random layout of the setting (`tasks.sample_scene`), optionally the tcp moved
first by a seeded offset (not recorded, `start_noise_cm`), then the noisy expert (`FrankaExpert`, Gaussian std
`noise` on the arm's 6 dims) runs each subtask until the env's success check holds; with `pushes` > 0 the executed
action is now and then pushed off the expert's (`Pushes`: DART-style, the recorded action stays the expert's, so the
demos show the expert correcting x-y errors on the way to a grasp). The whole episode is stored
(frames 0..T, the last one showing the result with a hold action). Each subtask is one language-annotated window
(its instruction from `tasks.INSTRUCTIONS`), so a two-stage episode gives two windows, as chained CALVIN subtasks do.

Per frame (`episode_%07d.npz`): rgb_static uint8 (200,200,3), rgb_gripper uint8 (84,84,3), actions float64 (7,)
absolute tcp target (xyz m, euler rad, gripper +1/-1) = obs tcp + rel * (0.02 m, 0.05 rad), rel_actions float64
(7,) the expert's relative action (the executed one unless pushed), robot_obs (15,), scene_obs (24,), seg_static int16 (200,200) entity ids.
Split files as the playtable's (`visaflow_envs.calvin.recording`): ep_start_end_ids.npy, scene_info.npy (scene
"franka"), entities.json, lang_annotations/auto_lang_ann.npy, lang_annotations/paraphrases.json, recording.json
(the resumable manifest; rerunning skips finished demonstrations, a crash never lists a half-written one).
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from visaflow_core.datasets import calvin as calvin_format

from visaflow_envs.calvin.recording import (
    MANIFEST,
    RecordingError,
    _atomic_write,
    _Embedder,
    first_success,
    move_tcp,
    start_offset,
)
from visaflow_envs.franka.tasks import EPISODE_LENGTH, INSTRUCTIONS, SEQUENCE, SEQUENCE_NAME

FORMAT_VERSION = 1
#: demonstrations per setting in the paper (46 MoveContainer, 54 PickEggplant, 50 for the two-stage task)
PAPER_DEMOS = {"move_container": 46, "pick_eggplant": 54, SEQUENCE_NAME: 50}
SETTINGS = tuple(PAPER_DEMOS)
SCENE = "franka"


def check_setting(name: str) -> str:
    """A setting name ("a+b" spells the sequence "a->b") -> its canonical name; unknown names raise ValueError."""
    name = name.strip().replace("+", "->")
    if name not in SETTINGS:
        raise ValueError(f"unknown franka setting {name!r}; settings: {', '.join(SETTINGS)} "
                         f"(the sequence may be written {SEQUENCE[0]}+{SEQUENCE[1]})")
    return name


def subtasks(setting: str) -> tuple[str, ...]:
    """The subtasks a setting runs in order."""
    return SEQUENCE if check_setting(setting) == SEQUENCE_NAME else (setting,)


#: expert phases in which a push may start (on the way to a grasp) and the lowest tcp height (m) for one
PUSH_PHASES, PUSH_MIN_Z = ("approach", "descend"), 0.07


class Pushes:
    """DART-style disturbances of the executed action (Laskey et al. 2017), the recorded action left the expert's.

    At each step on the way to a grasp (`PUSH_PHASES`, tcp above `PUSH_MIN_Z`) a push starts with probability
    `rate`: for `steps` steps a constant x-y offset of `magnitude` action units (uniform in its range, uniform
    direction) is added to the arm's action. Against the expert's P-gain of 0.8 that moves the tcp 1.0-2.0 cm off
    its path (the size of the policies' misses at the descent), and the demo shows the expert taking it back.
    rate 0 never draws from its generator: the recording is the one without pushes, bit for bit.
    """

    def __init__(self, rate: float, seed: int, magnitude: tuple[float, float] = (0.4, 0.8), steps: int = 4) -> None:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"pushes is a per-step probability in [0, 1], got {rate}")
        self.rate, self.magnitude, self.steps = float(rate), magnitude, int(steps)
        self.rng = np.random.default_rng([int(seed), 0x5055])
        self.left, self.offset, self.count = 0, np.zeros(2), 0

    def __call__(self, phase: str, tcp_z: float) -> np.ndarray:
        """The offset (7,) to add to this step's executed action."""
        push = np.zeros(7)
        if not self.rate:
            return push
        if self.left == 0 and phase in PUSH_PHASES and tcp_z > PUSH_MIN_Z and self.rng.random() < self.rate:
            angle = self.rng.uniform(0.0, 2 * np.pi)
            self.offset = self.rng.uniform(*self.magnitude) * np.array([np.cos(angle), np.sin(angle)])
            self.left, self.count = self.steps, self.count + 1
        if self.left > 0:
            push[:2] = self.offset
            self.left -= 1
        return push


def _frame(obs: dict, rel: np.ndarray) -> dict[str, np.ndarray]:
    from visaflow_envs.franka.env import MAX_REL_ORN, MAX_REL_POS

    rel = np.clip(np.asarray(rel, dtype=np.float64), -1.0, 1.0)
    robot_obs = np.asarray(obs["robot_obs"], dtype=np.float64)
    euler = (robot_obs[3:6] + rel[3:6] * MAX_REL_ORN + np.pi) % (2 * np.pi) - np.pi
    absolute = np.concatenate([robot_obs[:3] + rel[:3] * MAX_REL_POS, euler, [1.0 if rel[6] >= 0 else -1.0]])
    return {
        "rgb_static": obs["rgb_static"], "rgb_gripper": obs["rgb_gripper"], "actions": absolute, "rel_actions": rel,
        "robot_obs": robot_obs, "scene_obs": np.asarray(obs["scene_obs"], dtype=np.float64),
        "seg_static": np.asarray(obs["seg_static"], dtype=np.int16),
    }


def record_episode(env, setting: str, seed: int, noise: float, start_noise_cm: float = 0.0,
                   horizon: int = EPISODE_LENGTH, pushes: float = 0.0
                   ) -> tuple[list[dict], list[tuple[str, int, int]]] | None:
    """One demonstration of `setting` -> (frames, [(subtask, first frame, last frame)]), None if a subtask failed.

    pushes: `Pushes`' per-step rate (0: none)."""
    from visaflow_envs.franka.expert import FrankaExpert

    rng = np.random.default_rng(seed)
    names = subtasks(setting)
    obs, _ = env.reset(seed=seed, task=setting)
    if start_noise_cm > 0:
        obs, _ = move_tcp(env, obs, start_offset(rng, start_noise_cm))
    expert = FrankaExpert(noise=noise, seed=seed)
    push = Pushes(pushes, seed)
    frames: list[dict] = []
    windows = []
    for task in names:
        env.begin_subtask(task)
        expert.reset()
        first = len(frames)
        for _ in range(horizon):
            action = expert.step(obs, INSTRUCTIONS[task])
            frames.append(_frame(obs, action))
            offset = push(expert.phase, float(obs["robot_obs"][2]))
            obs, _, done, _, _ = env.step(np.clip(action + offset, -1.0, 1.0).astype(np.float32))
            if done:
                break
        else:
            return None
        windows.append((task, first, len(frames) - 1))
    hold = np.zeros(7)
    hold[6] = frames[-1]["rel_actions"][6]
    frames.append(_frame(obs, hold))
    task, first, _ = windows[-1]
    windows[-1] = (task, first, len(frames) - 1)
    return frames, windows


def _episode_seed(seed: int, split: str, setting: str, rep: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, sum(map(ord, split)), SETTINGS.index(setting), rep, attempt])
               .generate_state(1)[0])


def _write_index(split_dir: Path, manifest: dict, embed: _Embedder, entity_names: dict[int, str]) -> None:
    episodes = manifest["episodes"]
    windows = [w for e in episodes for w in e["windows"]]
    calvin_format.write_episode_ids(split_dir, [[e["start"], e["end"]] for e in episodes])
    calvin_format.write_scene_info(split_dir, [(SCENE, e["start"], e["end"]) for e in episodes])
    anns = [w["instruction"] for w in windows]
    calvin_format.write_language_annotations(
        split_dir, anns, [w["task"] for w in windows],
        embed(anns) if anns else np.zeros((0, 1, 384), np.float32), [(w["start"], w["end"]) for w in windows])
    calvin_format.write_paraphrases(split_dir, {t: [INSTRUCTIONS[t]] for t in dict.fromkeys(w["task"] for w in windows)})
    calvin_format.write_entity_names(split_dir, entity_names)
    _atomic_write(split_dir / MANIFEST, lambda p: p.write_text(json.dumps(manifest, indent=1)))


def record_franka(
    out: str | os.PathLike,
    settings: Sequence[str] | Mapping[str, int] = SETTINGS,
    per_task: int | None = None,
    split: str = "training",
    seed: int = 0,
    noise: float = 0.05,
    start_noise_cm: float = 0.0,
    pushes: float = 0.0,
    language: str | None = "minilm",
    max_attempts: int = 6,
    progress: bool = True,
) -> dict:
    """Record demonstrations of each setting into `out/<split>/` (resumable).

    settings: names (then `per_task` each, default the paper's count `PAPER_DEMOS`) or {setting: count}.
    pushes: the per-step rate of DART-style pushes (`Pushes`; 0: the expert's own path).
    Returns {"split", "episodes", "windows", "frames", "failed_attempts", "path"}.
    """
    from tqdm.auto import tqdm

    from visaflow_envs.franka.env import ENTITY_NAMES, FrankaEnv

    if isinstance(settings, Mapping):
        counts = {check_setting(s): int(k) for s, k in settings.items()}
    else:
        counts = {check_setting(s): int(per_task) if per_task is not None else PAPER_DEMOS[check_setting(s)]
                  for s in settings}
    if not counts or min(counts.values()) < 1:
        raise ValueError(f"need at least one setting with >= 1 demonstration, got {counts}")
    split_dir = Path(out) / split
    split_dir.mkdir(parents=True, exist_ok=True)
    manifest_path = split_dir / MANIFEST
    manifest = (json.loads(manifest_path.read_text()) if manifest_path.is_file()
                else {"version": FORMAT_VERSION, "env": "franka", "noise": noise, "start_noise_cm": start_noise_cm,
                      "pushes": pushes, "episodes": []})
    held = (manifest.get("noise"), manifest.get("start_noise_cm"), manifest.get("pushes", 0.0))
    if manifest.get("env") != "franka" or held != (noise, start_noise_cm, pushes):
        raise RecordingError(f"{split_dir} holds another recording (env {manifest.get('env')!r}, noise {held[0]}, "
                             f"start noise {held[1]} cm, pushes {held[2]}); use another --out")
    done = {(e["setting"], e["rep"]) for e in manifest["episodes"]}
    next_frame = max((e["end"] + 1 for e in manifest["episodes"]), default=0)
    todo = [(s, k) for s, n in counts.items() for k in range(n) if (s, k) not in done]
    embed = _Embedder(language)
    failed = 0
    env = FrankaEnv(render=True)
    bar = tqdm(total=len(todo), desc=f"record franka {split}", unit="demo", disable=None if progress else True)
    try:
        for setting, rep in todo:
            (frames, windows), ep_seed, failures = first_success(
                functools.partial(record_episode, env, setting, noise=noise, start_noise_cm=start_noise_cm, pushes=pushes),
                [_episode_seed(seed, split, setting, rep, attempt) for attempt in range(max_attempts)],
                f"the expert failed {setting} {max_attempts} times (rep {rep}); lower --noise")
            failed += failures
            for i, fr in enumerate(frames):
                calvin_format.write_frame(split_dir, next_frame + i, fr)
            manifest["episodes"].append({
                "setting": setting, "rep": rep, "seed": ep_seed, "start": next_frame, "end": next_frame + len(frames) - 1,
                "windows": [{"task": t, "start": next_frame + a, "end": next_frame + b, "instruction": INSTRUCTIONS[t]}
                            for t, a, b in windows],
            })
            next_frame += len(frames)
            _write_index(split_dir, manifest, embed, ENTITY_NAMES)
            bar.update(1)
        if not todo:
            _write_index(split_dir, manifest, embed, ENTITY_NAMES)
    finally:
        bar.close()
        env.close()
    return {"split": split, "episodes": len(manifest["episodes"]),
            "windows": sum(len(e["windows"]) for e in manifest["episodes"]), "frames": next_frame,
            "failed_attempts": failed, "path": str(split_dir)}
