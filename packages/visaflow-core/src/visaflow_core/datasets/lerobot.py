"""CALVIN-layout demonstrations <-> LeRobotDataset v3.0 (parquet + MP4 + meta/), with pyarrow and PyAV.

Layout written (LeRobot's `lerobot/datasets/utils.py`, codebase_version "v3.0")::

    meta/info.json                       fps, features, totals, splits, data_path / video_path templates
    meta/stats.json                      per feature min / max / mean / std / count / q01..q99 (videos per channel, in [0, 1])
    meta/tasks.parquet                   task strings (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, its data / video files and ranges, stats/*
    data/chunk-000/file-000.parquet      one row per frame: the non-video features, timestamp, frame_index, episode_index,
                                         index, task_index
    videos/<key>/chunk-000/file-000.mp4  the episodes of one camera one after another
    meta/calvin/                         the CALVIN split's own files (ep_start_end_ids.npy, lang_annotations/, ...) verbatim

Files roll over at LeRobot's sizes (100 MB of data, 200 MB of video, 1000 files a chunk). Per-frame keys:
`rgb_static`, `rgb_gripper` (any uint8 (H, W, 3) `rgb_*`) -> `observation.images.<key>` videos; `robot_obs` ->
`observation.state`; `scene_obs` -> `observation.environment_state`; `rel_actions` -> `action`; every other array
(`actions`, `seg_static`, depth, ...) -> `calvin.<key>` in the parquet, exact and outside LeRobot's policy inputs
(it takes only observation.* and action* keys). Stats cover the vectors and videos (not the per-pixel calvin.* maps).
A frame's task is the instruction of the first language window that covers it ('' outside every window: CALVIN's
unannotated play). Videos: H.264 yuv444p at crf 0 with a keyframe every 2 frames (LeRobot's g=2): lossless in
YUV, so decoded images differ from the originals only by the RGB <-> YUV rounding (a few levels).

`import_lerobot` reads a v3.0 dataset back into CALVIN's layout: arrays from the parquet exactly, images from the
MP4s, and the CALVIN side files from meta/calvin when their episodes match; without them (a dataset made
elsewhere) frame ids count from 0 and each run of one task within an episode becomes a language window.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from visaflow_core.datasets.calvin import CalvinDataset, CalvinDatasetError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + FILE_PATTERN + ".mp4"
EPISODES_PATH = "meta/episodes/" + FILE_PATTERN + ".parquet"
#: the split's own files, carried verbatim
SIDECAR = "meta/calvin"
#: npz key -> LeRobot feature (the rest become calvin.<key>; rgb_* images observation.images.<key>)
RENAMES = {"robot_obs": "observation.state", "scene_obs": "observation.environment_state", "rel_actions": "action"}
#: per-dimension names of CALVIN's vectors
NAMES = {
    "robot_obs": ["tcp_x", "tcp_y", "tcp_z", "tcp_roll", "tcp_pitch", "tcp_yaw", "gripper_width",
                  *[f"joint_{i}" for i in range(1, 8)], "gripper_action"],
    "scene_obs": ["slider", "drawer", "button", "switch", "lightbulb", "led",
                  *[f"{c}_block_{a}" for c in ("red", "blue", "pink") for a in ("x", "y", "z", "roll", "pitch", "yaw")]],
    "rel_actions": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"],
    "actions": ["tcp_x", "tcp_y", "tcp_z", "tcp_roll", "tcp_pitch", "tcp_yaw", "gripper"],
}
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                    "task_index": "int64"}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
VIDEO_CODEC, VIDEO_PIX_FMT, VIDEO_OPTIONS = "libx264", "yuv444p", {"crf": "0", "g": "2"}


def _is_video(key: str, value: np.ndarray) -> bool:
    return key.startswith("rgb_") and value.dtype == np.uint8 and value.ndim == 3 and value.shape[-1] == 3


def _feature_name(key: str, value: np.ndarray) -> str:
    return f"observation.images.{key}" if _is_video(key, value) else RENAMES.get(key, f"calvin.{key}")


def _npz_key(feature: str) -> str:
    """The inverse of `_feature_name` (a dataset made elsewhere keeps its other names)."""
    inverse = {v: k for k, v in RENAMES.items()}
    if feature in inverse:
        return inverse[feature]
    for prefix in ("observation.images.", "calvin.", "observation."):
        if feature.startswith(prefix):
            return feature.removeprefix(prefix)
    return feature


# ---------------------------------------------------------------------------------------------- arrow
def _arrow_type(dtype: str, shape: list[int]):
    """LeRobot's feature -> the arrow type its HF features store: a scalar, a fixed-size list, nested lists."""
    import pyarrow as pa

    base = pa.from_numpy_dtype(np.dtype(dtype))
    if shape == [1]:
        return base
    if len(shape) == 1:
        return pa.list_(base, shape[0])
    for _ in shape:
        base = pa.list_(base)
    return base


