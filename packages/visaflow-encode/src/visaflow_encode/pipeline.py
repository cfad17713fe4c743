"""The ViSA-Flow pipeline: ground -> segment -> sample points -> track -> Eq. 1 mask -> Eq. 2 modulate -> encode.

`FlowPipeline` runs offline over a whole clip; `StreamingFlow` runs frame by frame for closed-loop
control (implements `visaflow_core.Featurizer`). Grounders, segmenters, trackers and encoders are
any objects following visaflow_core's Protocols, usually built by name through the registry.

Ablations are switches on this one path:
- `use_segmentation=False` (w/o Seg): no grounding or segmentation; `num_points` query points on a
  regular grid over the whole image are tracked and amplified with the same r and alpha. (The paper
  writes "alpha=0" for this row; pass alpha=0 as well to encode the raw frames, z = phi(o_t).)
- tracker "static" (w/o Trace): the frame-0 points are held, so the frame-0 mask is held.
- `manipulator=False` (w/o Hand): manipulator phrases are removed from the entity list.

Fallbacks: an entity that is not detected (or whose mask is empty) is dropped with a warning and the
points go to the remaining entities; with none left the whole-image grid is used (warning recorded); frames
where every point is lost get no amplification (warning recorded);
points a tracker loses are marked invisible and do not light the mask.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import numpy as np
from visaflow_core import Clip, EntitySegmentation, Tracks, registry
from visaflow_core.contracts import check_image, check_video
from visaflow_core.entities import entities
from visaflow_core.sampling import sample_points

from visaflow_encode.mask import amplification_mask, best_of, modulate

#: Default mask radius r in pixels of the input frame (200x200 rgb_static: one 16-px ViT patch is 14 px there).
DEFAULT_RADIUS = 4.0
#: Default amplification factor alpha: amplified pixels are doubled, saturating at 255.
DEFAULT_ALPHA = 1.0
#: Default number of query points per clip (split equally over the grounded entities).
DEFAULT_NUM_POINTS = 256
#: Frames per call of Eq. 1 / Eq. 2 and of the encoder (`encode` and `prepare` must cut a clip the same way, so that
#: the encoder sees the same batches on both paths).
CHUNK = 32

#: Phrases treated as the manipulator (dropped by manipulator=False).
MANIPULATOR_PHRASES = frozenset({"gripper", "robot gripper", "hand", "hands", "robot arm", "arm", "robot"})

EntitiesFn = Callable[..., list[str]]


class FlowPipeline:
    """Clip -> ViSA-Flow features z float32 (T, n_tokens, D) plus the tracks behind them.

    grounder/segmenter/tracker/encoder: Protocol objects (see `from_registry`). radius r (px) and alpha
    as in Eq. 1/2. entities: callable (instruction, domain[, placeholders=...]) -> phrases (placeholders
    are passed when a clip's meta carries them, as Something-Something-V2 labels do); None uses
    visaflow's entity parser, `visaflow_core.entities.entities`.
    """

    def __init__(self, grounder: Any, segmenter: Any, tracker: Any, encoder: Any, *,
                 radius: float = DEFAULT_RADIUS, alpha: float = DEFAULT_ALPHA, num_points: int = DEFAULT_NUM_POINTS,
                 use_segmentation: bool = True, manipulator: bool = True, entities: EntitiesFn | None = None,
                 min_score: float = 0.0, gripper: bool = False):
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        if radius < 0 or alpha < 0:
            raise ValueError(f"radius and alpha must be >= 0, got radius={radius}, alpha={alpha}")
        if use_segmentation and (grounder is None or segmenter is None):
            raise ValueError("a grounder and a segmenter are needed unless use_segmentation=False")
        self.grounder, self.segmenter, self.tracker, self.encoder = grounder, segmenter, tracker, encoder
        self.radius, self.alpha, self.num_points = float(radius), float(alpha), int(num_points)
        self.use_segmentation, self.manipulator = bool(use_segmentation), bool(manipulator)
        self.entities_fn, self.min_score = entities, float(min_score)
        self.gripper = bool(gripper)

    @classmethod
    def from_registry(cls, grounder: str = "sim", segmenter: str = "sim", tracker: str = "lk", encoder: str = "mae",
                      grounder_options: dict | None = None, segmenter_options: dict | None = None,
                      tracker_options: dict | None = None, encoder_options: dict | None = None,
                      **kwargs: Any) -> FlowPipeline:
        """Build every stage by plugin name (`registry.create(kind, name, **options)`); kwargs go to __init__."""
        use_seg = kwargs.get("use_segmentation", True)
        return cls(
            registry.create("grounder", grounder, **(grounder_options or {})) if use_seg else None,
            registry.create("segmenter", segmenter, **(segmenter_options or {})) if use_seg else None,
            registry.create("tracker", tracker, **(tracker_options or {})),
            registry.create("encoder", encoder, **(encoder_options or {})),
            **kwargs,
        )

    # -- grounding ---------------------------------------------------------------------------------

    def phrases(self, instruction: str, domain: str, placeholders: Sequence[str] | None = None) -> list[str]:
        """Entity phrases to ground for this instruction (manipulator first unless manipulator=False)."""
        parse = self.entities_fn if self.entities_fn is not None else entities
        hints = {} if placeholders is None else {"placeholders": list(placeholders)}
        found = list(parse(instruction, domain, **hints))
        if not self.manipulator:
            found = [p for p in found if p.lower() not in MANIPULATOR_PHRASES]
        return list(dict.fromkeys(found))

    def queries(self, frame: np.ndarray, instruction: str, domain: str = "robot",
                segmentation: EntitySegmentation | None = None,
                placeholders: Sequence[str] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Ground, segment and sample on frame uint8 (H, W, 3) -> queries float32 (N, 3) (t=0, x, y), info.

        info: phrases asked, entities found, points per entity (in query order), frame size (H, W), warnings.
        """
        frame = check_image(frame, "frame")
        h, w = frame.shape[:2]
        seg0 = segmentation.frame(0) if segmentation is not None else None
        info: dict[str, Any] = {"phrases": [], "entities": [], "points_per_entity": [], "frame_size": [h, w],
                                "warnings": []}
        masks: list[np.ndarray] = []
        if self.use_segmentation:
            phrases = self.phrases(instruction, domain, placeholders)
            info["phrases"] = phrases
            context = {"segmentation": seg0} if seg0 is not None else {}
            detections = self.grounder.ground(frame, phrases, **context) if phrases else []
            best: dict[str, Any] = {}
            for det in detections:
                if det.score >= self.min_score and (det.phrase not in best or det.score > best[det.phrase].score):
                    best[det.phrase] = det
            kept = [best[p] for p in phrases if p in best]
            for p in phrases:
                if p not in best:
                    info["warnings"].append(f"entity {p!r} not detected")
            if kept:
                boxes = np.array([d.box for d in kept], dtype=np.float32)
                seg_masks = np.asarray(self.segmenter.segment(frame, boxes, phrases=[d.phrase for d in kept], **context))
                if seg_masks.shape != (len(kept), h, w):
                    raise ValueError(f"segmenter returned masks of shape {seg_masks.shape}, expected {(len(kept), h, w)}")
                for det, m in zip(kept, seg_masks.astype(bool)):
                    if m.any():
                        masks.append(m)
                        info["entities"].append(det.phrase)
                    else:
                        info["warnings"].append(f"entity {det.phrase!r} has an empty mask")
            if not masks:
                info["warnings"].append("no entity grounded: points on a grid over the whole image")
        if not masks:
            masks = [np.ones((h, w), dtype=bool)]
            info["entities"] = ["<whole image>"]
        # equal shares (the first num_points % K entities get one more); a mask smaller than its share gives
        # all its pixels and the rest is not redistributed, so the points equal those of earlier runs
        shares = [self.num_points // len(masks) + (i < self.num_points % len(masks)) for i in range(len(masks))]
        queries = [sample_points(m, n, strategy="raster") if n else np.zeros((0, 3), np.float32)
                   for m, n in zip(masks, shares)]
        info["points_per_entity"] = [len(q) for q in queries]
        return np.concatenate(queries), info

    # -- offline -----------------------------------------------------------------------------------

    def track(self, frames: np.ndarray, instruction: str, domain: str = "robot",
              segmentation: EntitySegmentation | None = None,
              placeholders: Sequence[str] | None = None,
              ground_lock: AbstractContextManager | None = None) -> tuple[Tracks, dict[str, Any]]:
        """frames uint8 (T, H, W, 3) -> Tracks (T, N) of points grounded on frame 0, info (grounded under ground_lock)."""
        frames = check_video(frames, "frames")
        with ground_lock if ground_lock is not None else nullcontext():
            queries, info = self.queries(frames[0], instruction, domain, segmentation, placeholders)
        tracks = self.tracker.track(frames, queries)
        if tracks.points.shape != (len(frames), len(queries), 2):
            raise ValueError(f"tracker returned points {tracks.points.shape}, expected {(len(frames), len(queries), 2)}")
        return tracks, info

    def modulated(self, frames: np.ndarray, tracks: Tracks, chunk: int = CHUNK) -> np.ndarray:
        """Eq. 1 + Eq. 2: frames uint8 (T, H, W, 3), tracks (T, N) -> the modulated frames float32 (T, H, W, 3)."""
        frames = check_video(frames, "frames")
        size = frames.shape[1:3]
        out = np.empty(frames.shape, np.float32)
        for i in range(0, len(frames), chunk):
            sl = slice(i, i + chunk)
            modulate(frames[sl], amplification_mask(tracks.points[sl], tracks.visible[sl], size, self.radius, bool),
                     self.alpha, out=out[sl])
        return out

    def encode(self, frames: np.ndarray, chunk: int = CHUNK) -> np.ndarray:
        """phi in chunks: frames (T, H, W, 3) in [0, 255] -> z float32 (T, n_tokens, D)."""
        return np.concatenate([self.encoder.encode(frames[i:i + chunk]) for i in range(0, len(frames), chunk)])

    def _split(self) -> bool:
        """Whether the encoder runs its preprocessing apart from its network (FrozenEncoder's preprocess +
        encode_batches), so that `prepare` can do the former."""
        return callable(getattr(self.encoder, "preprocess", None)) and callable(getattr(self.encoder, "encode_batches", None))

    def gripper_features(self, frames: np.ndarray, chunk: int = CHUNK) -> np.ndarray:
        """phi on the gripper camera, unmodulated: frames uint8 (T, h, w, 3) -> z_gripper float32 (T, n_tokens, D)."""
        return self.encode(check_video(frames, "rgb_gripper"), chunk)

    def prepare(self, clip: Clip, ground_lock: AbstractContextManager | None = None) -> dict[str, Any]:
        """Everything before the encoder's network (grounding, tracking, Eq. 1, Eq. 2 and, for an encoder with
        `preprocess`, its resizing and normalisation) -> {"modulated": float32 (T, H, W, 3) or "encoder_input": its
        batches, "tracks": Tracks (T, N), "info"}; `finish` encodes it. `extract` runs the next clips' `prepare` in
        threads while this clip is encoded (OpenCV and torch release the GIL); ground_lock, held around grounding
        and segmentation, lets several threads prepare at once (SAM's predictor keeps the image it was set)."""
        tracks, info = self.track(clip.frames, clip.instruction, clip.domain, clip.segmentation,
                                  clip.meta.get("placeholders"), ground_lock)
        modulated = self.modulated(clip.frames, tracks)
        if not self._split():
            return {"modulated": modulated, "tracks": tracks, "info": info}
        batches = [x for i in range(0, len(modulated), CHUNK) for x in self.encoder.preprocess(modulated[i:i + CHUNK])]
        return {"encoder_input": batches, "tracks": tracks, "info": info}

    def finish(self, clip: Clip, prepared: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """`prepare`'s output for `clip` -> (arrays, info), as `__call__`."""
        tracks, info = prepared["tracks"], prepared["info"]
        z = (self.encoder.encode_batches(prepared["encoder_input"]) if "encoder_input" in prepared
             else self.encode(prepared["modulated"]))
        arrays = {"z": z, "points": tracks.points, "visible": tracks.visible}
        if self.gripper and "rgb_gripper" in clip.extras:
            arrays["z_gripper"] = self.gripper_features(np.asarray(clip.extras["rgb_gripper"]))
        info["visible_fraction"] = float(tracks.visible.mean()) if tracks.visible.size else 0.0
        lost = np.flatnonzero(~tracks.visible.any(axis=1)) if tracks.visible.size else np.array([], int)
        if len(lost):
            info["warnings"].append(f"all points lost in {len(lost)} of {len(clip.frames)} frames (first: frame "
                                    f"{int(lost[0])}): Eq. 1's mask is empty there, so z encodes the raw frame")
        return arrays, info

    def __call__(self, clip: Clip) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """One clip -> (arrays, info). arrays: z float32 (T, n_tokens, D), points float32 (T, N, 2), visible bool
        (T, N) and, with `gripper` on a clip that has extras["rgb_gripper"], z_gripper float32 (T, n_tokens, D)."""
        return self.finish(clip, self.prepare(clip))

    def timings(self, clip: Clip, repeats: int = 3) -> dict[str, float]:
        """Seconds per stage on `clip` (best of `repeats`) and the overhead of the full pipeline over
        encoding the raw frames: overhead = (ground + track + mask + modulate + encode) / encode(raw) - 1."""
        def best(fn):
            return best_of(fn, repeats)

        frames = clip.frames
        t_ground, (queries, _) = best(lambda: self.queries(frames[0], clip.instruction, clip.domain, clip.segmentation))
        t_track, tracks = best(lambda: self.tracker.track(frames, queries))
        t_mask, m = best(lambda: amplification_mask(tracks.points, tracks.visible, frames.shape[1:3], self.radius))
        t_mod, modulated = best(lambda: modulate(frames, m, self.alpha))
        t_enc, _ = best(lambda: self.encoder.encode(modulated))
        t_raw, _ = best(lambda: self.encoder.encode(frames))
        total = t_ground + t_track + t_mask + t_mod + t_enc
        return {"ground_s": t_ground, "track_s": t_track, "mask_s": t_mask, "modulate_s": t_mod, "encode_s": t_enc,
                "encode_raw_s": t_raw, "total_s": total, "overhead": total / t_raw - 1.0}

    def config(self) -> dict[str, Any]:
        """The settings that change z (stored as feature-store meta)."""
        return {"radius": self.radius, "alpha": self.alpha, "num_points": self.num_points,
                "use_segmentation": self.use_segmentation, "manipulator": self.manipulator, "gripper": self.gripper,
                "n_tokens": getattr(self.encoder, "n_tokens", None), "dim": getattr(self.encoder, "dim", None)}


class StreamingFlow:
    """Closed-loop ViSA-Flow features (visaflow_core.Featurizer): reset on frame 0, then step frame by frame.

    Memory stays constant (one tracking session, one frame at a time). `step(frame, instruction=...)`
    with a new instruction re-grounds on that frame.
    """

    def __init__(self, pipeline: FlowPipeline, domain: str = "robot"):
        self.pipeline, self.domain = pipeline, domain
        self.instruction: str | None = None
        self.info: dict[str, Any] = {}
        self._session = None
        self._size: tuple[int, int] | None = None
        #: the points (N, 2) and visibility (N,) behind the last z, for drawing what the policy saw
        self.last_points: np.ndarray | None = None
        self.last_visible: np.ndarray | None = None

    def _encode(self, frame: np.ndarray, points: np.ndarray, visible: np.ndarray) -> np.ndarray:
        self.last_points, self.last_visible = points, visible
        m = amplification_mask(points[None], visible[None], frame.shape[:2], self.pipeline.radius)
        return self.pipeline.encoder.encode(modulate(frame[None], m, self.pipeline.alpha))[0]

    def reset(self, frame: np.ndarray, instruction: str, **context: Any) -> np.ndarray:
        """frame uint8 (H, W, 3), instruction; context: segmentation, domain, placeholders -> z_0 (n_tokens, D)."""
        frame = check_image(frame, "frame")
        domain = context.get("domain", self.domain)
        queries, self.info = self.pipeline.queries(frame, instruction, domain, context.get("segmentation"),
                                                   context.get("placeholders"))
        self._session = self.pipeline.tracker.start(frame, queries)
        self.instruction, self._size = instruction, frame.shape[:2]
        return self._encode(frame, queries[:, 1:], np.ones(len(queries), dtype=bool))

    def encode_gripper(self, frame: np.ndarray) -> np.ndarray:
        """Gripper-camera frame uint8 (h, w, 3) -> z_gripper float32 (n_tokens, D), as `FlowPipeline.gripper_features`."""
        return self.pipeline.gripper_features(check_image(frame, "rgb_gripper")[None])[0]

    def step(self, frame: np.ndarray, **context: Any) -> np.ndarray:
        """Next frame uint8 (H, W, 3) -> z_t (n_tokens, D); context instruction=... re-grounds when it changed."""
        instruction = context.pop("instruction", None)
        if self._session is None or (instruction is not None and instruction != self.instruction):
            if instruction is None:
                raise RuntimeError("StreamingFlow.step called before reset(frame, instruction)")
            return self.reset(frame, instruction, **context)
        frame = check_image(frame, "frame")
        if frame.shape[:2] != self._size:
            raise ValueError(f"frame size {frame.shape[:2]} differs from the reset frame {self._size}")
        points, visible = self._session.step(frame)
        return self._encode(frame, np.asarray(points, np.float32), np.asarray(visible, bool))
