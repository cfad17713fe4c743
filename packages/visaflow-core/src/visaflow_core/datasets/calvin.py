"""Reader of CALVIN's on-disk layout (real task_ABC_D / debug data and visaflow's recordings).

Layout of one split folder (`root/training`, `root/validation`)::

    episode_%07d.npz               one file per frame: rgb_static uint8 (200,200,3), rgb_gripper uint8 (84,84,3),
                                   actions (7,), rel_actions (7,), robot_obs (15,), scene_obs (24,), depth_*...
                                   visaflow recordings add seg_static int16 (200,200) entity ids
    ep_start_end_ids.npy           (E, 2) first / last frame id of each recorded episode (inclusive)
    lang_annotations/auto_lang_ann.npy   pickled dict: ['language']['ann'|'task'|'emb'], ['info']['indx']
    lang_annotations/paraphrases.json    visaflow sidecar: {task: [every training paraphrase]} (optional)
    entities.json                  visaflow sidecar: entity id -> name for seg_static (optional)
    scene_info.npy                 {"calvin_scene_A": [first, last], ...} (optional, as in real CALVIN;
                                   a list of [first, last] ranges per scene is accepted too)

Annotation windows `(start, end)` are inclusive frame ids, as in CALVIN. Each Clip's
`meta["instructions"]` lists its task's paraphrases (list[str], sorted, non-empty, holding the clip's
own annotation): the sidecar's list when it has the task, else every distinct annotation of the task in
the split (real CALVIN annotates each window with a random paraphrase), so a policy can sample one per window. The split rule "first K
annotated trajectories per task" (GR-MG's `task_num`) is `select_split`; percentages are relative to
CALVIN ABC's 17870 annotations spread over 34 tasks: K = floor(17870 * percent / 100 / 34), so
5% -> 26, 10% -> 52 (34 x 52 = 1768), 50% -> 262, 100% -> every annotation.

Writers of the same layout (used by `visaflow data generate`; each index file is replaced atomically):
`write_frame`, `write_episode_ids`, `write_scene_info`, `write_language_annotations`,
`write_paraphrases`, `write_entity_names`.

`pack_calvin` converts the annotated windows to a packed format (one safetensors file per shard plus
`index.json`) that `PackedCalvinDataset` reads with memory-mapped slices; both readers return the same
windows and the same Clips.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from visaflow_core.contracts import Clip, EntitySegmentation

#: Annotated trajectories in CALVIN task_ABC_D training (the "100%" the percentages refer to).
CALVIN_ABC_ANNOTATIONS = 17870
#: Number of CALVIN tasks.
CALVIN_NUM_TASKS = 34
#: Keys of one frame that become Clip.extras (rgb_static becomes Clip.frames).
CLIP_EXTRAS = ("actions", "rel_actions", "robot_obs", "scene_obs", "rgb_gripper")
#: Keys read and packed by default (seg_static only where present).
DEFAULT_KEYS = ("rgb_static",) + CLIP_EXTRAS + ("seg_static",)
PACKED_FORMAT = "visaflow-calvin-packed"
PACKED_VERSION = 1
#: Sidecar of the language folder: {task: [every training paraphrase]}.
PARAPHRASES = "paraphrases.json"

LANG_FOLDER = "lang_annotations"


class CalvinDatasetError(ValueError):
    """A CALVIN folder is missing a file or holds something unexpected."""


@dataclass(frozen=True)
class CalvinAnnotation:
    """One language-annotated window: frames start..end inclusive, its task and instruction."""

    index: int
    start: int
    end: int
    task: str
    instruction: str
    scene: str | None = None

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def per_task_for_percent(percent: float) -> int | None:
    """Trajectories per task for a percentage of CALVIN ABC (None = all): floor(17870 * p / 100 / 34)."""
    if not 0 < percent <= 100:
        raise ValueError(f"percent must be in (0, 100], got {percent}")
    if percent == 100:
        return None
    k = int(CALVIN_ABC_ANNOTATIONS * percent / 100 / CALVIN_NUM_TASKS)
    if k < 1:
        raise ValueError(f"percent {percent} leaves no trajectory per task (needs >= {100 * CALVIN_NUM_TASKS / CALVIN_ABC_ANNOTATIONS:.2f})")
    return k


def select_split(
    annotations: Sequence[CalvinAnnotation], percent: float | None = None, per_task: int | None = None
) -> list[CalvinAnnotation]:
    """The first K annotations of each task, in annotation order (K from `per_task` or `percent`).

    With neither given every annotation is kept. K=52 (percent=10) is the 10% split of GR-MG / ViSA-Flow.
    """
    if percent is not None and per_task is not None:
        raise ValueError("give percent or per_task, not both")
    k = per_task_for_percent(percent) if percent is not None else per_task
    if k is None:
        return list(annotations)
    if k < 1:
        raise ValueError(f"per_task must be >= 1, got {k}")
    seen: Counter[str] = Counter()
    chosen = []
    for ann in annotations:
        if seen[ann.task] < k:
            chosen.append(ann)
            seen[ann.task] += 1
    return chosen


def load_language_annotations(split_dir: Path, lang_folder: str = LANG_FOLDER) -> dict:
    """The pickled auto_lang_ann dict of a split folder."""
    path = Path(split_dir) / lang_folder / "auto_lang_ann.npy"
    if not path.is_file():
        raise CalvinDatasetError(
            f"{path} not found: a CALVIN split needs {lang_folder}/auto_lang_ann.npy "
            "(real CALVIN data ships it; `visaflow data generate` writes it)"
        )
    data = np.load(path, allow_pickle=True)
    data = data.item() if isinstance(data, np.ndarray) and data.dtype == object and data.shape == () else data
    try:
        data["language"]["ann"], data["language"]["task"], data["info"]["indx"]
    except (KeyError, TypeError) as exc:
        raise CalvinDatasetError(f"{path} lacks ['language']['ann'|'task'] or ['info']['indx']: {exc}") from exc
    return data


def load_paraphrases(split_dir: Path, lang_folder: str = LANG_FOLDER) -> dict[str, list[str]]:
    """The {task: [paraphrase, ...]} sidecar of a split folder ({} when absent)."""
    path = Path(split_dir) / lang_folder / PARAPHRASES
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or not all(
        isinstance(v, list) and v and all(isinstance(x, str) for x in v) for v in data.values()
    ):
        raise CalvinDatasetError(f"{path} must map each task to a non-empty list of paraphrases (str)")
    return {str(k): list(v) for k, v in data.items()}


def task_paraphrases(annotations: Sequence[CalvinAnnotation], sidecar: dict[str, list[str]]) -> dict[str, list[str]]:
    """{task: sorted paraphrases}: the sidecar's list where it has the task, else the task's distinct annotations."""
    derived: dict[str, set[str]] = {}
    for ann in annotations:
        derived.setdefault(ann.task, set()).add(ann.instruction)
    return {task: sorted(sidecar.get(task) or derived.get(task, ())) for task in {*sidecar, *derived}}


def episode_path(split_dir: str | os.PathLike, frame: int) -> Path:
    """The file of one frame: `<split_dir>/episode_%07d.npz`."""
    return Path(split_dir) / f"episode_{frame:07d}.npz"


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """write(tmp) then rename tmp over path, so a reader never sees a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _write_npy(path: Path, value) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.save(f, value, allow_pickle=True)

    _atomic_write(path, write)