def _hf_feature(dtype: str, shape: list[int]) -> dict:
    """The `datasets` (>= 4) feature JSON that LeRobot's `get_hf_features_from_features` builds."""
    if shape == [1]:
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "List"}
    return {"shape": shape, "dtype": dtype, "_type": f"Array{len(shape)}D"}


def _column(values: np.ndarray, dtype: str, shape: list[int]):
    """(T, *shape) -> an arrow array of `_arrow_type`."""
    import pyarrow as pa

    arr = np.ascontiguousarray(values, dtype=dtype).reshape(len(values), *shape)
    if shape == [1]:
        return pa.array(arr[:, 0])
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), shape[0])
    out = pa.array(arr.reshape(-1))
    for size in reversed(shape):
        out = pa.ListArray.from_arrays(pa.array(np.arange(0, len(out) + 1, size, dtype=np.int32)), out)
    return out


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """tasks.parquet as pandas writes `DataFrame({"task_index": ...}, index=tasks)` (LeRobot reads it with pandas)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "__index_level_0__": pa.array(tasks)})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def _read_tasks(path: Path) -> list[str]:
    """task strings in task_index order (the pandas index, or a `task` column)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    index = [c for c in meta.get("index_columns", []) if isinstance(c, str)]
    column = index[0] if index else "task"
    order = np.argsort(table.column("task_index").to_numpy())
    return [str(table.column(column)[int(i)]) for i in order]


# ---------------------------------------------------------------------------------------------- stats
def _stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature stats over axis 0 of (N, D) (images: (N, 3) in [0, 1]): min, max, mean, std, count, q*."""
    values = values.astype(np.float64)
    out = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
           "count": np.array([len(values)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(values, q, axis=0)
    return out


def _image_sample(n: int) -> np.ndarray:
    """Frame indices LeRobot samples for image stats (`compute_stats.sample_indices`)."""
    k = n if n < 100 else max(100, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def _episode_stats(arrays: dict[str, np.ndarray], features: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for name, ft in features.items():
        if ft["dtype"] == "video":
            sample = _image_sample(len(arrays[name]))
            per_channel = _stats(arrays[name][sample].reshape(-1, 3) / 255.0)
            per_channel["count"] = np.array([len(sample)])
            out[name] = {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in per_channel.items()}
        elif len(ft["shape"]) == 1:
            out[name] = _stats(arrays[name].reshape(len(arrays[name]), -1))
    return out


def _aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's `aggregate_feature_stats`: count-weighted means, pooled variance, quantiles weighted by count."""
    counts = np.array([s["count"][0] for s in stats], dtype=np.float64)
    w = counts.reshape(-1, *[1] * stats[0]["mean"].ndim)
    means = np.stack([s["mean"] for s in stats])
    mean = (means * w).sum(0) / counts.sum()
    var = ((np.stack([s["std"] for s in stats]) ** 2 + (means - mean) ** 2) * w).sum(0) / counts.sum()
    out = {"min": np.stack([s["min"] for s in stats]).min(0), "max": np.stack([s["max"] for s in stats]).max(0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(counts.sum())])}
    for key in (k for k in stats[0] if k.startswith("q")):
        out[key] = (np.stack([s[key] for s in stats]) * w).sum(0) / counts.sum()
    return out


# ---------------------------------------------------------------------------------------------- files
class _Rolling:
    """chunk / file indices of one file series (LeRobot's `update_chunk_file_indices`), moved on once the
    current file has reached `limit_mb` on disk."""

    def __init__(self, root: Path, template: str, limit_mb: float, **keys):
        self.root, self.template, self.keys = root, template, keys
        self.limit, self.chunk, self.file = limit_mb * 1024**2, 0, 0

    def path(self) -> Path:
        path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file, **self.keys)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def full(self) -> bool:
        """True (and the next file chosen) when the current file has reached the limit."""
        if self.path().stat().st_size < self.limit:
            return False
        self.chunk, self.file = (self.chunk + 1, 0) if self.file == CHUNKS_SIZE - 1 else (self.chunk, self.file + 1)
        return True


