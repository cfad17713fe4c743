"""`cotracker`: CoTracker3 (Karaev et al. 2024) offline and online, built from the `cotracker` package.

The `cotracker` package is not on PyPI and is CC-BY-NC; this module only imports it. Offline mode runs
the single-window model (trained on 60-frame windows) on chunks of `chunk_len` frames overlapping by
`overlap` frames: in each new chunk a point is re-queried at its last visible position in the overlap,
so a long video never sits on the device whole. Online mode runs the sliding-window model (window 16,
hop 8): streaming sessions keep the last 16 frames and O(N) model state, dropping the model's
per-frame history once it can no longer be read. Coordinates are scaled to the model resolution
(default 384x512, CoTracker3's) and back, as the official predictors do.
"""

from __future__ import annotations

import os
import sys
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core.contracts import Tracks
from visaflow_core.extras import MissingExtraError
from visaflow_core.weights import WeightsNotFoundError, resolve_weights

from visaflow_track._checks import check_track_inputs
from visaflow_track.base import QuerySession

CHECKPOINTS = {"offline": "scaled_offline.pth", "online": "scaled_online.pth"}
HUB_ID = "facebook/cotracker3"
WINDOWS = {"offline": 60, "online": 16}
THRESHOLDS = {"offline": 0.9, "online": 0.6}  # the official predictors' visibility thresholds
INSTALL = (
    "The cotracker tracker needs the `cotracker` package (CoTracker3, CC-BY-NC, not on PyPI). Install it with "
    "`pip install 'visaflow-track[cotracker]' git+https://github.com/facebookresearch/co-tracker`, or use a "
    "torch.hub checkout: run `torch.hub.load('facebookresearch/co-tracker', 'cotracker3_offline')` once on a "
    "machine with internet (it caches the code under torch.hub.get_dir()) or `git clone` the repository, and "
    "pass repo=PATH (CLI: -o repo=PATH)."
)


def _import_models() -> None:
    import cotracker.models.core.cotracker.cotracker3_offline
    import cotracker.models.core.cotracker.cotracker3_online
    import cotracker.models.core.model_utils  # noqa: F401


def import_cotracker(repo: str | os.PathLike | None = None) -> Any:
    """The `cotracker` package: from `repo` (a co-tracker checkout) if given, else installed, else the
    torch.hub cache (torch.hub.get_dir()/facebookresearch_co-tracker_main). ImportError names the routes."""
    try:
        import torch
    except ImportError as exc:
        raise MissingExtraError(f"the cotracker tracker needs torch: pip install 'visaflow-track[cotracker]'. {INSTALL}") from exc
    if repo is not None:
        folder = Path(repo).expanduser()
        if not (folder / "cotracker" / "__init__.py").is_file():
            raise MissingExtraError(f"repo={str(repo)!r} is not a co-tracker checkout (no cotracker/__init__.py). {INSTALL}")
        if str(folder) not in sys.path:
            sys.path.insert(0, str(folder))
    try:
        _import_models()
    except ImportError as exc:
        hub = Path(torch.hub.get_dir()) / "facebookresearch_co-tracker_main"
        if repo is not None or not (hub / "cotracker" / "__init__.py").is_file():
            raise MissingExtraError(f"{INSTALL} (import failed: {exc})") from exc
        sys.path.append(str(hub))
        _import_models()
    return sys.modules["cotracker"]


def _checkpoint_path(weights: str | os.PathLike | None, mode: str) -> Path:
    filename = CHECKPOINTS[mode]
    if weights is None:
        import torch

        cached = Path(torch.hub.get_dir()) / "checkpoints" / filename
        if cached.is_file():
            return cached
        raise WeightsNotFoundError(
            f"No CoTracker3 {mode} checkpoint given and none in the torch.hub cache ({cached}). Pass "
            f"weights=PATH to {filename} (from https://huggingface.co/{HUB_ID}/resolve/main/{filename}), "
            f"weights={HUB_ID!r} to fetch it from the Hugging Face hub, or weights='random' for an untrained "
            "model (tests, benchmarks)."
        )
    path = resolve_weights(weights, what=f"CoTracker3 {mode} checkpoint", option="weights", filename=filename)
    if path.is_dir():
        path = path / filename
        if not path.is_file():
            raise WeightsNotFoundError(f"CoTracker3 {mode} checkpoint: folder {path.parent} has no {filename}")
    return path


