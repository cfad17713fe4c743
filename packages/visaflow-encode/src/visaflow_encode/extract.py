"""Clips -> ViSA-Flow feature store (visaflow_core.featurestore), locally or over Ray workers.

Each stored clip holds `z` (T, n_tokens, D) in `z_dtype` (float16 by default; `FeatureStore.load`
returns float32), with the pipeline's `gripper` also `z_gripper` (T, n_tokens, D) of the unmodulated gripper
camera, `points` float32 (T, N, 2), `visible` bool (T, N), and the clip's extras (robot
data: actions (T, 7), rel_actions (T, 7), robot_obs (T, 15), scene_obs (T, 24); images such as
rgb_gripper only when asked for by name). The info
holds instruction, instructions (the task's paraphrases from clip.meta["instructions"], else
[instruction]: list[str], non-empty), task, domain, length, phrases, entities found, points per
entity, visible fraction and warnings.

Locally (`overlap=True`, the default) the next clips' grounding, tracking, Eq. 1, Eq. 2 and the encoder's
preprocessing (`FlowPipeline.prepare`) run in `prepare_threads` threads (2) while clip k is encoded, so on two cores extraction costs about max(encode, (prepare + encode) / 2) a clip
rather than their sum (OpenCV and torch release the GIL); grounding and segmentation take one lock (SAM's predictor
keeps the image it was set), and the records are the same as the serial path's. On Linux the prepare threads run at
`PREPARE_NICE` (10) above this process's nice value, so when the threads outnumber the cores the encoder, the one
stage every clip waits for, keeps its core (the extract benchmark's overhead 41 / 27 / 15 % -> 22 / 20 / 9 % in three
runs side by side).

Resumable: clips already in the store are skipped, and results are written in input order on both
engines, so a run killed at any moment and restarted ends with the same store as an uninterrupted run.

Bad clips do not stop a run: a clip of fewer than MIN_FRAMES frames (tracking needs two) or whose features
are not finite (NaN / inf in z) is not stored; it is logged as a warning and listed in the summary's
`rejected` ({"clip", "reason"}).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core import Clip
from visaflow_core.engines import prepare_local_ray

from visaflow_encode.pipeline import FlowPipeline

log = logging.getLogger(__name__)

#: Shortest clip that can be tracked.
MIN_FRAMES = 2

RESERVED = ("z", "z_gripper", "points", "visible")
Z_DTYPES = ("float16", "float32")
#: how much nicer than the encoding thread the prepare threads run (Linux, where nice values are per thread)
PREPARE_NICE = 10


def _spec_meta(spec: dict[str, Any]) -> dict[str, Any]:
    """JSON-able description of a pipeline spec (callables by qualified name, paths as strings)."""
    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if callable(v):
            return f"{getattr(v, '__module__', '?')}.{getattr(v, '__qualname__', repr(v))}"
        if isinstance(v, (str, int, float, bool)) or v is None:
            return v
        return str(v)
    return clean(spec)


def _jsonable_meta(meta: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in meta.items():
        try:
            json.dumps(v)
        except TypeError:
            continue
        out[str(k)] = v
    return out


def clip_record(pipeline: FlowPipeline, clip: Clip, z_dtype: str = "float16",
                extras: Iterable[str] | None = None, prepared: Future | None = None
                ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run the pipeline on one clip -> (arrays, info) ready for `FeatureStoreWriter.add`.

    extras: names of clip.extras to store; None stores every extra that is not an image.
    prepared: a future of `pipeline.prepare(clip)` (then only the encoder runs here).
    """
    arrays, info = pipeline(clip) if prepared is None else pipeline.finish(clip, prepared.result())
    for key in ("z", "z_gripper"):
        if key in arrays:
            arrays[key] = arrays[key].astype(z_dtype)
    if extras is None:  # every extra except images (uint8 (T, H, W, C), e.g. rgb_gripper)
        keys = [k for k, v in clip.extras.items() if not (np.asarray(v).dtype == np.uint8 and np.ndim(v) == 4)]
    else:
        keys = list(extras)
    for key in keys:
        if key in RESERVED:
            raise ValueError(f"clip {clip.clip_id}: extras key {key!r} clashes with the stored {RESERVED}")
        if key not in clip.extras:
            raise KeyError(f"clip {clip.clip_id} has no extras[{key!r}]; it has {sorted(clip.extras)}")
        arrays[key] = np.asarray(clip.extras[key])
    meta = dict(clip.meta)
    instructions = [str(t) for t in meta.pop("instructions", None) or [clip.instruction]]
    info.update(instruction=clip.instruction, instructions=instructions, task=clip.task, domain=clip.domain,
                meta=_jsonable_meta(meta))
    return arrays, info