class _VideoFile:
    """One MP4 of a camera: episodes appended as one stream at `fps`; frame k has pts k / fps."""

    def __init__(self, path: Path, fps: int, height: int, width: int):
        import av

        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(VIDEO_CODEC, rate=Fraction(fps), options=dict(VIDEO_OPTIONS))
        self.stream.pix_fmt, self.stream.height, self.stream.width = VIDEO_PIX_FMT, height, width
        self.frames = 0

    def write(self, frames: np.ndarray) -> None:
        import av

        for frame in frames:
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                self.container.mux(packet)
        self.frames += len(frames)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _video_info(fps: int, height: int, width: int) -> dict[str, Any]:
    """The `info` LeRobot's `get_video_info` gives a video feature."""
    return {"video.height": height, "video.width": width, "video.codec": "h264", "video.pix_fmt": VIDEO_PIX_FMT,
            "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}


def _frame_tasks(ds: CalvinDataset, start: int, end: int) -> list[str]:
    """Per frame of start..end: the instruction of the first (by start, then index) window covering it, else ''."""
    tasks = [""] * (end - start + 1)
    for ann in sorted(ds.annotations, key=lambda a: (a.start, a.index), reverse=True):
        lo, hi = max(ann.start, start), min(ann.end, end)
        if lo <= hi:
            tasks[lo - start: hi - start + 1] = [ann.instruction] * (hi - lo + 1)
    return tasks


# ---------------------------------------------------------------------------------------------- export
def export_lerobot(root: str | os.PathLike, out: str | os.PathLike, split: str = "training", fps: int = 30,
                   robot_type: str = "franka") -> dict[str, Any]:
    """Write the episodes of CALVIN split `root/<split>` as a LeRobotDataset v3.0 in `out` (see the module docstring).

    Returns {"episodes", "frames", "tasks", "features", "path"}.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    ds = CalvinDataset(root, split)
    if ds.episodes is None or not len(ds.episodes):
        raise CalvinDatasetError(f"{ds.split_dir} has no ep_start_end_ids.npy: LeRobot datasets are made of episodes")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty: export into a new folder")
    first = ds.load_frame(int(ds.episodes[0][0]))
    features: dict[str, dict] = {}
    keys: dict[str, dict] = {}  # npz key -> its feature and its own shape (0-d arrays become shape [1])
    for key, value in first.items():
        name = _feature_name(key, value)
        shape = list(value.shape) or [1]
        keys[key] = {"feature": name, "dtype": str(value.dtype), "shape": list(value.shape)}
        if _is_video(key, value):
            info = _video_info(fps, *value.shape[:2])
            features[name] = {"dtype": "video", "shape": shape, "names": ["height", "width", "channels"], "info": info}
        else:
            names = NAMES.get(key) if len(shape) == 1 and len(NAMES.get(key, ())) == shape[0] else None
            features[name] = {"dtype": str(value.dtype), "shape": shape, "names": names}
    features.update({k: {"dtype": d, "shape": [1], "names": None} for k, d in DEFAULT_FEATURES.items()})
    table_features = {k: ft for k, ft in features.items() if ft["dtype"] != "video"}
    schema = pa.schema([(k, _arrow_type(ft["dtype"], ft["shape"])) for k, ft in table_features.items()],
                       metadata={"huggingface": json.dumps({"info": {"features": {
                           k: _hf_feature(ft["dtype"], ft["shape"]) for k, ft in table_features.items()}}})})

    task_index: dict[str, int] = {}
    episodes, stats = [], []
    data_files = _Rolling(out, DATA_PATH, DATA_FILE_MB)
    video_files = {k: _Rolling(out, VIDEO_PATH, VIDEO_FILE_MB, video_key=k) for k, ft in features.items() if ft["dtype"] == "video"}
    writer, videos, frames_total = None, {}, 0
    try:
        for e, (start, end) in enumerate(ds.episodes.tolist()):
            frames = [ds.load_frame(f) for f in range(start, end + 1)]
            length = len(frames)
            for f, frame in zip(range(start, end + 1), frames):
                if _layout(frame) != _layout(first):
                    raise CalvinDatasetError(f"{ds.frame_path(f)} holds {_layout(frame)}; the first frame {_layout(first)}: "
                                             "every frame of an export needs the same keys, dtypes and shapes")
            arrays = {keys[k]["feature"]: np.stack([fr[k] for fr in frames]).reshape(length, *features[keys[k]["feature"]]["shape"])
                      for k in keys}
            tasks = _frame_tasks(ds, start, end)
            for t in tasks:
                task_index.setdefault(t, len(task_index))
            arrays.update(timestamp=np.arange(length, dtype=np.float32) / fps, frame_index=np.arange(length),
                          episode_index=np.full(length, e), index=frames_total + np.arange(length),
                          task_index=np.array([task_index[t] for t in tasks]))
            row: dict[str, Any] = {"episode_index": e, "tasks": sorted(set(tasks), key=tasks.index), "length": length,
                                   "data/chunk_index": data_files.chunk, "data/file_index": data_files.file,
                                   "dataset_from_index": frames_total, "dataset_to_index": frames_total + length}
            if writer is None:
                writer = pq.ParquetWriter(data_files.path(), schema, compression="snappy")
            writer.write_table(pa.table([_column(arrays[k], ft["dtype"], ft["shape"]) for k, ft in table_features.items()],
                                        schema=schema))
            if data_files.full():
                writer.close()
                writer = None
            for name, rolling in video_files.items():
                if name not in videos:
                    h, w = features[name]["shape"][:2]
                    videos[name] = _VideoFile(rolling.path(), fps, h, w)
                row.update({f"videos/{name}/chunk_index": rolling.chunk, f"videos/{name}/file_index": rolling.file,
                            f"videos/{name}/from_timestamp": videos[name].frames / fps,
                            f"videos/{name}/to_timestamp": (videos[name].frames + length) / fps})
                videos[name].write(arrays[name])
                if rolling.full():  # what the muxer has written so far
                    videos.pop(name).close()
            stats.append(_episode_stats(arrays, features))
            row.update({f"stats/{k}/{s}": v.tolist() for k, st in stats[-1].items() for s, v in st.items()})
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            episodes.append(row)
            frames_total += length
    finally:
        if writer is not None:
            writer.close()
        for video in videos.values():
            video.close()

    episodes_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), episodes_path)
    _write_tasks(out / "meta" / "tasks.parquet", list(task_index))
    aggregated = {name: {k: v.tolist() for k, v in _aggregate([s[name] for s in stats]).items()} for name in stats[0]}
    (out / "meta" / "stats.json").write_text(json.dumps(aggregated, indent=4))
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": frames_total, "total_tasks": len(task_index), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video_files else None, "features": features}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    _copy_sidecar(ds.split_dir, out / SIDECAR)
    (out / SIDECAR / "keys.json").write_text(json.dumps({"split": split, "keys": keys}, indent=1))
    return {"episodes": len(episodes), "frames": frames_total, "tasks": len(task_index), "features": sorted(features),
            "path": str(out)}


def _layout(frame: dict[str, np.ndarray]) -> dict[str, str]:
    """{key: "dtype(shape)"} of one frame's arrays."""
    return {k: f"{v.dtype}{list(v.shape)}" for k, v in sorted(frame.items())}


def _copy_sidecar(split_dir: Path, dest: Path) -> None:
    """Every file of the split but its per-frame npz, verbatim."""
    for path in sorted(split_dir.rglob("*")):
        if path.is_file() and not (path.parent == split_dir and path.name.startswith("episode_") and path.suffix == ".npz"):
            target = dest / path.relative_to(split_dir)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)


