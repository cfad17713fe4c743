"""A sharded feature store: one safetensors file per shard plus an `index.json`, written atomically.

Layout of a store folder::

    index.json                    {"format": 1, "meta": {...}, "shards": [...], "clips": {clip_id: info}}
    shard-00000.safetensors       tensors named "<clip_id>/<key>", e.g. "ep12/z" float16 (T, n_tokens, D)

Clips are buffered and flushed `clips_per_shard` at a time: each shard is written to a temporary file
and renamed, then the index is rewritten the same way, so a process killed at any moment leaves a
store whose index names only complete shards. Reopening the writer resumes: `has(clip_id)` is true
for every indexed clip, buffered-but-unflushed clips are simply recomputed, and the shards a resumed
run writes are identical to those of an uninterrupted run when clips arrive in the same order.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

import numpy as np

FORMAT_VERSION = 1
INDEX = "index.json"


class FeatureStoreError(RuntimeError):
    """The store is missing, malformed or was written with other settings."""


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to a hidden temp file, fsync, rename over `path`; on a write error (a full disk, ...)
    remove the temp file and raise FeatureStoreError: `path` is either the old or the new file, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise FeatureStoreError(f"could not write {path} ({exc.strerror or exc}); the store keeps every clip "
                                "written before it: free the space (or fix the folder) and rerun to resume") from exc


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _read_index(root: Path) -> dict:
    path = root / INDEX
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError:
        raise FeatureStoreError(
            f"no feature store at {root} (missing {INDEX}); create one with `visaflow extract --out {root} ...`"
        ) from None
    except json.JSONDecodeError as exc:
        raise FeatureStoreError(f"{path} is not valid JSON: {exc}") from exc
    if index.get("format") != FORMAT_VERSION:
        raise FeatureStoreError(f"{path}: unsupported feature store format {index.get('format')!r}")
    return index


class FeatureStoreWriter:
    """Append clips to a store at `root`; reopening an existing store with the same `meta` resumes it."""

    def __init__(self, root: str | os.PathLike, meta: dict[str, Any], clips_per_shard: int = 32):
        if clips_per_shard < 1:
            raise ValueError("clips_per_shard must be >= 1")
        self.root = Path(root)
        self.meta = _jsonable(dict(meta))
        self.clips_per_shard = clips_per_shard
        self.root.mkdir(parents=True, exist_ok=True)
        if (self.root / INDEX).exists():
            self._index = _read_index(self.root)
            if self._index["meta"] != self.meta:
                changed = sorted(
                    k for k in set(self.meta) | set(self._index["meta"])
                    if self.meta.get(k) != self._index["meta"].get(k)
                )
                raise FeatureStoreError(
                    f"feature store {self.root} was written with other settings ({', '.join(changed)} differ); "
                    f"use a new output folder or delete this one"
                )
        else:
            self._index = {"format": FORMAT_VERSION, "meta": self.meta, "shards": [], "clips": {}}
            self._write_index()
        self._pending: list[tuple[str, dict[str, np.ndarray], dict[str, Any]]] = []

    def __len__(self) -> int:
        return len(self._index["clips"]) + len(self._pending)

    def has(self, clip_id: str) -> bool:
        """True when the clip is already stored (flushed) or waiting in the buffer."""
        return clip_id in self._index["clips"] or any(c == clip_id for c, _, _ in self._pending)

    def add(self, clip_id: str, arrays: dict[str, np.ndarray], info: dict[str, Any] | None = None) -> None:
        """Buffer one clip: arrays {key: (T, ...)} with a shared first dimension T, info JSON-able."""
        if "/" in clip_id or not clip_id:
            raise ValueError(f"clip_id must be non-empty and contain no '/', got {clip_id!r}")
        if self.has(clip_id):
            raise FeatureStoreError(f"clip {clip_id!r} is already in {self.root}")
        if not arrays:
            raise ValueError(f"clip {clip_id!r} has no arrays")
        arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
        lengths = {k: v.shape[0] if v.ndim else None for k, v in arrays.items()}
        if len(set(lengths.values())) != 1 or None in lengths.values():
            raise ValueError(f"clip {clip_id!r}: arrays must share their first dimension, got {lengths}")
        for key, value in arrays.items():
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise ValueError(f"clip {clip_id!r}: array {key!r} contains NaN or inf")
        entry = {**_jsonable(info or {}), "length": int(next(iter(lengths.values())))}
        self._pending.append((clip_id, arrays, entry))
        if len(self._pending) >= self.clips_per_shard:
            self.flush()

    def flush(self) -> None:
        """Write buffered clips as one shard, then the index."""
        if not self._pending:
            return
        from safetensors.numpy import save

        name = f"shard-{len(self._index['shards']):05d}.safetensors"
        tensors = {f"{cid}/{key}": value for cid, arrays, _ in self._pending for key, value in arrays.items()}
        _atomic_write_bytes(self.root / name, save(tensors))
        self._index["shards"].append({"file": name, "clips": [cid for cid, _, _ in self._pending]})
        for cid, arrays, entry in self._pending:
            self._index["clips"][cid] = {**entry, "shard": name, "keys": sorted(arrays)}
        self._pending = []
        self._write_index()

    def _write_index(self) -> None:
        _atomic_write_bytes(self.root / INDEX, json.dumps(self._index, indent=1, sort_keys=True).encode())

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


class FeatureStore:
    """Read a store: `clip_ids` in insertion order, `info(id)`, `load(id) -> {key: array}`, `meta`."""

    def __init__(self, root: str | os.PathLike, max_open_shards: int = 8):
        self.root = Path(root)
        index = _read_index(self.root)
        self.meta: dict[str, Any] = index["meta"]
        self._clips: dict[str, dict[str, Any]] = index["clips"]
        self.clip_ids: list[str] = [cid for shard in index["shards"] for cid in shard["clips"]]
        self._handles: OrderedDict[str, Any] = OrderedDict()
        self._max_open = max_open_shards

    def __len__(self) -> int:
        return len(self.clip_ids)

    def __contains__(self, clip_id: object) -> bool:
        return clip_id in self._clips

    def __iter__(self) -> Iterator[str]:
        return iter(self.clip_ids)

    def info(self, clip_id: str) -> dict[str, Any]:
        """The clip's info dict (instruction, task, domain, length, shard, keys, ...)."""
        try:
            return self._clips[clip_id]
        except KeyError:
            raise KeyError(f"clip {clip_id!r} is not in feature store {self.root}") from None

    def _handle(self, shard: str):
        from safetensors import safe_open

        if shard not in self._handles:
            path = self.root / shard
            if not path.exists():
                raise FeatureStoreError(f"shard {path} listed in the index is missing")
            self._handles[shard] = safe_open(str(path), framework="numpy")
            while len(self._handles) > self._max_open:
                self._handles.popitem(last=False)
        self._handles.move_to_end(shard)
        return self._handles[shard]

    def load(self, clip_id: str, keys: list[str] | None = None, upcast: bool = True) -> dict[str, np.ndarray]:
        """Arrays of one clip; float16 arrays come back as float32 unless upcast=False."""
        info = self.info(clip_id)
        handle = self._handle(info["shard"])
        out = {}
        for key in keys or info["keys"]:
            if key not in info["keys"]:
                raise KeyError(f"clip {clip_id!r} has no array {key!r}; it has {info['keys']}")
            value = handle.get_tensor(f"{clip_id}/{key}")
            out[key] = value.astype(np.float32) if upcast and value.dtype == np.float16 else value
        return out