class CoTrackerTracker:
    """CoTracker3 point tracker (offline or online), CPU or GPU.

    weights: a local .pth (or folder holding scaled_offline.pth / scaled_online.pth), the hub id
    "facebook/cotracker3", "random" (untrained, seeded by `seed`) or None (the torch.hub cache).
    resolution (H, W): the model's input size, multiples of 32. iters: refinement iterations.
    chunk_len / overlap: offline chunking. support_grid: an S x S grid of extra points tracked with the
    queries for context (official defaults: 6 offline, 0 online). threshold: visibility threshold.
    repo: a co-tracker checkout to import the package from.
    """

    name = "cotracker"

    def __init__(self, weights: str | os.PathLike | None = None, mode: str = "offline", device: str | None = None,
                 resolution: tuple[int, int] = (384, 512), iters: int = 6, chunk_len: int = 60, overlap: int = 8,
                 support_grid: int | None = None, threshold: float | None = None,
                 repo: str | os.PathLike | None = None, seed: int = 0):
        if mode not in WINDOWS:
            raise ValueError(f"mode must be 'offline' or 'online', got {mode!r}")
        resolution = tuple(int(v) for v in resolution)
        if len(resolution) != 2 or any(v < 32 or v % 32 for v in resolution):
            raise ValueError(f"resolution must be (H, W) multiples of 32, got {resolution}")
        if not 2 <= chunk_len or not 1 <= overlap < chunk_len / 2:
            raise ValueError(f"need chunk_len >= 2 and 1 <= overlap < chunk_len / 2, got {chunk_len}, {overlap}")
        import_cotracker(repo)
        import torch
        from cotracker.models.core.cotracker.cotracker3_offline import CoTrackerThreeOffline
        from cotracker.models.core.cotracker.cotracker3_online import CoTrackerThreeOnline

        self.torch = torch
        self.mode, self.resolution, self.iters = mode, resolution, int(iters)
        self.chunk_len, self.overlap = int(chunk_len), int(overlap)
        self.support_grid = (6 if mode == "offline" else 0) if support_grid is None else int(support_grid)
        self.threshold = THRESHOLDS[mode] if threshold is None else float(threshold)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        cls = CoTrackerThreeOffline if mode == "offline" else CoTrackerThreeOnline
        self.weights = "random" if weights == "random" else str(_checkpoint_path(weights, mode))
        with torch.random.fork_rng(devices=[]):  # seeded random init without touching the global RNG
            torch.manual_seed(seed)
            model = cls(stride=4, corr_radius=3, window_len=WINDOWS[mode], model_resolution=resolution)
        if weights != "random":
            state = torch.load(self.weights, map_location="cpu", weights_only=True)
            model.load_state_dict(state.get("model", state))
        self.model = model.eval().to(self.device)

    # --- tensors in model space -------------------------------------------------------------------
    def _frames(self, frames: np.ndarray) -> Any:
        """uint8 (T, H, W, 3) -> float (T, 3, h, w) in [0, 255] at the model resolution, on the device."""
        torch = self.torch
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device).permute(0, 3, 1, 2).float()
        return torch.nn.functional.interpolate(x, size=self.resolution, mode="bilinear", align_corners=True)

    def _scale(self, shape: tuple[int, int]) -> np.ndarray:
        """Factor (2,) from frame pixels to model pixels (corner-aligned, like the official predictors)."""
        h, w = shape
        return np.array([(self.resolution[1] - 1) / max(w - 1, 1), (self.resolution[0] - 1) / max(h - 1, 1)], np.float32)

    def _model_queries(self, queries: np.ndarray, shape: tuple[int, int]) -> Any:
        """queries (N, 3) frame px -> (1, N + S*S, 3) model px with the support grid appended at t=0."""
        from cotracker.models.core.model_utils import get_points_on_a_grid

        torch = self.torch
        q = queries.astype(np.float32).copy()
        q[:, 1:] *= self._scale(shape)
        q = torch.from_numpy(q).to(self.device)[None]
        if self.support_grid:
            grid = get_points_on_a_grid(self.support_grid, self.resolution, device=self.device)
            q = torch.cat([q, torch.cat([torch.zeros_like(grid[..., :1]), grid], dim=-1)], dim=1)
        return q

    # --- offline ----------------------------------------------------------------------------------
    def _offline_chunk(self, frames: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One model call: frames uint8 (T, H, W, 3), queries (M, 3) -> points (T, M, 2) px, visible (T, M)."""
        with self.torch.no_grad():
            coords, vis, _, _ = self.model(video=self._frames(frames)[None], queries=self._model_queries(queries, frames.shape[1:3]),
                                           iters=self.iters)
        m = len(queries)
        points = coords[0, :, :m].float().cpu().numpy() / self._scale(frames.shape[1:3])
        return points, vis[0, :, :m].float().cpu().numpy() > self.threshold

    def _track_offline(self, video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        t_, n = len(video), len(queries)
        points = np.broadcast_to(queries[None, :, 1:], (t_, n, 2)).copy()
        visible = np.zeros((t_, n), bool)
        anchors = queries.copy()
        start, calls = 0, 0
        while True:
            end = min(start + self.chunk_len, t_)
            sel = np.flatnonzero((anchors[:, 0] >= start) & (anchors[:, 0] < end))
            if sel.size:
                q = anchors[sel].copy()
                q[:, 0] -= start
                pts, vis = self._offline_chunk(video[start:end], q)
                calls += 1
                write = np.arange(end - start)[:, None] >= q[None, :, 0]  # (T_chunk, M): from each anchor on
                block_p, block_v = points[start:end, sel], visible[start:end, sel]
                block_p[write], block_v[write] = pts[write], vis[write]
                points[start:end, sel], visible[start:end, sel] = block_p, block_v
            if end == t_:
                break
            start = end - self.overlap
            # re-query every started point at its last visible frame of the overlap (else its last estimate)
            started = np.flatnonzero(anchors[:, 0] < end)
            vis_overlap = visible[start:end, started]
            last = np.where(vis_overlap.any(0), vis_overlap.shape[0] - 1 - np.argmax(vis_overlap[::-1], axis=0),
                            vis_overlap.shape[0] - 1) + start
            anchors[started, 0] = last
            anchors[started, 1:] = points[last, started]
        return points, visible, calls

    def track(self, video: np.ndarray, queries: np.ndarray) -> Tracks:
        """video uint8 (T, H, W, 3), queries float32 (N, 3) (t, x, y) -> Tracks (T, N).

        A point is reported at its query position and not visible before its query frame, and exactly
        at its query position (visible) on it.
        """
        video, queries = check_track_inputs(video, queries)
        if self.mode == "offline":
            points, visible, calls = self._track_offline(video, queries)
        else:
            points, visible, calls = self._track_online(video, queries)
        t = np.arange(len(video))[:, None]
        start = queries[None, :, 0].astype(int)
        before, on = t < start, t == start
        points = np.where((before | on)[..., None], queries[None, :, 1:], points)
        visible = (visible & ~before) | on
        return Tracks(points.astype(np.float32), visible, meta={"tracker": self.name, "mode": self.mode,
                                                               "model_calls": calls, "weights": self.weights})

    # --- online -----------------------------------------------------------------------------------
    def _track_online(self, video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Sliding windows over the clip; a frame keeps the estimate of the latest window covering it."""
        t_, n = len(video), len(queries)
        points = np.zeros((t_, n, 2), np.float32)
        visible = np.zeros((t_, n), bool)
        session = CoTrackerOnlineSession(self, video[0], queries)
        covered = 0
        for t in range(1, t_):
            done = session.push(video[t])
            if done is not None:
                first, pts, vis = done
                points[first:first + len(pts)], visible[first:first + len(pts)] = pts, vis
                covered = first + len(pts)
        if covered < t_:
            first, pts, vis = session.window_start, *session.run(commit=False)
            points[first:first + len(pts)], visible[first:first + len(pts)] = pts, vis
        return points, visible, session.calls

    def start(self, frame: np.ndarray, queries: np.ndarray) -> CoTrackerOnlineSession:
        """First frame uint8 (H, W, 3), queries (N, 3) -> an online session (requires mode='online')."""
        if self.mode != "online":
            raise ValueError("streaming needs the sliding-window model: create the tracker with mode='online'")
        return CoTrackerOnlineSession(self, frame, queries)


class CoTrackerOnlineSession(QuerySession):
    """Streaming CoTracker3: each step runs the current window (up to 16 frames, hop 8) on the newest frame.

    When the window is full it is committed (the model's state advances by the hop); in between, the
    partial window is evaluated on a copy of the state (the model pads it with the last frame), so each
    frame gets an estimate at once. Memory: 16 frames plus O(N) state, whatever the video length.
    """

    _STATE = ("online_ind", "online_track_feat", "online_track_support", "online_coords_predicted",
              "online_vis_predicted", "online_conf_predicted")

    def __init__(self, tracker: CoTrackerTracker, frame: np.ndarray, queries: np.ndarray):
        super().__init__(frame, queries)
        self.tracker = tracker
        self.model = tracker.model
        self.model.init_video_online_processing()
        self.window = self.model.window_len
        self.hop = self.window // 2
        self.frames = deque([tracker._frames(frame[None])[0]], maxlen=self.window)
        self.window_start = 0  # absolute index of the current window's first frame
        self.base = 0  # absolute index of the model state's frame 0 (moves as old state is dropped)
        self.queries = tracker._model_queries(np.concatenate([self.start_frames[:, None], self.query_xy], 1), self.shape)
        self.calls = 0

    def _snapshot(self) -> dict[str, Any]:
        def clone(v):
            if isinstance(v, list):
                return [clone(x) for x in v]
            return v.clone() if hasattr(v, "clone") else v

        return {k: clone(getattr(self.model, k)) for k in self._STATE}

    def run(self, commit: bool) -> tuple[np.ndarray, np.ndarray]:
        """Run the window [window_start, t] -> points (L, N, 2) px, visible (L, N) for its frames."""
        torch = self.tracker.torch
        length = self.t - self.window_start + 1
        chunk = torch.stack(list(self.frames)[-length:])[None]
        queries = self.queries.clone()
        queries[..., 0] -= self.base
        saved = None if commit else self._snapshot()
        first = self.model.online_ind
        with torch.no_grad():
            coords, vis, conf, _ = self.model(video=chunk, queries=queries, iters=self.tracker.iters, is_online=True)
        self.calls += 1
        n = len(self.query_xy)
        points = coords[0, first:first + length, :n].float().cpu().numpy() / self.tracker._scale(self.shape)
        visible = (vis * conf)[0, first:first + length, :n].float().cpu().numpy() > self.tracker.threshold
        if saved is not None:
            for k, v in saved.items():
                setattr(self.model, k, v)
        else:
            self.window_start += self.hop
            drop = self.model.online_ind - self.hop  # keep just the frames the next window reads
            if drop > 0:
                self.model.online_ind -= drop
                for k in ("online_coords_predicted", "online_vis_predicted", "online_conf_predicted"):
                    setattr(self.model, k, getattr(self.model, k)[:, drop:])
                self.base += drop
        return points, visible

    def push(self, frame: np.ndarray) -> tuple[int, np.ndarray, np.ndarray] | None:
        """Add a frame; when it fills the window, commit it -> (first frame index, points, visible)."""
        frame = self._next_frame(frame)
        self._activate()
        self.frames.append(self.tracker._frames(frame[None])[0])
        if self.t - self.window_start + 1 == self.window:
            first = self.window_start
            return (first, *self.run(commit=True))
        return None

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """frame uint8 (H, W, 3) -> (points float32 (N, 2), visible bool (N,)) for this frame."""
        done = self.push(frame)
        points, visible = done[1:] if done is not None else self.run(commit=False)
        self.points = np.where(self.active[:, None], points[-1], self.query_xy).astype(np.float32)
        self.visible = self.active & visible[-1]
        self._activate()
        return self._output()
