"""History windows over feature stores for stage 1 (video) and stage 2 (robot) training.

A sample is the window of `history` steps ending at step t of one clip (left-padded with `valid=False`
before the clip starts, as the closed-loop agent sees it); every valid step of the window is supervised:

- z (h, z_tokens, z_dim) inputs, obs_target (h, fwd_n, obs_targets, z_dim) = pooled z_{p+1..p+n} with
  obs_mask (h, fwd_n) false past the clip's end, obs_current (h, obs_targets, z_dim) = pooled z_p (the
  copy-current-z baseline of [OBS]);
- with config.flow_tokens: flow (h, flow_slots, config.flow_features) = `geometry.flow_geometry` of the stored tracks;
- with config.flow_forecast = K: flow_target (h, fwd_n, flow_slots, 2) = each entity's centroid at p + jK minus at p
  (`geometry.flow_centroids`, x FLOW_FORECAST_SCALE) with flow_mask (h, fwd_n, flow_slots), false past the clip's
  end and where the entity has no visible point at either step (zero motion is the baseline);
- with config.goal_token: goal (z_tokens, z_dim) = z of the clip's last frame (GR-MG's goal image at training);
- stage 2 with config.gripper_stream: z_gripper (h, z_tokens, z_dim) of the gripper camera;
- stage 2 only: state (h, 10) = `geometry.state_features` (tcp xyz, sin/cos euler, gripper action);
  actions (h, chunk, 7) = a_{p..p+k-1} in the end-effector frame (GR-MG; see geometry.py) with action_mask (h, chunk);
  progress (h,) = p / (T - 1), GR-MG's (t - start) / (end - start) over the annotated clip.
"""

from __future__ import annotations

import math
import os
from collections import Counter, OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from visaflow_policy.configuration import VisaFlowConfig
from visaflow_policy.geometry import (
    FLOW_FORECAST_SCALE,
    flow_centroids,
    flow_geometry,
    state_features,
    world_relative_to_absolute,
    world_to_ee_actions,
)
from visaflow_policy.modeling import pool_obs_targets

STAGES = ("pretrain", "finetune")


def open_stores(store_dirs: str | os.PathLike | Sequence[str | os.PathLike]):
    """One or several feature-store folders -> list of visaflow_core FeatureStore."""
    from visaflow_core.featurestore import FeatureStore

    if isinstance(store_dirs, (str, os.PathLike)):
        store_dirs = [store_dirs]
    stores = [FeatureStore(Path(d)) for d in store_dirs]
    if not stores:
        raise ValueError("no feature store given: pass one or more folders written by `visaflow extract`")
    return stores


def z_shape(stores) -> tuple[int, int]:
    """(n_tokens, D) shared by every store (meta n_tokens + D or dim, else the first clip); errors on a mismatch."""
    shapes = {}
    for store in stores:
        if not len(store):
            raise ValueError(f"feature store {store.root} holds no clips")
        meta = store.meta
        dim = meta.get("D", meta.get("dim"))
        if meta.get("n_tokens") and dim:
            shapes[str(store.root)] = (int(meta["n_tokens"]), int(dim))
        else:
            z = store.load(store.clip_ids[0], keys=["z"])["z"]
            shapes[str(store.root)] = tuple(int(s) for s in z.shape[1:])
    if len(set(shapes.values())) != 1:
        raise ValueError(f"feature stores disagree on z shape (n_tokens, D): {shapes}; extract them with the same encoder")
    return next(iter(shapes.values()))


def collect_clips(stores, stage: str, per_task: int | None = None, domain: str | None = None,
                  gripper: bool = False) -> list[tuple[Any, str, dict]]:
    """(store, clip id, info) of every usable clip: `domain` filter, the first `per_task` clips of each task;
    gripper: stage-2 clips must hold z_gripper."""
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    clips: list[tuple[Any, str, dict]] = []
    counts: dict[str, int] = {}
    for store in stores:
        for cid in store.clip_ids:
            info = store.info(cid)
            if domain is not None and info.get("domain") != domain:
                continue
            task = clip_task(info)
            if per_task is not None and counts.get(task, 0) >= per_task:
                continue
            if int(info["length"]) < 2:
                continue
            if not info.get("instruction"):
                raise ValueError(f"clip {cid!r} in {store.root} has no instruction in its info")
            if stage == "finetune":
                keys = set(info.get("keys", []))
                if "robot_obs" not in keys or not ({"actions", "rel_actions"} & keys):
                    raise ValueError(
                        f"clip {cid!r} in {store.root} has no robot_obs and actions/rel_actions (keys: "
                        f"{sorted(keys)}); stage 2 needs robot features; use stage 1 for videos"
                    )
                if gripper and "z_gripper" not in keys:
                    raise ValueError(f"clip {cid!r} in {store.root} has no z_gripper; extract the robot clips with "
                                     f"the gripper stream on (flow.gripper=true) or train without it")
            counts[task] = counts.get(task, 0) + 1
            clips.append((store, cid, info))
    if not clips:
        raise ValueError(f"no usable clips (domain={domain!r}, per_task={per_task}) in "
                         f"{', '.join(str(s.root) for s in stores)}")
    return clips


