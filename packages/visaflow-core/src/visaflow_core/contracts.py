"""Data contracts shared by every visaflow stage.

Shapes are part of the contract:

- video: uint8 (T, H, W, 3) RGB
- queries: float32 (N, 3) rows of (t, x, y) in pixels
- Tracks.points: float32 (T, N, 2) (x, y) pixels; Tracks.visible: bool (T, N)
- masks: bool (K, H, W)
- encoder tokens: float32 (T, n_tokens, D)
- language embeddings: float32 (B, D)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Detection:
    """One grounded entity: a box in pixel xyxy of the input frame, its score and phrase."""

    box: tuple[float, float, float, float]
    score: float
    phrase: str

    def __post_init__(self) -> None:
        x0, y0, x1, y1 = (float(v) for v in self.box)
        if not all(np.isfinite([x0, y0, x1, y1])):
            raise ValueError(f"Detection box must be finite, got {self.box}")
        if x1 < x0 or y1 < y0:
            raise ValueError(f"Detection box must be xyxy with x1 >= x0 and y1 >= y0, got {self.box}")
        object.__setattr__(self, "box", (x0, y0, x1, y1))
        object.__setattr__(self, "score", float(self.score))


@dataclass
class Tracks:
    """Point trajectories: points float32 (T, N, 2) as (x, y) px, visible bool (T, N)."""

    points: np.ndarray
    visible: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float32)
        self.visible = np.asarray(self.visible, dtype=bool)
        if self.points.ndim != 3 or self.points.shape[-1] != 2:
            raise ValueError(f"Tracks.points must be (T, N, 2), got {self.points.shape}")
        if self.visible.shape != self.points.shape[:2]:
            raise ValueError(
                f"Tracks.visible must be (T, N) = {self.points.shape[:2]}, got {self.visible.shape}"
            )

    @property
    def num_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[1])


def check_video(video: np.ndarray, name: str = "video") -> np.ndarray:
    """Validate a uint8 (T, H, W, 3) RGB video and return it as an ndarray."""
    video = np.asarray(video)
    if video.dtype != np.uint8:
        raise TypeError(f"{name} must be uint8 RGB, got dtype {video.dtype}")
    if video.ndim != 4 or video.shape[-1] != 3:
        raise ValueError(f"{name} must be (T, H, W, 3) RGB, got shape {video.shape}")
    if video.shape[0] == 0:
        raise ValueError(f"{name} has no frames")
    return video


def check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Validate a uint8 (H, W, 3) RGB image and return it as an ndarray."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"{name} must be uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}")
    return image


def check_queries(queries: np.ndarray, num_frames: int | None = None) -> np.ndarray:
    """Validate queries float32 (N, 3) as (t, x, y); t must index an existing frame."""
    queries = np.asarray(queries, dtype=np.float32)
    if queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(f"queries must be (N, 3) rows of (t, x, y), got shape {queries.shape}")
    if not np.isfinite(queries).all():
        raise ValueError("queries contain NaN or inf")
    if num_frames is not None and len(queries) and (queries[:, 0].min() < 0 or queries[:, 0].max() >= num_frames):
        raise ValueError(f"query frame indices must lie in [0, {num_frames}), got {queries[:, 0].min()}..{queries[:, 0].max()}")
    return queries


@dataclass
class EntitySegmentation:
    """Named-entity segmentation from a renderer: ids int (H, W) or (T, H, W), 0 = background.

    names maps id -> entity name ("gripper", "red block", "drawer handle", "hand", ...); several ids
    may share a name (a gripper made of many links).
    """

    ids: np.ndarray
    names: dict[int, str]

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids)
        if self.ids.ndim not in (2, 3) or not np.issubdtype(self.ids.dtype, np.integer):
            raise ValueError(f"EntitySegmentation.ids must be int (H, W) or (T, H, W), got {self.ids.dtype} {self.ids.shape}")
        self.names = {int(k): str(v) for k, v in self.names.items()}

    def frame(self, t: int) -> EntitySegmentation:
        """The (H, W) segmentation of frame t (a 2-D segmentation is returned as is)."""
        return self if self.ids.ndim == 2 else EntitySegmentation(self.ids[t], self.names)

    def mask(self, name: str) -> np.ndarray:
        """bool mask (same leading shape as ids) of every id whose name is `name`."""
        wanted = [i for i, n in self.names.items() if n == name]
        return np.isin(self.ids, wanted)


@dataclass
class Clip:
    """One video with its instruction: the unit the flow pipeline consumes.

    frames uint8 (T, H, W, 3); domain "robot" or "human"; extras holds per-frame arrays with T rows
    (robot data: actions (T, 7), rel_actions (T, 7), robot_obs (T, 15), scene_obs (T, 24), rgb_gripper).
    """

    clip_id: str
    frames: np.ndarray
    instruction: str
    domain: str = "robot"
    task: str | None = None
    segmentation: EntitySegmentation | None = None
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.frames = check_video(self.frames, f"clip {self.clip_id} frames")
        if self.domain not in ("robot", "human"):
            raise ValueError(f"Clip.domain must be 'robot' or 'human', got {self.domain!r}")
        for key, value in self.extras.items():
            if len(value) != len(self.frames):
                raise ValueError(f"clip {self.clip_id}: extras[{key!r}] has {len(value)} rows for {len(self.frames)} frames")


@runtime_checkable
class Grounder(Protocol):
    """Text phrases -> boxes on one frame."""

    def ground(self, image: np.ndarray, phrases: list[str], **context: Any) -> list[Detection]:
        """image uint8 (H, W, 3) RGB -> detections in pixel xyxy of that image.

        context may carry `segmentation: EntitySegmentation` (2-D) for renderer-backed grounders;
        model-backed grounders ignore it.
        """
        ...


@runtime_checkable
class Segmenter(Protocol):
    """Boxes -> masks on one frame."""

    def segment(self, image: np.ndarray, boxes: np.ndarray, **context: Any) -> np.ndarray:
        """image uint8 (H, W, 3), boxes float (K, 4) pixel xyxy -> masks bool (K, H, W).

        context may carry `segmentation: EntitySegmentation` and `phrases: list[str]` (one per box).
        """
        ...


@runtime_checkable
class TrackingSession(Protocol):
    """A streaming tracking session whose memory does not grow with video length."""

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame uint8 (H, W, 3) -> (points float32 (N, 2), visible bool (N,))."""
        ...


