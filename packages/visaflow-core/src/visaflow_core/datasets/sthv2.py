"""Something-Something-V2 as it ships: `<id>.webm` clips plus train.json / validation.json / labels.json.

Layouts accepted under `root` (the labels and the videos may sit together or apart):

    root/train.json, root/validation.json, root/labels.json   or   root/labels/*.json
    root/<id>.webm                                             or   root/20bn-something-something-v2/<id>.webm

Split entries are {"id", "label", "template", "placeholders"}; labels.json maps the template without
brackets to a class index string. An optional sidecar `<id>.seg.npz` beside the video (written by
`visaflow videos generate`) holds entity masks: ids int (T, H, W) and names (JSON {id: name}).
Videos decode lazily, one clip at a time, through PyAV.

Writers of the same layout (used by `visaflow videos generate`; clips go through
`visaflow_core.video.write_video`): `write_index` (the split files and labels.json) and `write_sidecar`.
"""

from __future__ import annotations

import json
import os
import warnings
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from visaflow_core.contracts import Clip, EntitySegmentation
from visaflow_core.video import VideoError, iter_frames

SPLITS = ("train", "validation")
VIDEO_DIRS = (".", "20bn-something-something-v2", "videos")
LABEL_DIRS = (".", "labels")


class SthV2Error(ValueError):
    """A malformed annotation entry or sidecar."""


@dataclass(frozen=True)
class SthV2Entry:
    """One annotated clip: id, label (the filled-in template), template, placeholders, class index (or None)."""

    id: str
    label: str
    template: str
    placeholders: tuple[str, ...]
    class_index: int | None = None


def debracket(template: str) -> str:
    """ "Putting [something] into [something]" -> "Putting something into something" (labels.json keys)."""
    return template.replace("[", "").replace("]", "")


def sidecar_path(video: str | os.PathLike) -> Path:
    """`<dir>/<id>.webm` -> `<dir>/<id>.seg.npz`, the clip's entity-mask sidecar."""
    video = Path(video)
    return video.with_name(video.name.removesuffix(".webm") + ".seg.npz")


def write_sidecar(path: str | os.PathLike, ids: np.ndarray, names: Mapping[int, str], meta: Mapping | None = None) -> None:
    """Write a mask sidecar atomically: ids int (T, H, W) entity ids (0 = background), names {id: name}
    and, when given, meta (any JSON-able mapping, ignored by the reader)."""
    path = Path(path)
    arrays = {"ids": ids, "names": np.array(json.dumps({str(k): v for k, v in names.items()}))}
    if meta is not None:
        arrays["meta"] = np.array(json.dumps(meta))
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def write_index(root: str | os.PathLike, splits: Mapping[str, Sequence[Mapping]], templates: Sequence[str]) -> None:
    """Write `<root>/<split>.json` for each split ({split: [entry, ...]}) and `<root>/labels.json`.

    Entries are {"id", "label", "template", "placeholders"}; class index i is `templates[i]`, stored
    under its key without brackets (`debracket`), as Something-Something-V2's labels.json does.
    """
    root = Path(root)
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown:
        raise ValueError(f"splits must be among {SPLITS}, got {unknown}")
    for split, items in splits.items():
        (root / f"{split}.json").write_text(json.dumps(list(items), indent=1))
    labels = {debracket(t): str(i) for i, t in enumerate(templates)}
    (root / "labels.json").write_text(json.dumps(labels, indent=1))


def _find(root: Path, folders: tuple[str, ...], name: str) -> Path | None:
    for folder in folders:
        path = root / folder / name
        if path.is_file():
            return path
    return None