def clip_task(info: dict) -> str:
    """The task a clip belongs to (its label when it has no task name)."""
    return str(info.get("task") or info.get("instruction"))


def split_holdout(clips: list, fraction: float, min_clips: int = 10) -> tuple[list, list]:
    """(train, held out): the last ceil(fraction * n) clips of each task with n >= min_clips are held out.

    Tasks with fewer clips keep all of them for training (a few demos cannot spare one); store order is
    recording order, so the held-out clips are the task's last demos.
    """
    by_task: dict[str, list[int]] = {}
    for i, (_, _, info) in enumerate(clips):
        by_task.setdefault(clip_task(info), []).append(i)
    held = set()
    for members in by_task.values():
        if fraction > 0 and len(members) >= min_clips:
            held.update(members[-max(1, math.ceil(fraction * len(members))):])
    return [c for i, c in enumerate(clips) if i not in held], [c for i, c in enumerate(clips) if i in held]


def clips_past(clips: list, first: int) -> list:
    """The clips past each task's first `first`, in store order: the demos a `per_task=first` run never trained on."""
    counts: dict[str, int] = {}
    kept = []
    for clip in clips:
        task = clip_task(clip[2])
        counts[task] = counts.get(task, 0) + 1
        if counts[task] > first:
            kept.append(clip)
    return kept


#: the clips a WindowDataset keeps decoded (LRU, per process): a byte budget, so short and long clips both fit
CACHE_BYTES = 2 << 30