def _write_json(path: Path, value) -> None:
    _atomic_write(path, lambda tmp: tmp.write_text(json.dumps(value, indent=1)))


def write_frame(split_dir: str | os.PathLike, frame: int, arrays: dict[str, np.ndarray]) -> None:
    """Write one frame's arrays (rgb_static, actions, ...) as the compressed `episode_path(split_dir, frame)`."""
    np.savez_compressed(episode_path(split_dir, frame), **arrays)


def write_episode_ids(split_dir: str | os.PathLike, ids: Sequence[Sequence[int]]) -> None:
    """ep_start_end_ids.npy: (E, 2) int64 first / last frame id of each episode (inclusive)."""
    _write_npy(Path(split_dir) / "ep_start_end_ids.npy", np.array(ids, dtype=np.int64).reshape(-1, 2))


def write_scene_info(split_dir: str | os.PathLike, episodes: Sequence[tuple[str, int, int]]) -> None:
    """scene_info.npy from (scene, first, last) per episode, in frame order.

    Consecutive episodes of a scene merge into one range: CALVIN's {"calvin_scene_A": [first, last]};
    a scene whose frames are not contiguous gets a list of [first, last] ranges.
    """
    ranges: dict[str, list[list[int]]] = {}
    for scene, first, last in episodes:
        spans = ranges.setdefault(f"calvin_scene_{scene}", [])
        if spans and spans[-1][1] + 1 == first:
            spans[-1][1] = last
        else:
            spans.append([first, last])
    _write_npy(Path(split_dir) / "scene_info.npy", {k: v[0] if len(v) == 1 else v for k, v in ranges.items()})