# ---------------------------------------------------------------------------------------------- import
def _video_frames(root: Path, name: str, episodes: list[dict], fps: int) -> Iterator[np.ndarray]:
    """Per episode in order: its frames (T, H, W, 3) of camera `name`, decoded sequentially from its MP4s."""
    from visaflow_core.video import iter_frames

    current, stream, position = None, None, 0
    for ep in episodes:
        path = root / VIDEO_PATH.format(video_key=name, chunk_index=ep[f"videos/{name}/chunk_index"],
                                        file_index=ep[f"videos/{name}/file_index"])
        first = round(ep[f"videos/{name}/from_timestamp"] * fps)
        if path != current or first < position:
            current, stream, position = path, iter_frames(path), 0
        for _ in range(first - position):
            next(stream)
        frames = [next(stream) for _ in range(ep["length"])]
        position = first + ep["length"]
        yield np.stack(frames)


def _derived_annotations(frame_tasks: list[list[str]], starts: list[int]) -> dict:
    """CALVIN's auto_lang_ann from per-frame tasks: one window per run of one non-empty task within an episode."""
    anns, indx = [], []
    for start, tasks in zip(starts, frame_tasks):
        run = 0
        for i in range(1, len(tasks) + 1):
            if i == len(tasks) or tasks[i] != tasks[run]:
                if tasks[run]:
                    anns.append(tasks[run])
                    indx.append((start + run, start + i - 1))
                run = i
    return {"language": {"ann": anns, "task": list(anns)}, "info": {"indx": indx, "episodes": []}}