def _nbytes(data: dict[str, torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in data.values())


class WindowDataset(torch.utils.data.Dataset):
    """Windows over `clips` (from `collect_clips`) for `stage` ("pretrain": [OBS] only; "finetune": all targets).

    Language: each clip's paraphrases (info["instructions"], else its own instruction) are embedded once
    by `language` (encode(list[str]) -> (B, D)); with `sample_language` each window draws one of them
    (torch's RNG), else it uses the clip's own instruction.
    """

    def __init__(self, clips: list[tuple[Any, str, dict]], config: VisaFlowConfig, language, stage: str,
                 window_stride: int = 1, cache_bytes: int = CACHE_BYTES, sample_language: bool = False):
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        if window_stride < 1:
            raise ValueError(f"window_stride must be >= 1, got {window_stride}")
        if not clips:
            raise ValueError("WindowDataset needs at least one clip")
        self.config, self.stage, self.cache_bytes = config, stage, int(cache_bytes)
        self.clips, self.sample_language = list(clips), sample_language
        self.tasks = dict(Counter(clip_task(info) for _, _, info in self.clips))
        self.paraphrases = [sorted({info["instruction"], *info.get("instructions", [])}) for _, _, info in self.clips]
        texts = sorted({t for group in self.paraphrases for t in group})
        embeddings = np.asarray(language.encode(texts), dtype=np.float32)
        if embeddings.shape != (len(texts), config.lang_dim):
            raise ValueError(f"language encoder gave {embeddings.shape}, the model expects (B, {config.lang_dim})")
        self.lang = {text: torch.from_numpy(e) for text, e in zip(texts, embeddings)}
        self.index = [(c, t) for c, (_, _, info) in enumerate(self.clips)
                      for t in range(0, int(info["length"]), window_stride)]
        self._cache: OrderedDict[int, dict[str, torch.Tensor]] = OrderedDict()
        self._cached_bytes = 0

    def __len__(self) -> int:
        return len(self.index)

    @staticmethod
    def _robot_keys(info: dict) -> list[str]:
        return ["robot_obs", "actions" if "actions" in info["keys"] else "rel_actions"]

    @staticmethod
    def _ee_actions(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, torch.Tensor]:
        """Stored robot arrays -> robot_obs float64 (T, 15), EE-frame actions (T, 7) (see geometry.py)."""
        robot_obs = np.asarray(arrays["robot_obs"], np.float64)
        absolute = arrays["actions"] if "actions" in arrays else world_relative_to_absolute(robot_obs, arrays["rel_actions"])
        return robot_obs, torch.from_numpy(world_to_ee_actions(robot_obs, absolute))

    def clip_actions(self, c: int) -> torch.Tensor:
        """EE-frame actions (T, 7) of clip c, read without its z (for statistics over every clip)."""
        if c in self._cache:
            return self._cache[c]["actions"]
        store, cid, info = self.clips[c]
        return self._ee_actions(store.load(cid, keys=self._robot_keys(info)))[1]

    def clip_states(self, c: int) -> np.ndarray:
        """`geometry.state_features` (T, state_dim) of clip c, read without its z."""
        store, cid, _ = self.clips[c]
        return state_features(np.asarray(store.load(cid, keys=["robot_obs"])["robot_obs"], np.float64))

    def clip_flow(self, c: int) -> np.ndarray:
        """The flow token's features (T, flow_slots, flow_features) of clip c, read without its z."""
        store, cid, info = self.clips[c]
        return self._flow(store.load(cid, keys=["points", "visible"]), store, cid, info)

    def _flow(self, arrays: dict, store: Any, cid: str, info: dict, centroids: bool = False) -> np.ndarray:
        """The flow token's features of a clip, or with `centroids` the flow forecast's `geometry.flow_centroids`."""
        cfg = self.config
        if "frame_size" not in info:
            raise ValueError(f"clip {cid!r} in {store.root} has no frame_size in its info; re-extract it with this "
                             f"version of visaflow-encode to train with flow_tokens or flow_forecast")
        if centroids:
            return flow_centroids(arrays["points"], arrays["visible"], info["points_per_entity"], info["frame_size"],
                                  cfg.flow_slots)
        return flow_geometry(arrays["points"], arrays["visible"], info["points_per_entity"], info["frame_size"],
                             cfg.flow_slots, cfg.flow_correlation, cfg.flow_axis)

    def _clip(self, c: int) -> dict[str, torch.Tensor]:
        if c in self._cache:
            self._cache.move_to_end(c)
            return self._cache[c]
        store, cid, info = self.clips[c]
        gripper = self.stage == "finetune" and self.config.gripper_stream
        keys = (["z"] + (self._robot_keys(info) if self.stage == "finetune" else []) + (["z_gripper"] if gripper else [])
                + (["points", "visible"] if self.config.flow_tokens or self.config.flow_forecast else []))
        arrays = store.load(cid, keys=keys)
        z = torch.from_numpy(np.ascontiguousarray(arrays["z"], dtype=np.float32))
        cfg = self.config
        if z.shape[1:] != (cfg.z_tokens, cfg.z_dim):
            raise ValueError(f"clip {cid!r}: z is {tuple(z.shape)}, the model expects (T, {cfg.z_tokens}, {cfg.z_dim})")
        data = {"z": z, "target": pool_obs_targets(z, cfg)}
        if gripper:
            data["z_gripper"] = torch.from_numpy(np.ascontiguousarray(arrays["z_gripper"], dtype=np.float32))
        if cfg.flow_tokens:
            data["flow"] = torch.from_numpy(self._flow(arrays, store, cid, info))
        if cfg.flow_forecast:
            data["centroids"] = torch.from_numpy(self._flow(arrays, store, cid, info, centroids=True))
        if self.stage == "finetune":
            robot_obs, data["actions"] = self._ee_actions(arrays)
            data["state"] = torch.from_numpy(state_features(robot_obs))
        self._cache[c] = data
        self._cached_bytes += _nbytes(data)
        while self._cached_bytes > self.cache_bytes and len(self._cache) > 1:
            self._cached_bytes -= _nbytes(self._cache.popitem(last=False)[1])
        return data

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        c, t = self.index[i]
        data = self._clip(c)
        cfg = self.config
        length = data["z"].shape[0]
        pos = torch.arange(t - cfg.history + 1, t + 1)
        valid = pos >= 0
        p = pos.clamp_min(0)
        future = p[:, None] + torch.arange(1, cfg.fwd_n + 1)[None]
        if self.sample_language:
            group = self.paraphrases[c]
            text = group[int(torch.randint(len(group), ()))]
        else:
            text = self.clips[c][2]["instruction"]
        item = {
            "z": data["z"][p] * valid[:, None, None],
            "lang": self.lang[text],
            "obs_current": data["target"][p],
            "valid": valid,
            "obs_target": data["target"][future.clamp_max(length - 1)],
            "obs_mask": valid[:, None] & (future < length),
        }
        if "flow" in data:
            item["flow"] = data["flow"][p] * valid[:, None, None]
        if "centroids" in data:
            ahead = p[:, None] + cfg.flow_forecast * torch.arange(1, cfg.fwd_n + 1)[None]
            now, then = data["centroids"][p][:, None], data["centroids"][ahead.clamp_max(length - 1)]
            item["flow_target"] = (then[..., 1:] - now[..., 1:]) * FLOW_FORECAST_SCALE
            item["flow_mask"] = ((valid[:, None] & (ahead < length))[..., None] & (now[..., 0] > 0) & (then[..., 0] > 0))
        if cfg.goal_token:
            item["goal"] = data["z"][length - 1]
        if self.stage == "finetune":
            steps = p[:, None] + torch.arange(cfg.chunk)[None]
            item["state"] = data["state"][p] * valid[:, None]
            if "z_gripper" in data:
                item["z_gripper"] = data["z_gripper"][p] * valid[:, None, None]
            item["actions"] = data["actions"][steps.clamp_max(length - 1)]
            item["action_mask"] = valid[:, None] & (steps < length)
            item["progress"] = p.float() / (length - 1)
        return item