class SthV2Dataset:
    """Lazy reader of one split: `.entries`, `len()`, `.clip(entry)`, `iter_clips()`.

    stride keeps every stride-th frame, max_frames caps the clip length (after the stride), size
    resizes frames to (H, W) (an int means square); masks from the sidecar are resized to match.
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", stride: int = 1,
                 max_frames: int | None = None, size: int | tuple[int, int] | None = None):
        self.root = Path(root)
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 or None, got {max_frames}")
        if isinstance(size, int):
            size = (size, size)
        if size is not None and (len(size) != 2 or min(size) < 1):
            raise ValueError(f"size must be an int or (H, W) of positive ints, got {size}")
        if not self.root.is_dir():
            raise FileNotFoundError(f"SthV2 root {self.root} is not a folder; expected <root>/{split}.json and <id>.webm clips")
        self.split, self.stride, self.max_frames = split, stride, max_frames
        self.size = tuple(size) if size is not None else None

        split_file = _find(self.root, LABEL_DIRS, f"{split}.json")
        if split_file is None:
            raise FileNotFoundError(
                f"no {split}.json under {self.root} (looked in {', '.join(str(self.root / d) for d in LABEL_DIRS)}); "
                "SthV2 ships train.json / validation.json / labels.json, e.g. from `visaflow videos generate`"
            )
        labels_file = _find(self.root, LABEL_DIRS, "labels.json")
        self.labels: dict[str, int] = {}
        if labels_file is not None:
            self.labels = {k: int(v) for k, v in json.loads(labels_file.read_text()).items()}
        self.video_dir = next((self.root / d for d in VIDEO_DIRS if (self.root / d).is_dir()
                               and any((self.root / d).glob("*.webm"))), self.root)
        self.entries = self._parse(split_file)
        #: (clip id, reason) of every clip `iter_clips` skipped
        self.skipped: list[tuple[str, str]] = []

    def _parse(self, path: Path) -> list[SthV2Entry]:
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise SthV2Error(f"{path} is not valid JSON: {exc}") from exc
        if not isinstance(raw, list):
            raise SthV2Error(f"{path} must hold a JSON list of entries, got {type(raw).__name__}")
        entries = []
        for i, item in enumerate(raw):
            missing = [k for k in ("id", "label", "template", "placeholders") if not isinstance(item, dict) or k not in item]
            if missing:
                raise SthV2Error(f"{path} entry {i} lacks {missing}; SthV2 entries are "
                                 '{"id", "label", "template", "placeholders"}')
            template = str(item["template"])
            entries.append(SthV2Entry(
                id=str(item["id"]), label=str(item["label"]), template=template,
                placeholders=tuple(str(p) for p in item["placeholders"]),
                class_index=self.labels.get(debracket(template)),
            ))
        return entries

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> Clip:
        return self.clip(self.entries[index])

    def video_path(self, entry: SthV2Entry | str) -> Path:
        clip_id = entry if isinstance(entry, str) else entry.id
        return self.video_dir / f"{clip_id}.webm"

    def clip(self, entry: SthV2Entry | str) -> Clip:
        """Decode one clip -> Clip(frames uint8 (T, H, W, 3), instruction = label, domain "human").

        Raises VideoError for a missing or corrupt video, SthV2Error for a broken sidecar.
        """
        if isinstance(entry, str):
            found = [e for e in self.entries if e.id == entry]
            if not found:
                raise KeyError(f"clip id {entry!r} is not in {self.split}.json")
            entry = found[0]
        path = self.video_path(entry)
        frames = list(iter_frames(path, stride=self.stride, max_frames=self.max_frames))
        if not frames:
            raise VideoError(f"no frames decoded from {path}")
        video = np.stack(frames)
        native = video.shape[1:3]
        if self.size is not None and native != self.size:
            video = _resize_video(video, self.size)
        segmentation = self._sidecar(path, len(video), video.shape[1:3])
        return Clip(
            clip_id=entry.id, frames=video, instruction=entry.label, domain="human", task=entry.template,
            segmentation=segmentation,
            meta={"template": entry.template, "placeholders": list(entry.placeholders),
                  "class_index": entry.class_index, "source": str(path), "native_size": list(native),
                  "stride": self.stride, "split": self.split},
        )

    def _sidecar(self, video: Path, n: int, size: tuple[int, int]) -> EntitySegmentation | None:
        path = sidecar_path(video)
        if not path.is_file():
            return None
        try:
            with np.load(path) as data:
                ids = data["ids"][:: self.stride]
                names = {int(k): v for k, v in json.loads(str(data["names"])).items()}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            raise SthV2Error(f"unreadable mask sidecar {path}: {exc}") from exc
        if len(ids) < n:
            raise SthV2Error(f"mask sidecar {path} has {len(ids)} frames after stride {self.stride}, video has {n}")
        ids = ids[:n]
        if ids.shape[1:] != tuple(size):
            rows = (np.arange(size[0]) * ids.shape[1] / size[0]).astype(int)
            cols = (np.arange(size[1]) * ids.shape[2] / size[1]).astype(int)
            ids = ids[:, rows][:, :, cols]
        return EntitySegmentation(ids, names)

    def iter_clips(self) -> Iterator[Clip]:
        """Yield every decodable clip of the split in order; missing or corrupt ones are skipped.

        Each skip is appended to `.skipped` as (id, reason); one warning summarises them when the
        iteration ends (or is abandoned). Never raises for a bad clip.
        """
        self.skipped = []
        try:
            for entry in self.entries:
                try:
                    yield self.clip(entry)
                except (VideoError, SthV2Error) as exc:
                    reason = "missing" if not self.video_path(entry).is_file() else "corrupt"
                    self.skipped.append((entry.id, f"{reason}: {exc}"))
        finally:
            if self.skipped:
                kinds = {}
                for _, reason in self.skipped:
                    kind = reason.split(":")[0]
                    kinds[kind] = kinds.get(kind, 0) + 1
                warnings.warn(
                    f"SthV2 {self.split}: skipped {len(self.skipped)} of {len(self.entries)} clips "
                    f"({', '.join(f'{v} {k}' for k, v in sorted(kinds.items()))}); first: {self.skipped[0][1]}. "
                    "See dataset.skipped for all of them.",
                    RuntimeWarning, stacklevel=2,
                )


def _resize_video(video: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 (T, h, w, 3) -> (T, H, W, 3) with FFmpeg's bilinear scaler (via PyAV)."""
    import av

    h, w = size
    out = np.empty((len(video), h, w, 3), np.uint8)
    for t, frame in enumerate(video):
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        out[t] = vf.reformat(width=w, height=h, interpolation="BILINEAR").to_ndarray()
    return out