def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, split: str = "training") -> dict[str, Any]:
    """Write LeRobotDataset v3.0 `src` into CALVIN's layout `out/<split>/` (see the module docstring).

    Returns {"episodes", "frames", "sidecar" (whether meta/calvin was used), "path"}.
    """
    import pyarrow.parquet as pq

    src, split_dir = Path(src), Path(out) / split
    info = json.loads((src / "meta" / "info.json").read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise CalvinDatasetError(f"{src} is a LeRobot {info.get('codebase_version')} dataset; this reads {CODEBASE_VERSION}")
    if split_dir.exists() and any(split_dir.iterdir()):
        raise FileExistsError(f"{split_dir} is not empty: import into a new folder")
    fps, features = int(info["fps"]), info["features"]
    episodes = sorted((row for path in sorted((src / "meta" / "episodes").glob("*/*.parquet"))
                       for row in pq.read_table(path).to_pylist()), key=lambda r: r["episode_index"])
    tasks = _read_tasks(src / "meta" / "tasks.parquet")
    sidecar = src / SIDECAR
    keys = json.loads((sidecar / "keys.json").read_text())["keys"] if (sidecar / "keys.json").is_file() else {
        _npz_key(name): {"feature": name, "dtype": "uint8" if ft["dtype"] == "video" else ft["dtype"], "shape": ft["shape"]}
        for name, ft in features.items() if name not in DEFAULT_FEATURES}
    ids_path = sidecar / "ep_start_end_ids.npy"
    lengths = [ep["length"] for ep in episodes]
    if ids_path.is_file() and [e - s + 1 for s, e in np.load(ids_path).tolist()] == lengths:
        starts = [int(s) for s, _ in np.load(ids_path).tolist()]
        use_sidecar = True
    else:
        if sidecar.is_dir():
            warnings.warn(f"{sidecar} does not match the dataset's episodes; frame ids and language windows are derived",
                          stacklevel=2)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist()
        use_sidecar = False
    split_dir.mkdir(parents=True, exist_ok=True)
    video_names = [name for name, ft in features.items() if ft["dtype"] == "video"]
    decoded = {name: _video_frames(src, name, episodes, fps) for name in video_names}
    data_cache: dict[Path, Any] = {}
    frame_tasks = []
    for ep, start in zip(episodes, starts):
        path = src / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        if path not in data_cache:
            data_cache.clear()
            data_cache[path] = pq.read_table(path)
        table = data_cache[path]
        rows = table.filter(_equals(table, "episode_index", ep["episode_index"]))
        order = np.argsort(rows.column("frame_index").to_numpy())
        arrays = {name: next(decoded[name]) for name in video_names}
        for name in table.column_names:
            if name in features and name not in DEFAULT_FEATURES:
                ft = features[name]
                arrays[name] = _to_numpy(rows.column(name), ft["dtype"], ft["shape"])[order]
        frame_tasks.append([tasks[i] for i in rows.column("task_index").to_numpy()[order]])
        for i in range(ep["length"]):
            frame = {key: arrays[k["feature"]][i].astype(k["dtype"]).reshape(k["shape"]) for key, k in keys.items()}
            np.savez_compressed(split_dir / f"episode_{start + i:07d}.npz", **frame)
    if use_sidecar:
        for path in sorted(sidecar.rglob("*")):
            if path.is_file() and path.name != "keys.json":
                target = split_dir / path.relative_to(sidecar)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(path, target)
    else:
        np.save(split_dir / "ep_start_end_ids.npy", np.array([[s, s + n - 1] for s, n in zip(starts, lengths)], dtype=np.int64))
        (split_dir / "lang_annotations").mkdir(exist_ok=True)
        np.save(split_dir / "lang_annotations" / "auto_lang_ann.npy", _derived_annotations(frame_tasks, starts),
                allow_pickle=True)
    return {"episodes": len(episodes), "frames": int(sum(lengths)), "sidecar": use_sidecar, "path": str(split_dir)}


def _equals(table, column: str, value: int):
    import pyarrow.compute as pc

    return pc.equal(table.column(column), value)


def _to_numpy(column, dtype: str, shape: list[int]) -> np.ndarray:
    """An arrow column of `_arrow_type(dtype, shape)` (or any nesting of lists) -> (T, *shape)."""
    import pyarrow as pa

    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(column)
    if isinstance(column.type, pa.ExtensionType):  # datasets' Array2D..5D: nested lists underneath
        column = column.storage
    while pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        column = column.flatten()
    return column.to_numpy(zero_copy_only=False).astype(dtype).reshape(n, *shape)
