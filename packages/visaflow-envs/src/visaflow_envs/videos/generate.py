"""Render hand-object interaction clips with pybullet's TinyRenderer and write them in SthV2's layout.

Two kinds: "sthv2" (this module: scripted hand-object interactions in SthV2-like scenes) and
"playtable" (`videos.playtable`: a hand doing the playtable's tasks); both go through `generate_videos`.

Output folder (what Something-Something-V2 ships, plus one sidecar per clip):

    <out>/<id>.webm              VP9, `fps` frames per second, H x W RGB
    <out>/<id>.seg.npz           ids int16 (T, H, W) entity ids (0 = background), names = JSON {id: name}
    <out>/train.json             [{"id", "label", "template", "placeholders"}, ...] (+ "task" for playtable)
    <out>/validation.json        same schema
    <out>/labels.json            {template without brackets: "class index"}
    <out>/generator.json         settings, counts and timings of the run

Each clip is a pure function of (seed, index): clip `index` draws from `numpy.random.default_rng([seed,
index, attempt])`, so the output does not depend on the number of workers, and a rerun into the same
folder keeps the clips already there.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from visaflow_core.datasets.sthv2 import sidecar_path, write_index, write_sidecar

from visaflow_envs.videos import scene
from visaflow_envs.videos.actions import PLANNERS, TEMPLATES, Plan
from visaflow_envs.videos.hand import Hand, HandStyle

#: entity ids in the masks: 1 = "hand", then 2, 3, ... = the clip's placeholders in order
HAND_ID = 1
MAX_ATTEMPTS = 8
FORMAT_VERSION = 1


@dataclass(frozen=True)
class GeneratorConfig:
    """Frame size (H, W), frame rate, clip length range [min, max] and the base seed."""

    seed: int = 0
    size: tuple[int, int] = (200, 200)
    fps: float = 12.0
    frames: tuple[int, int] = (24, 32)

    def __post_init__(self) -> None:
        h, w = self.size
        if h < 32 or w < 32:
            raise ValueError(f"frame size must be at least 32x32, got {h}x{w}")
        lo, hi = self.frames
        if not 12 <= lo <= hi:
            raise ValueError(f"clip length range must satisfy 12 <= min <= max, got {self.frames}")
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")

    def as_dict(self) -> dict:
        return {"seed": self.seed, "size": list(self.size), "fps": self.fps, "frames": list(self.frames),
                "format_version": FORMAT_VERSION}


@dataclass
class Script:
    """Everything random about one clip, drawn before any rendering."""

    plan: Plan
    style: HandStyle
    camera: scene.Camera
    lighting: scene.Lighting
    shake: np.ndarray  # (T, 2) int hand-held camera shake: image shift (dy, dx) px
    table: tuple  # (texture index, rgba)
    wall: tuple
    wall_y: float
    distractors: list[tuple[scene.ObjectSpec, np.ndarray, float]]
    object_textures: dict[int, tuple]  # entity index -> (texture index, rgba) for textured objects
    noise: float
    gain: float
    gamma: float
    index: int
    attempt: int


def sample_script(config: GeneratorConfig, index: int, attempt: int, n_textures: int) -> Script:
    """Draw clip `index`'s action, objects, hand, scene, camera and lights (no rendering)."""
    rng = np.random.default_rng([config.seed, index, attempt])
    n = int(rng.integers(config.frames[0], config.frames[1] + 1))
    planner = list(TEMPLATES.values())[rng.integers(len(TEMPLATES))]
    style = HandStyle.sample(rng)
    plan = PLANNERS[planner](rng, n, style)

    points = np.concatenate([o.pos for o in plan.objects] + [o.pos + [0, 0, o.spec.height] for o in plan.objects]
                            + [plan.hand.pos[n // 4:]])
    lo, hi = points.min(0), points.max(0)
    centre = (lo + hi) / 2
    radius = max(0.14, 0.5 * float(np.linalg.norm(hi - lo)) + 0.05)
    camera = scene.Camera.sample(rng, centre, radius)
    # hand-held shake: a smooth random walk of the image, whole pixels (the background is rendered once)
    walk = np.zeros((n, 2))
    for t in range(1, n):
        walk[t] = 0.85 * walk[t - 1] + rng.normal(0, camera.shake, 2)
    shake = np.round(walk).astype(int)

    def texture(kinds: tuple[str, ...], rgb=None) -> tuple:
        kind = kinds[rng.integers(len(kinds))]
        per_kind = n_textures // len(scene.TexturePool.KINDS)
        idx = scene.TexturePool.KINDS.index(kind) * per_kind + int(rng.integers(per_kind))
        colour = rng.uniform(0.3, 1.0, 3) if rgb is None else np.clip(np.asarray(rgb) + rng.normal(0, 0.06, 3), 0, 1)
        return idx, (*colour.tolist(), 1.0)

    woods = ([0.75, 0.55, 0.35], [0.45, 0.3, 0.18], [0.9, 0.8, 0.62], [0.3, 0.2, 0.12])
    if rng.random() < 0.5:
        table = texture(("wood",), woods[rng.integers(len(woods))])
    else:
        table = texture(scene.TexturePool.KINDS)
    wall = texture(scene.TexturePool.KINDS, rng.uniform(0.45, 1.0, 3))
    wall_y = float(centre[1] + rng.uniform(0.35, 0.7))

    avoid = np.concatenate([o.pos[:, :2] for o in plan.objects] + [plan.hand.pos[n // 3:, :2]])
    reach = [max(o.spec.half) for o in plan.objects]
    distractors = []
    taken = set(plan.placeholders)
    for _ in range(int(rng.integers(0, 5))):
        free = [m for m in scene.MOVABLES if m not in taken]
        name = free[rng.integers(len(free))]
        spec = scene.movable(name, rng)
        for _try in range(20):
            pos = np.array([centre[0] + rng.uniform(-1.6, 1.6) * radius, centre[1] + rng.uniform(-0.8, 1.6) * radius, 0])
            gap = np.linalg.norm(avoid - pos[:2], axis=1).min()
            if pos[1] + max(spec.half) < wall_y and gap > max(spec.half) + max(reach) + 0.05 and all(
                np.linalg.norm(pos[:2] - p[:2]) > max(spec.half) + max(s.half) + 0.02 for s, p, _ in distractors
            ):
                distractors.append((spec, pos, float(rng.uniform(0, 2 * np.pi))))
                taken.add(name)
                break
    object_textures = {
        i: texture(("stripes", "dots", "checker", "noise", "marble"), o.spec.parts[0].rgba[:3])
        for i, o in enumerate(plan.objects) if o.spec.textured
    }
    return Script(
        plan=plan, style=style, camera=camera, lighting=scene.Lighting.sample(rng), shake=shake,
        table=table, wall=wall, wall_y=wall_y,
        distractors=distractors, object_textures=object_textures,
        noise=float(rng.uniform(0, 3.0)), gain=float(rng.uniform(0.85, 1.15)), gamma=float(rng.uniform(0.85, 1.15)),
        index=index, attempt=attempt,
    )


class Renderer:
    """One pybullet DIRECT client with the texture pool loaded; renders Scripts into frames and masks."""

    def __init__(self, config: GeneratorConfig):
        import pybullet as p

        self.p, self.config = p, config
        self.client = p.connect(p.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="visaflow-textures-")
        self.textures = scene.TexturePool(config.seed, Path(self._tmp.name)).load(self.client)

    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(self.client)
            self.client = None
        self._tmp.cleanup()

    def _visual(self, parts: list[scene.Part]) -> int:
        p = self.p
        kinds = {"box": p.GEOM_BOX, "cylinder": p.GEOM_CYLINDER, "capsule": p.GEOM_CAPSULE, "sphere": p.GEOM_SPHERE}
        return p.createVisualShapeArray(
            shapeTypes=[kinds[q.shape] for q in parts],
            halfExtents=[list(q.dims) if q.shape == "box" else [0, 0, 0] for q in parts],
            radii=[q.dims[0] if q.shape != "box" else 0 for q in parts],
            lengths=[q.dims[1] if q.shape in ("cylinder", "capsule") else 0 for q in parts],
            rgbaColors=[list(q.rgba) for q in parts],
            visualFramePositions=[list(q.pos) for q in parts],
            visualFrameOrientations=[list(q.orn) for q in parts],
            physicsClientId=self.client,
        )

    def _object(self, spec: scene.ObjectSpec, pos, yaw: float = 0.0) -> int:
        p = self.p
        quat = p.getQuaternionFromEuler([0, 0, yaw])
        if not spec.link_parts:
            return p.createMultiBody(0, -1, self._visual(spec.parts), list(pos), quat, physicsClientId=self.client)
        joint = p.JOINT_PRISMATIC if spec.joint == "prismatic" else p.JOINT_REVOLUTE
        return p.createMultiBody(
            0, -1, self._visual(spec.parts), list(pos), quat,
            linkMasses=[0.01], linkCollisionShapeIndices=[-1], linkVisualShapeIndices=[self._visual(spec.link_parts)],
            linkPositions=[list(spec.joint_pos)], linkOrientations=[[0, 0, 0, 1]],
            linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
            linkParentIndices=[0], linkJointTypes=[joint], linkJointAxis=[list(spec.joint_axis)],
            physicsClientId=self.client,
        )

    def _box(self, half, pos, tex: tuple) -> int:
        p = self.p
        body = p.createMultiBody(0, -1, p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(tex[1]),
                                                            physicsClientId=self.client),
                                 list(pos), physicsClientId=self.client)
        p.changeVisualShape(body, -1, textureUniqueId=self.textures[tex[0]], physicsClientId=self.client)
        return body

    def _snapshot(self, view, proj, light: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> rgb uint8 (H, W, 3), depth float32 (H, W) in [0, 1], segmentation int64 (H, W)."""
        p = self.p
        h, w = self.config.size
        _, _, rgba, depth, seg = p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            physicsClientId=self.client, **light,
        )
        return (np.reshape(rgba, (h, w, 4))[..., :3].astype(np.uint8), np.reshape(depth, (h, w)).astype(np.float32),
                np.reshape(seg, (h, w)).astype(np.int64))

    def render(self, script: Script) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
        """-> frames uint8 (T, H, W, 3), ids int16 (T, H, W), names {id: entity name}.

        Two passes: the static background (table, wall, distractors) is rendered once, then each
        frame renders only the hand and the entities and is composited over it by depth. A
        TinyRenderer frame costs about 1 us per covered pixel, so this is several times faster than
        rendering the whole scene per frame (the price: the hand casts no shadow on the table).
        """
        p, c = self.p, self.client
        h, w = self.config.size
        plan = script.plan
        view, proj = script.camera.matrices(w / h)
        light = script.lighting.kwargs()
        static = [
            self._box((1.4, 0.9, 0.02), (0, script.wall_y - 0.9, -0.02), script.table),
            self._box((2.0, 0.02, 1.2), (0, script.wall_y, 0.4), script.wall),
        ]
        static += [self._object(spec, pos, yaw) for spec, pos, yaw in script.distractors]
        try:
            bg_rgb, bg_depth, _ = self._snapshot(view, proj, light)
        finally:
            for body in static:
                p.removeBody(body, physicsClientId=c)

        hand = Hand(c, script.style)
        entities = [self._object(o.spec, o.pos[0]) for o in plan.objects]
        for i, tex in script.object_textures.items():
            p.changeVisualShape(entities[i], -1, textureUniqueId=self.textures[tex[0]], physicsClientId=c)

        # segmentation value (body + ((link + 1) << 24)) -> entity id
        lut = {hand.body + ((link + 1) << 24): HAND_ID for link in hand.skin_links}
        names = {HAND_ID: "hand"}
        for k, (body, track) in enumerate(zip(entities, plan.objects)):
            names[k + 2] = track.spec.name
            for link in track.spec.entity_links:
                lut[body + ((link + 1) << 24)] = k + 2
        keys = np.array(sorted(lut), dtype=np.int64)
        values = np.array([lut[k] for k in keys], dtype=np.int16)

        n = plan.hand.n
        frames = np.empty((n, h, w, 3), np.uint8)
        ids = np.zeros((n, h, w), np.int16)
        light = dict(light, shadow=0)
        try:
            for t in range(n):
                hand.set_pose(plan.hand.pos[t], plan.hand.quat[t], plan.hand.curl[t], plan.hand.thumb[t])
                for body, track in zip(entities, plan.objects):
                    p.resetBasePositionAndOrientation(body, track.pos[t].tolist(), track.quat[t].tolist(),
                                                      physicsClientId=c)
                    if track.spec.link_parts:
                        p.resetJointState(body, 0, float(track.joint[t]), physicsClientId=c)
                rgb, depth, seg = self._snapshot(view, proj, light)
                front = depth < bg_depth
                frames[t] = np.where(front[..., None], rgb, bg_rgb)
                pos = np.clip(np.searchsorted(keys, seg), 0, len(keys) - 1)
                ids[t] = np.where(front & (keys[pos] == seg), values[pos], 0)
        finally:
            for body in [hand.body, *entities]:
                p.removeBody(body, physicsClientId=c)
        frames, ids = _shake(frames, ids, script.shake)
        return _camera_response(frames, script, np.random.default_rng([self.config.seed, script.index, script.attempt])), ids, names


def _shake(frames: np.ndarray, ids: np.ndarray, shifts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shift frame t (and its ids) by shifts[t] = (dy, dx) px, repeating the border: a hand-held camera."""
    h, w = ids.shape[1:]
    rows, cols = np.arange(h), np.arange(w)
    for t, (dy, dx) in enumerate(shifts):
        if dy or dx:
            r, c = np.clip(rows - dy, 0, h - 1), np.clip(cols - dx, 0, w - 1)
            frames[t] = frames[t][r][:, c]
            ids[t] = ids[t][r][:, c]
    return frames, ids


def _camera_response(frames: np.ndarray, script: Script, rng: np.random.Generator) -> np.ndarray:
    """Exposure gain and gamma (a 256-entry table) plus uniform sensor noise of std `noise`: uint8 (T, H, W, 3)."""
    lut = np.clip((np.arange(256) / 255.0) ** script.gamma * script.gain * 255.0 + 0.5, 0, 255).astype(np.uint8)
    x = lut[frames]
    amplitude = round(script.noise * np.sqrt(3))
    if amplitude == 0:
        return x
    noisy = x.astype(np.int16) + rng.integers(-amplitude, amplitude + 1, frames.shape, dtype=np.int8)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def motion_report(ids: np.ndarray, names: dict[int, str], min_pixels: int = 20) -> dict[str, dict]:
    """Per entity name: fraction of frames it is visible in, and how far its mask moves.

    ids int (T, H, W). "shift" is the largest centroid displacement (px) from the first visible frame;
    "change" is 1 - IoU of its first and last visible masks (rotations move no centroid).
    """
    report = {}
    for eid, name in names.items():
        masks = ids == eid
        area = masks.reshape(len(ids), -1).sum(1)
        seen = np.flatnonzero(area >= min_pixels)
        if len(seen) == 0:
            report[name] = {"visible": 0.0, "shift": 0.0, "change": 0.0}
            continue
        cents = np.array([np.argwhere(masks[t]).mean(0) for t in seen])
        first, last = masks[seen[0]], masks[seen[-1]]
        iou = (first & last).sum() / max((first | last).sum(), 1)
        report[name] = {"visible": float(len(seen) / len(ids)),
                        "shift": float(np.linalg.norm(cents - cents[0], axis=1).max()),
                        "change": float(1 - iou)}
    return report


def problems(report: dict[str, dict]) -> list[str]:
    """Why a clip fails the bar (empty when it passes): every entity visible in most frames and moving."""
    out = []
    for name, r in report.items():
        if r["visible"] < 0.5:
            out.append(f"{name} visible in only {r['visible']:.0%} of frames")
        elif r["shift"] < 3.0 and r["change"] < 0.2:
            out.append(f"{name} barely moves (shift {r['shift']:.1f} px, mask change {r['change']:.2f})")
    return out


def render_clip(renderer: Renderer, index: int) -> tuple[np.ndarray, np.ndarray, dict[int, str], Script, dict]:
    """Sample and render clip `index`, retrying with the next attempt until every entity is visible and moves."""
    failures = []
    for attempt in range(MAX_ATTEMPTS):
        script = sample_script(renderer.config, index, attempt, len(renderer.textures))
        frames, ids, names = renderer.render(script)
        report = motion_report(ids, names)
        # the hand and the first placeholder must move; a container the object goes into may stay put
        moving = {"hand", names[2]}
        issues = problems({k: r for k, r in report.items() if k in moving})
        issues += [f"{k} visible in only {r['visible']:.0%} of frames"
                   for k, r in report.items() if k not in moving and r["visible"] < 0.5]
        if not issues:
            return frames, ids, names, script, report
        failures.append(f"attempt {attempt}: " + "; ".join(issues))
    raise RuntimeError(f"clip {index}: no attempt passed the visibility/motion check:\n" + "\n".join(failures))


_worker: Renderer | None = None


def _init_worker(config: GeneratorConfig) -> None:
    global _worker
    _worker = Renderer(config)


def _write_clip(args: tuple[int, str]) -> dict:
    """Render clip `index` and write <out>/<id>.webm + <id>.seg.npz (atomically) -> its entry and stats."""
    from visaflow_core.video import write_video

    index, out = args
    out = Path(out)
    clip_id = str(index + 1)
    start = time.perf_counter()
    frames, ids, names, script, report = render_clip(_worker, index)
    plan = script.plan
    entry = {"id": clip_id, "label": plan.label, "template": plan.template, "placeholders": list(plan.placeholders)}
    meta = {"generator": _worker.config.as_dict(), "index": index, "attempt": script.attempt, "entry": entry,
            "frames": len(frames), "motion": report}
    rendered = time.perf_counter()
    video = out / f"{clip_id}.webm"
    write_video(video, frames, fps=_worker.config.fps)
    write_sidecar(sidecar_path(video), ids, names, meta)
    return {"entry": entry, "render_s": rendered - start, "write_s": time.perf_counter() - rendered,
            "frames": len(frames), "attempt": script.attempt}


def _existing(out: Path, index: int, config: GeneratorConfig) -> dict | None:
    """The entry of a clip already written by a run with the same settings, else None."""
    clip_id = str(index + 1)
    video = out / f"{clip_id}.webm"
    seg = sidecar_path(video)
    if not (video.is_file() and seg.is_file()):
        return None
    try:
        with np.load(seg) as data:
            meta = json.loads(str(data["meta"]))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    return meta["entry"] if meta.get("generator") == config.as_dict() else None


def generate_videos(out: str | os.PathLike, n: int, seed: int = 0, val_fraction: float = 0.1,
                    size: tuple[int, int] = (200, 200), fps: float | None = None, frames: tuple[int, int] | None = None,
                    workers: int = 1, progress: bool | None = None, kind: str = "sthv2",
                    tasks: Sequence[str] | None = None, stride: int = 1, max_frames: int = 120) -> dict:
    """Generate `n` clips into `out` in SthV2's layout; returns the run summary written to generator.json.

    kind "sthv2": SthV2-like scenes (`fps`, default 12, and the clip length range `frames`, default
    (24, 32)). kind "playtable": a hand doing the playtable's tasks (`videos.playtable`): `tasks`
    (default its 8 articulated ones), every `stride`-th control step at 30 / stride fps, clips as long
    as the task takes up to `max_frames`. val_fraction of the clips (rounded, chosen by the seed) go to
    validation.json, the rest to train.json. workers > 1 renders in that many processes; the output is
    identical either way. progress: None shows a bar only on a terminal.
    """
    from tqdm import tqdm

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if kind == "sthv2":
        if tasks is not None or stride != 1 or max_frames != 120:
            raise ValueError("tasks, stride and max_frames are options of kind 'playtable'; "
                             "kind 'sthv2' takes fps and frames=(min, max)")
        config = GeneratorConfig(seed=seed, size=tuple(size), fps=12.0 if fps is None else fps,
                                 frames=(24, 32) if frames is None else tuple(frames))
        init, write, templates, desc = _init_worker, _write_clip, list(TEMPLATES), "hand videos"
    elif kind == "playtable":
        from visaflow_envs.videos import playtable

        if fps is not None or frames is not None:
            raise ValueError("kind 'playtable' runs at CALVIN's 30 Hz / stride and as long as the task takes: "
                             "give stride and max_frames, not fps or frames")
        config = playtable.PlaytableConfig(seed=seed, size=tuple(size), stride=stride, max_frames=max_frames,
                                           tasks=playtable.DEFAULT_TASKS if tasks is None else tuple(tasks))
        init, write, templates, desc = playtable.init_worker, playtable.write_clip, list(playtable.TEMPLATE_ORDER), \
            "playtable hand videos"
    else:
        raise ValueError(f"kind must be 'sthv2' or 'playtable', got {kind!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    entries: dict[int, dict] = {}
    todo = []
    for index in range(n):
        entry = _existing(out, index, config)
        if entry is None:
            todo.append(index)
        else:
            entries[index] = entry
    stats = []
    bar = tqdm(total=n, initial=n - len(todo), desc=desc, unit="clip",
               disable=(not progress) if progress is not None else None)
    jobs = [(i, str(out)) for i in todo]
    if workers == 1 or len(todo) <= 1:
        init(config)
        try:
            for job in jobs:
                stats.append(write(job))
                bar.update()
        finally:
            if kind == "sthv2":
                _worker.close()
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(workers, len(todo)), init, (config,)) as pool:
            for result in pool.imap(write, jobs):
                stats.append(result)
                bar.update()
    bar.close()
    for index, result in zip(todo, stats):
        entries[index] = result["entry"]

    order = np.random.default_rng([seed, 1]).permutation(n)
    n_val = round(n * val_fraction)
    val = set(order[:n_val].tolist())
    splits = {"train": [entries[i] for i in range(n) if i not in val],
              "validation": [entries[i] for i in range(n) if i in val]}
    write_index(out, splits, templates)

    elapsed = time.perf_counter() - start
    summary = {
        **config.as_dict(), "n": n, "val_fraction": val_fraction, "workers": workers,
        "train": len(splits["train"]), "validation": len(splits["validation"]),
        "rendered": len(stats), "reused": n - len(stats), "seconds": round(elapsed, 2),
        "seconds_per_clip": round(elapsed / max(len(stats), 1), 3) if stats else None,
        "render_s_per_frame": round(sum(s["render_s"] for s in stats) / max(sum(s["frames"] for s in stats), 1), 4),
        "retried_clips": sum(1 for s in stats if s["attempt"] > 0),
        "templates": {t: sum(e["template"] == t for e in entries.values()) for t in templates},
    }
    if kind == "playtable":
        summary["task_counts"] = {t: sum(e["task"] == t for e in entries.values()) for t in config.tasks}
        summary["frames_per_clip"] = round(sum(s["frames"] for s in stats) / len(stats), 1) if stats else None
    (out / "generator.json").write_text(json.dumps(summary, indent=1))
    return summary