def write_language_annotations(split_dir: str | os.PathLike, ann: Sequence[str], task: Sequence[str],
                               emb: np.ndarray, indx: Sequence[tuple[int, int]], lang_folder: str = LANG_FOLDER) -> None:
    """`<lang_folder>/auto_lang_ann.npy`, the pickled dict `load_language_annotations` reads.

    ann / task: one instruction and task name per window; emb float32 (E, 1, D) their embeddings;
    indx: (start, end) inclusive frame ids per window.
    """
    folder = Path(split_dir) / lang_folder
    folder.mkdir(parents=True, exist_ok=True)
    lang = {"language": {"ann": ann, "task": task, "emb": emb}, "info": {"indx": indx, "episodes": []}}
    _write_npy(folder / "auto_lang_ann.npy", lang)


def write_paraphrases(split_dir: str | os.PathLike, paraphrases: dict[str, list[str]], lang_folder: str = LANG_FOLDER) -> None:
    """The `<lang_folder>/paraphrases.json` sidecar: {task: [every training paraphrase]}."""
    folder = Path(split_dir) / lang_folder
    folder.mkdir(parents=True, exist_ok=True)
    _write_json(folder / PARAPHRASES, paraphrases)


def write_entity_names(split_dir: str | os.PathLike, names: dict[int, str]) -> None:
    """The entities.json sidecar: {"names": {id: name}} for every frame's seg_static."""
    _write_json(Path(split_dir) / "entities.json", {"names": {str(k): v for k, v in names.items()}})


def _scene_ranges(split_dir: Path) -> list[tuple[int, int, str]]:
    path = split_dir / "scene_info.npy"
    if not path.is_file():
        return []
    info = np.load(path, allow_pickle=True).item()
    ranges = []
    for name, spans in info.items():
        spans = np.asarray(spans, dtype=np.int64).reshape(-1, 2)  # CALVIN's [first, last] or a list of them
        ranges += [(int(first), int(last), str(name).removeprefix("calvin_scene_")) for first, last in spans]
    return sorted(ranges)


def _entity_ranges(split_dir: Path) -> list[tuple[int, int, dict[int, str]]]:
    """entities.json: {"episodes": [{"start", "end", "names": {id: name}}]} or {"names": {id: name}}."""
    path = split_dir / "entities.json"
    if not path.is_file():
        return []
    data = json.loads(path.read_text())
    if "episodes" in data:
        return [(int(e["start"]), int(e["end"]), {int(k): v for k, v in e["names"].items()}) for e in data["episodes"]]
    return [(-1, 2**62, {int(k): v for k, v in data["names"].items()})]


def _lookup(ranges, frame: int):
    for first, last, value in ranges:
        if first <= frame <= last:
            return value
    return None