@runtime_checkable
class Tracker(Protocol):
    """Point tracker, offline over a clip and streaming frame by frame."""

    def track(self, video: np.ndarray, queries: np.ndarray) -> Tracks:
        """video uint8 (T, H, W, 3), queries float32 (N, 3) (t, x, y) -> Tracks (T, N)."""
        ...

    def start(self, frame: np.ndarray, queries: np.ndarray) -> TrackingSession:
        """First frame uint8 (H, W, 3) and queries (N, 3) with t == 0 -> a session."""
        ...


@runtime_checkable
class Encoder(Protocol):
    """Frozen image encoder."""

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames (T, H, W, 3) uint8 or float in [0, 255] -> tokens float32 (T, n_tokens, D)."""
        ...


@runtime_checkable
class LanguageEncoder(Protocol):
    """Frozen text encoder."""

    def encode(self, texts: list[str]) -> np.ndarray:
        """B strings -> embeddings float32 (B, D)."""
        ...


@runtime_checkable
class Featurizer(Protocol):
    """Streaming ViSA-Flow features for closed-loop control (implemented by visaflow-encode).

    The composer (CLI) builds one and hands it to a policy, so stage packages never import each other.
    """

    def reset(self, frame: np.ndarray, instruction: str, **context: Any) -> np.ndarray:
        """Ground the instruction's entities on frame uint8 (H, W, 3), start tracking -> z_0 float32 (n_tokens, D)."""
        ...

    def step(self, frame: np.ndarray, **context: Any) -> np.ndarray:
        """Next frame uint8 (H, W, 3) -> z_t float32 (n_tokens, D)."""
        ...


@runtime_checkable
class Policy(Protocol):
    """A closed-loop policy: observations and an instruction in, one 7-d action out."""

    def reset(self) -> None:
        """Forget history; called at the start of each subtask."""
        ...

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """obs (env observation dict) + instruction -> action float32 (7,)."""
        ...


@runtime_checkable
class Env(Protocol):
    """A gymnasium-style manipulation environment with CALVIN-layout observations."""

    def reset(self, seed: int | None = None, **options: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        """-> (obs, info)."""
        ...

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """action (7,) -> (obs, reward, terminated, truncated, info)."""
        ...

    def close(self) -> None:
        ...