def _nicer_thread() -> None:
    """Prepare threads' initializer: this thread's nice value + PREPARE_NICE on Linux (elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        tid = threading.get_native_id()
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + PREPARE_NICE, 19))


class _Worker:
    """One Ray actor: builds the pipeline once from its spec, then turns clips into records."""

    def __init__(self, spec: dict[str, Any], num_threads: int):
        import torch

        torch.set_num_threads(num_threads)
        self.pipeline = FlowPipeline.from_registry(**spec)

    def config(self) -> dict[str, Any]:
        return self.pipeline.config()

    def run(self, clip: Clip, z_dtype: str, extras):
        return clip_record(self.pipeline, clip, z_dtype, extras)


def extract(clips: Iterable[Clip], out: str | Path, spec: dict[str, Any] | None = None, *,
            pipeline: FlowPipeline | None = None, engine: str = "local", num_workers: int = 2, overlap: bool = True,
            prepare_threads: int = 2, address: str | None = None, clips_per_shard: int = 32, z_dtype: str = "float16",
            extras: Iterable[str] | None = None, meta: dict[str, Any] | None = None,
            progress: bool | None = None, total: int | None = None) -> dict[str, Any]:
    """Write the features of `clips` to the store at `out`; returns a summary (written, skipped, seconds, ...).

    spec: keyword arguments of `FlowPipeline.from_registry` (plugin names, options, radius, alpha, ...);
    required for engine="ray" (each worker builds its own pipeline). pipeline: a prebuilt pipeline
    for engine="local" (spec then only describes it in the store meta). overlap (local): prepare the next
    `prepare_threads` clips in threads while this one is encoded. address: a Ray cluster address (None starts a
    local Ray). progress None: a bar only on a terminal.
    """
    if engine not in ("local", "ray"):
        raise ValueError(f"engine must be 'local' or 'ray', got {engine!r}")
    if z_dtype not in Z_DTYPES:
        raise ValueError(f"z_dtype must be one of {Z_DTYPES}, got {z_dtype!r}")
    if spec is None and (pipeline is None or engine == "ray"):
        raise ValueError("pass spec= (FlowPipeline.from_registry arguments); engine='ray' needs it for its workers")
    extras = None if extras is None else list(extras)
    start = time.perf_counter()
    if engine == "local":
        pipeline = pipeline if pipeline is not None else FlowPipeline.from_registry(**spec)
        if not overlap:
            return _write(clips, out, pipeline.config(), lambda clip: clip_record(pipeline, clip, z_dtype, extras),
                          None, spec, z_dtype, meta, clips_per_shard, progress, total, start, engine)
        if prepare_threads < 1:
            raise ValueError(f"prepare_threads must be >= 1, got {prepare_threads}")
        ground_lock = threading.Lock()
        with ThreadPoolExecutor(prepare_threads, thread_name_prefix="visaflow-prepare", initializer=_nicer_thread) as pool:
            def resolve(ref):
                clip, prepared = ref
                return clip_record(pipeline, clip, z_dtype, extras, prepared)

            def compute(clip: Clip):
                return clip, pool.submit(pipeline.prepare, clip, ground_lock)

            return _write(clips, out, pipeline.config(), compute, (resolve, prepare_threads + 1), spec, z_dtype, meta,
                          clips_per_shard, progress, total, start, engine)
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    if address is None:
        prepare_local_ray()
    import ray

    started_ray = not ray.is_initialized()
    if started_ray:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False,
                 **({} if address else {"num_cpus": num_workers}))
    try:
        actor = ray.remote(num_cpus=1)(_Worker)
        workers = [actor.remote(spec, 1) for _ in range(num_workers)]
        submitted = [0]

        def submit(clip: Clip):
            submitted[0] += 1
            return workers[(submitted[0] - 1) % len(workers)].run.remote(clip, z_dtype, extras)

        return _write(clips, out, ray.get(workers[0].config.remote()), submit, (ray.get, 2 * num_workers),
                      spec, z_dtype, meta, clips_per_shard, progress, total, start, engine)
    finally:
        if started_ray:
            ray.shutdown()


def _write(clips, out, config, compute, remote, spec, z_dtype, meta, clips_per_shard, progress, total, start, engine):
    """Skip stored clips, compute the rest and add them in input order.

    compute(clip) returns a record, or a Ray reference when remote = (get, max_in_flight).
    """
    from tqdm.auto import tqdm
    from visaflow_core.featurestore import FeatureStoreWriter

    store_meta = {"pipeline": config, "spec": _spec_meta(spec or {}), "z_dtype": z_dtype,
                  "n_tokens": config.get("n_tokens"), "D": config.get("dim"),
                  "radius": config["radius"], "alpha": config["alpha"], "gripper": bool(config.get("gripper", False)),
                  **(meta or {})}
    if total is None and hasattr(clips, "__len__"):
        total = len(clips)
    summary: dict[str, Any] = {"written": 0, "skipped": 0, "warnings": 0, "rejected": [], "engine": engine}
    bar = tqdm(total=total, unit="clip", desc="extract", disable=None if progress is None else not progress)
    pending: deque = deque()  # (clip_id, record or reference) in input order, so shards match on every engine

    def reject(clip_id: str, reason: str) -> None:
        log.warning("clip %s not stored: %s", clip_id, reason)
        summary["rejected"].append({"clip": clip_id, "reason": reason})
        bar.update(1)

    def drain(writer, keep: int) -> None:
        while len(pending) > keep:
            clip_id, record = pending.popleft()
            arrays, info = remote[0](record) if remote else record
            bad = [k for k in ("z", "z_gripper") if k in arrays and not np.isfinite(arrays[k]).all()]
            if bad:
                reject(clip_id, f"non-finite values (NaN / inf) in {', '.join(bad)}")
                continue
            writer.add(clip_id, arrays, info)
            summary["written"] += 1
            summary["warnings"] += len(info.get("warnings", []))
            bar.update(1)

    with FeatureStoreWriter(out, store_meta, clips_per_shard=clips_per_shard) as writer:
        for clip in clips:
            if writer.has(clip.clip_id) or any(c == clip.clip_id for c, _ in pending):
                summary["skipped"] += 1
                bar.update(1)
                continue
            if len(clip.frames) < MIN_FRAMES:
                reject(clip.clip_id, f"{len(clip.frames)} frame(s); tracking needs at least {MIN_FRAMES}")
                continue
            pending.append((clip.clip_id, compute(clip)))
            drain(writer, remote[1] - 1 if remote else 0)
        drain(writer, 0)
    bar.close()
    summary["seconds"] = time.perf_counter() - start
    summary["stored"] = summary["written"] + summary["skipped"]
    return summary