class _CalvinReaderBase:
    """Shared Clip building for the npz and the packed readers."""

    split: str
    annotations: list[CalvinAnnotation]
    embeddings: np.ndarray | None
    #: {task: sorted paraphrases} (`task_paraphrases`)
    paraphrases: dict[str, list[str]]

    def load_window(self, annotation: CalvinAnnotation, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def entity_names(self, annotation: CalvinAnnotation) -> dict[int, str] | None:
        raise NotImplementedError

    def clip_id(self, annotation: CalvinAnnotation) -> str:
        """Stable id of a window: `<split>_<start:07d>_<end:07d>`."""
        return f"{self.split}_{annotation.start:07d}_{annotation.end:07d}"

    def clip(self, annotation: CalvinAnnotation) -> Clip:
        """The window as a Clip: frames = rgb_static (T,200,200,3), extras actions (T,7), rel_actions (T,7),
        robot_obs (T,15), scene_obs (T,24), rgb_gripper (T,84,84,3); segmentation (T,H,W) from the sidecar."""
        arrays = self.load_window(annotation)
        if "rgb_static" not in arrays:
            raise CalvinDatasetError(f"{self.clip_id(annotation)}: frames have no rgb_static")
        segmentation = None
        names = self.entity_names(annotation)
        if "seg_static" in arrays and names is not None:
            segmentation = EntitySegmentation(arrays["seg_static"], names)
        extras = {k: arrays[k] for k in CLIP_EXTRAS if k in arrays}
        meta = {"index": annotation.index, "start": annotation.start, "end": annotation.end, "scene": annotation.scene,
                "split": self.split, "instructions": self.instructions(annotation)}
        if self.embeddings is not None:
            meta["lang_emb"] = self.embeddings[annotation.index]
        return Clip(
            clip_id=self.clip_id(annotation),
            frames=arrays["rgb_static"],
            instruction=annotation.instruction,
            domain="robot",
            task=annotation.task,
            segmentation=segmentation,
            extras=extras,
            meta=meta,
        )

    def instructions(self, annotation: CalvinAnnotation) -> list[str]:
        """The paraphrases of the annotation's task, sorted (always holding its own instruction)."""
        return sorted({*self.paraphrases.get(annotation.task, ()), annotation.instruction})

    def iter_clips(self, percent: float | None = None, per_task: int | None = None) -> Iterator[Clip]:
        """Clips of the split's annotations (first K per task when percent / per_task is given)."""
        for annotation in select_split(self.annotations, percent=percent, per_task=per_task):
            yield self.clip(annotation)

    def __len__(self) -> int:
        return len(self.annotations)


class CalvinDataset(_CalvinReaderBase):
    """CALVIN's per-frame npz layout: `CalvinDataset(root, split="training")`.

    root is the dataset folder holding `training/` and `validation/` (or the split folder itself).
    `.annotations` lists the language windows; `.clip(annotation)` loads one as a Clip.
    """

    def __init__(self, root: str | os.PathLike, split: str = "training", lang_folder: str = LANG_FOLDER):
        root = Path(root)
        split_dir = root / split
        if not split_dir.is_dir():
            if (root / lang_folder).is_dir() and root.name == split:
                split_dir = root
            else:
                raise CalvinDatasetError(
                    f"{split_dir} is not a folder: expected a CALVIN dataset root with {split}/ "
                    "(e.g. task_ABC_D or calvin_debug_dataset, or the output of `visaflow data generate`)"
                )
        self.root, self.split, self.split_dir = root, split, split_dir
        lang = load_language_annotations(split_dir, lang_folder)
        anns, tasks, indx = lang["language"]["ann"], lang["language"]["task"], lang["info"]["indx"]
        if not len(anns) == len(tasks) == len(indx):
            raise CalvinDatasetError(f"{split_dir}: {len(anns)} ann, {len(tasks)} task and {len(indx)} indx entries differ")
        scenes = _scene_ranges(split_dir)
        self.annotations = [
            CalvinAnnotation(i, int(s), int(e), str(t), str(a), _lookup(scenes, int(s)))
            for i, (a, t, (s, e)) in enumerate(zip(anns, tasks, indx))
        ]
        self.paraphrases = task_paraphrases(self.annotations, load_paraphrases(split_dir, lang_folder))
        emb = lang["language"].get("emb")
        self.embeddings = None if emb is None or len(emb) == 0 else np.asarray(emb, dtype=np.float32).reshape(len(anns), -1)
        self._entities = _entity_ranges(split_dir)
        ids_path = split_dir / "ep_start_end_ids.npy"
        self.episodes = np.load(ids_path).astype(np.int64).reshape(-1, 2) if ids_path.is_file() else None

    def frame_path(self, frame: int) -> Path:
        return episode_path(self.split_dir, frame)

    def load_frame(self, frame: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """One frame's arrays (all keys of the npz, or those of `keys` present in it)."""
        path = self.frame_path(frame)
        if not path.is_file():
            raise CalvinDatasetError(f"{path} not found: the annotation refers to a frame the split does not hold")
        try:
            with np.load(path) as data:
                wanted = data.files if keys is None else [k for k in keys if k in data.files]
                return {k: data[k] for k in wanted}
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
            raise CalvinDatasetError(f"{path} is not a readable npz ({type(exc).__name__}: {exc}); "
                                     "re-record it (`visaflow data generate` resumes) or remove its episode") from exc

    def load_window(self, annotation: CalvinAnnotation, keys: Sequence[str] | None = DEFAULT_KEYS) -> dict[str, np.ndarray]:
        """Frames start..end stacked per key: {key: (T, ...)}; keys absent from the npz are skipped. A frame
        whose array has another shape than the window's first is a CalvinDatasetError naming file and key."""
        ids = range(annotation.start, annotation.end + 1)
        frames = [self.load_frame(f, keys) for f in ids]
        common = [k for k in frames[0] if all(k in fr for fr in frames)]
        for key in common:
            for f, fr in zip(ids, frames):
                if fr[key].shape != frames[0][key].shape:
                    raise CalvinDatasetError(f"{self.frame_path(f)}: {key} has shape {fr[key].shape}, frame "
                                             f"{annotation.start} of the window {frames[0][key].shape}")
        return {k: np.stack([fr[k] for fr in frames]) for k in common}

    def entity_names(self, annotation: CalvinAnnotation) -> dict[int, str] | None:
        return _lookup(self._entities, annotation.start)


def _atomic_save_safetensors(arrays: dict[str, np.ndarray], path: Path, metadata: dict[str, str]) -> None:
    from safetensors.numpy import save_file

    tmp = path.with_name(path.name + ".tmp")
    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def pack_calvin(
    root: str | os.PathLike,
    out: str | os.PathLike,
    split: str = "training",
    percent: float | None = None,
    per_task: int | None = None,
    keys: Sequence[str] = DEFAULT_KEYS,
    shard_frames: int = 4096,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Pack the annotated windows of a CALVIN split into `out/<split>/` (one safetensors file per shard).

    Each shard holds whole windows concatenated along time per key ((sum T, ...)) and `lang_emb`
    (n_windows, D) when embeddings exist; `index.json` lists every window's shard, offset and length.
    Windows are copied as they are (overlapping CALVIN windows are stored twice) so a window is one slice.
    `progress(n)` is called after each window. Returns the packed split folder.
    """
    source = CalvinDataset(root, split)
    chosen = select_split(source.annotations, percent=percent, per_task=per_task)
    if not chosen:
        raise CalvinDatasetError(f"{source.split_dir} has no annotations to pack")
    if shard_frames < 1:
        raise ValueError(f"shard_frames must be >= 1, got {shard_frames}")
    out_dir = Path(out) / split
    (out_dir / "shards").mkdir(parents=True, exist_ok=True)
    records, buffer, emb_rows, shard, offset = [], {}, [], 0, 0
    key_list: list[str] | None = None
    spec: dict[str, dict] = {}

    def flush() -> None:
        nonlocal shard, offset, buffer, emb_rows
        if not buffer:
            return
        arrays = {k: np.concatenate(v) for k, v in buffer.items()}
        if emb_rows:
            arrays["lang_emb"] = np.stack(emb_rows)
        _atomic_save_safetensors(arrays, out_dir / "shards" / f"shard_{shard:05d}.safetensors", {"format": PACKED_FORMAT})
        shard, offset, buffer, emb_rows = shard + 1, 0, {}, []

    for n, ann in enumerate(chosen):
        window = source.load_window(ann, keys)
        if key_list is None:
            key_list = sorted(window)
            spec = {k: {"dtype": str(v.dtype), "shape": list(v.shape[1:])} for k, v in window.items()}
        if sorted(window) != key_list:
            raise CalvinDatasetError(f"window {ann.index} has keys {sorted(window)}, earlier windows {key_list}")
        for k in key_list:
            buffer.setdefault(k, []).append(window[k])
        names = source.entity_names(ann)
        records.append({
            "index": ann.index, "start": ann.start, "end": ann.end, "task": ann.task, "instruction": ann.instruction,
            "scene": ann.scene, "shard": shard, "offset": offset, "row": len(emb_rows) if source.embeddings is not None else None,
            "entities": None if names is None else {str(k): v for k, v in names.items()},
        })
        if source.embeddings is not None:
            emb_rows.append(source.embeddings[ann.index])
        offset += ann.length
        if progress is not None:
            progress(1)
        if offset >= shard_frames:
            flush()
    flush()
    index = {
        "format": PACKED_FORMAT, "version": PACKED_VERSION, "source": str(Path(root).resolve()), "split": split,
        "percent": percent, "per_task": per_task, "keys": spec, "shards": shard, "annotations": records,
        "paraphrases": source.paraphrases,
    }
    tmp = out_dir / "index.json.tmp"
    tmp.write_text(json.dumps(index, indent=1))
    os.replace(tmp, out_dir / "index.json")
    return out_dir


class PackedCalvinDataset(_CalvinReaderBase):
    """Reader of `pack_calvin` output: same `.annotations`, `.load_window`, `.clip`, `.iter_clips` as CalvinDataset.

    Windows are memory-mapped slices of one shard file, so a window costs one open, not T npz reads.
    """

    def __init__(self, root: str | os.PathLike, split: str = "training"):
        root = Path(root)
        split_dir = root / split if (root / split / "index.json").is_file() else root
        path = split_dir / "index.json"
        if not path.is_file():
            raise CalvinDatasetError(f"{root} holds no packed CALVIN split (no {split}/index.json): run `visaflow data pack` first")
        index = json.loads(path.read_text())
        if index.get("format") != PACKED_FORMAT or index.get("version") != PACKED_VERSION:
            raise CalvinDatasetError(f"{path} is not a {PACKED_FORMAT} v{PACKED_VERSION} index")
        self.root, self.split, self.split_dir, self.index = root, index["split"], split_dir, index
        self.keys = index["keys"]
        recs = index["annotations"]
        self.annotations = [CalvinAnnotation(r["index"], r["start"], r["end"], r["task"], r["instruction"], r["scene"]) for r in recs]
        self._records = {r["index"]: r for r in recs}
        self.paraphrases = task_paraphrases(self.annotations, index.get("paraphrases") or {})
        self.embeddings = None
        if recs and recs[0]["row"] is not None:
            rows = [self._read(r["shard"], "lang_emb", r["row"], r["row"] + 1)[0] for r in recs]
            self.embeddings = np.zeros((max(r["index"] for r in recs) + 1, rows[0].shape[-1]), np.float32)
            self.embeddings[[r["index"] for r in recs]] = np.stack(rows)

    def _shard_path(self, shard: int) -> Path:
        return self.split_dir / "shards" / f"shard_{shard:05d}.safetensors"

    def _read(self, shard: int, key: str, a: int, b: int) -> np.ndarray:
        from safetensors import safe_open

        with safe_open(str(self._shard_path(shard)), framework="numpy") as f:
            return f.get_slice(key)[a:b]

    def load_window(self, annotation: CalvinAnnotation, keys: Sequence[str] | None = DEFAULT_KEYS) -> dict[str, np.ndarray]:
        """{key: (T, ...)} for the window, read as slices of its shard."""
        rec = self._records.get(annotation.index)
        if rec is None:
            raise CalvinDatasetError(f"annotation {annotation.index} was not packed (packed with percent={self.index['percent']})")
        from safetensors import safe_open

        wanted = [k for k in (self.keys if keys is None else keys) if k in self.keys]
        a, b = rec["offset"], rec["offset"] + annotation.length
        with safe_open(str(self._shard_path(rec["shard"])), framework="numpy") as f:
            return {k: f.get_slice(k)[a:b] for k in wanted}

    def entity_names(self, annotation: CalvinAnnotation) -> dict[int, str] | None:
        names = self._records[annotation.index]["entities"]
        return None if names is None else {int(k): v for k, v in names.items()}
