"""Helpers shared by the benchmarks: thread limits, timing, a random-weight small MAE and a rendered playtable clip.

Everything here is built locally (no downloads): the MAE has `visaflow encode pretrain-mae`'s SMALL_CONFIG
architecture with random weights (speed does not depend on the weights), and clips are rendered from the
pybullet playtable while the scripted expert works, so frames and entity segmentation look like real data.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core.datasets.calvin_tasks import VALIDATION_INSTRUCTION

#: Folder for benchmark scratch data (deleted at interpreter exit).
_SCRATCH = tempfile.TemporaryDirectory(prefix="visaflow_bench_")
SCRATCH = Path(_SCRATCH.name)
INSTRUCTION = VALIDATION_INSTRUCTION["open_drawer"]
_clips: dict[tuple[int, int, int], dict[str, Any]] = {}
_cache: dict[str, Any] = {}


@contextlib.contextmanager
def threads(n: int, cores: set[int] | None = None):
    """Limit torch and OpenCV to `n` threads (and pin this process to `cores` if given) inside the block."""
    import cv2
    import torch

    before = torch.get_num_threads(), cv2.getNumThreads()
    affinity = os.sched_getaffinity(0) if cores is not None and hasattr(os, "sched_setaffinity") else None
    torch.set_num_threads(n)
    cv2.setNumThreads(n)
    if affinity is not None:
        os.sched_setaffinity(0, cores)
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])
        if affinity is not None:
            os.sched_setaffinity(0, affinity)


def alternate(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    """Best seconds per named fn, calling them in turn `repeats` times so machine load hits both sides alike."""
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def small_mae(root: Path | None = None, seed: int = 0) -> Path:
    """A random-weight ViTMAEForPreTraining of pretrain-mae's SMALL_CONFIG (128 px, 65 tokens x 192) saved as
    `pretrain-mae` saves it -> the folder (load with registry.create("encoder", "mae", weights=folder))."""
    import torch
    from transformers import ViTImageProcessor, ViTMAEConfig, ViTMAEForPreTraining
    from visaflow_encode.encoders import IMAGENET_MEAN, IMAGENET_STD
    from visaflow_encode.pretrain_mae import SMALL_CONFIG

    out = Path(root) if root is not None else SCRATCH / "mae-small"
    if (out / "config.json").is_file():
        return out
    torch.manual_seed(seed)
    cfg = ViTMAEConfig(**SMALL_CONFIG)
    ViTMAEForPreTraining(cfg).save_pretrained(out)
    ViTImageProcessor(size={"height": cfg.image_size, "width": cfg.image_size}, image_mean=list(IMAGENET_MEAN),
                      image_std=list(IMAGENET_STD)).save_pretrained(out)
    return out


def playtable_clip(num_frames: int = 32, seed: int = 0, static_size: int = 200) -> dict[str, Any]:
    """Expert rollout on the playtable (scene D, `INSTRUCTION`), cached per (num_frames, seed, static_size).

    Returns rgb_static uint8 (T, S, S, 3) (S = static_size: CALVIN's 200, or the demo's 128), rgb_gripper uint8
    (T, 84, 84, 3), seg_static int16 (T, S, S), robot_obs (T, 15), scene_obs (T, 24), rel_actions (T, 7) float32,
    entity_names {id: name}.
    """
    key = (num_frames, seed, static_size)
    if key in _clips:
        return _clips[key]
    from visaflow_envs.playtable import PlaytableEnv
    from visaflow_envs.playtable.expert import ExpertPolicy

    env = PlaytableEnv(scene="D", seed=seed, static_size=static_size)
    try:
        obs, _ = env.reset(seed=seed)
        expert = ExpertPolicy(env=env, seed=seed)
        rows: dict[str, list] = {k: [] for k in ("rgb_static", "rgb_gripper", "seg_static", "robot_obs", "scene_obs", "rel_actions")}
        for _ in range(num_frames):
            action = expert.step(obs, INSTRUCTION)
            for k in ("rgb_static", "rgb_gripper", "seg_static", "robot_obs", "scene_obs"):
                rows[k].append(obs[k])
            rows["rel_actions"].append(action)
            obs, *_ = env.step(action)
        clip = {k: np.stack(v) for k, v in rows.items()}
        clip["entity_names"] = dict(env.entity_names)
    finally:
        env.close()
    _clips[key] = clip
    return clip


def language():
    """The default language encoder (`minilm`, weights shipped in a PyPI package), built once per process."""
    if "minilm" not in _cache:
        from visaflow_policy.language import create_language_encoder

        _cache["minilm"] = create_language_encoder("minilm")
    return _cache["minilm"]


def load_text() -> str:
    """'1-min load average x.xx on N cores' (context for every timing)."""
    try:
        return f"load {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    except OSError:
        return f"{os.cpu_count()} cores"
