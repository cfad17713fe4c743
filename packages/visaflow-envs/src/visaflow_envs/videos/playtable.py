"""Human-hand videos of the playtable's own tasks: the scripted expert moves the objects, a hand replaces the robot.

Clip `index` (attempt `attempt`) draws from `numpy.random.default_rng([seed, index, attempt])`: a scene
(A-D), a task, a CALVIN start state (`calvin.recording._start_state`; preparatory tasks run unrecorded),
the hand's look (`HandStyle`), the desk and floor textures, the light and a camera pose jittered around
the env's static camera. The playtable env (registry name "playtable", built fresh for every attempt
so a clip never depends on the clips before it) runs the scripted expert; pybullet's physics moves the
drawer, sliding door, button, switch and blocks with the robot, whose links are made fully transparent
(TinyRenderer then draws none of their pixels and gives them no segmentation). Every `stride`-th control
step is rendered with the articulated `Hand` posed at the expert's tcp, fingers curling as the gripper
closes. Only clips that the task oracle judges successful within `max_frames` frames are kept.

Labels are real Something-Something-V2 templates (`TASK_LABELS`); the masks hold 1 = hand and 2.. the
placeholders' objects with their coupled parts under the env's entity names ("drawer", "drawer
handle", "slider", "button", "led", "switch", "lightbulb", "red block", ...), which the `sim` grounder
finds from the label's words.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from visaflow_core.entities import COUPLED, canonical_name
from visaflow_core.rotations import frame_matrix, mat_to_quat

from visaflow_envs.videos import scene as texture_scene
from visaflow_envs.videos.actions import TEMPLATES, fill_template
from visaflow_envs.videos.hand import Hand, HandStyle

#: the articulated tasks rendered by default
DEFAULT_TASKS = ("open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led",
                 "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb")
#: task -> (SthV2 template, placeholders); "{block}" is the block the task moves, "{other}" the block under /
#: beside it, "{colour} block" the block the task names
TASK_LABELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "open_drawer": ("Opening [something]", ("drawer",)),
    "close_drawer": ("Closing [something]", ("drawer",)),
    "move_slider_left": ("Pushing [something] from right to left", ("sliding door",)),
    "move_slider_right": ("Pushing [something] from left to right", ("sliding door",)),
    "turn_on_led": ("Pushing [something] so that it slightly moves", ("button",)),
    "turn_off_led": ("Pushing [something] so that it slightly moves", ("button",)),
    "turn_on_lightbulb": ("Moving [something] away from the camera", ("light switch",)),
    "turn_off_lightbulb": ("Moving [something] towards the camera", ("light switch",)),
    **{f"push_{c}_block_right": ("Pushing [something] from left to right", (f"{c} block",)) for c in ("red", "blue", "pink")},
    **{f"push_{c}_block_left": ("Pushing [something] from right to left", (f"{c} block",)) for c in ("red", "blue", "pink")},
    **{f"rotate_{c}_block_{side}": ("Twisting [something]", (f"{c} block",))
       for c in ("red", "blue", "pink") for side in ("right", "left")},
    **{f"lift_{c}_block_table": ("Lifting [something] up completely without letting it drop down", (f"{c} block",))
       for c in ("red", "blue", "pink")},
    **{f"lift_{c}_block_slider": ("Taking [something] out of [something]", (f"{c} block", "cabinet"))
       for c in ("red", "blue", "pink")},
    **{f"lift_{c}_block_drawer": ("Taking [something] out of [something]", (f"{c} block", "drawer"))
       for c in ("red", "blue", "pink")},
    "place_in_slider": ("Putting [something] into [something]", ("{block}", "cabinet")),
    "place_in_drawer": ("Putting [something] into [something]", ("{block}", "drawer")),
    "push_into_drawer": ("Putting [something] into [something]", ("{block}", "drawer")),
    "stack_block": ("Putting [something] onto [something]", ("{block}", "{other}")),
    "unstack_block": ("Moving [something] away from [something]", ("{block}", "{other}")),
}
#: labels.json's class order: the sthv2 kind's templates first (same indices), then this kind's others
TEMPLATE_ORDER: tuple[str, ...] = tuple(dict.fromkeys([*TEMPLATES, *(t for t, _ in TASK_LABELS.values())]))

HAND_ID = 1
MAX_ATTEMPTS = 8
FORMAT_VERSION = 1
EXPERT_NOISE = 0.05  # the robot demos' default (calvin.recording.record_dataset)
START_NOISE_CM = 4.0  # tcp start offset before the clip (calvin.recording.start_offset)
MAX_PREP_STEPS = 360
#: the hand's palm centre relative to the tcp in the hand frame (behind and above it: the fingers reach the tcp)
PALM_OFFSET = np.array([-0.075, 0.0, 0.035])
FINGER_PITCH = 0.35  # rad the fingers point down from horizontal


@dataclass(frozen=True)
class PlaytableConfig:
    """Frame size (H, W), the tasks drawn from, control-step stride, frame cap and the base seed."""

    seed: int = 0
    size: tuple[int, int] = (200, 200)
    tasks: tuple[str, ...] = DEFAULT_TASKS
    stride: int = 1
    max_frames: int = 120

    def __post_init__(self) -> None:
        h, w = self.size
        if h < 32 or w < 32:
            raise ValueError(f"frame size must be at least 32x32, got {h}x{w}")
        unknown = [t for t in self.tasks if t not in TASK_LABELS]
        if not self.tasks or unknown:
            raise ValueError(f"tasks must be CALVIN tasks, got unknown {unknown or 'none'}; known: {', '.join(TASK_LABELS)}")
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if self.max_frames < 2:
            raise ValueError(f"max_frames must be >= 2, got {self.max_frames}")

    @property
    def fps(self) -> float:
        """Frames per second: CALVIN's control rate over the stride."""
        from visaflow_envs.playtable.env import CONTROL_HZ

        return CONTROL_HZ / self.stride

    def as_dict(self) -> dict:
        return {"kind": "playtable", "seed": self.seed, "size": list(self.size), "tasks": list(self.tasks),
                "stride": self.stride, "max_frames": self.max_frames, "fps": self.fps, "format_version": FORMAT_VERSION}


@dataclass
class Look:
    """Everything random about one clip's appearance."""

    scene: str
    style: HandStyle
    eye: np.ndarray  # (3,) camera position m
    target: np.ndarray  # (3,) point looked at
    fov: float
    lighting: texture_scene.Lighting
    desk: tuple | None  # (texture kind, rgba) or None for the scene's own wood
    floor: tuple | None  # (texture kind, rgba) or None for pybullet's plane


def sample_look(rng: np.random.Generator) -> Look:
    """A scene, a hand, a camera pose jittered around the static camera, lights and textures."""
    from visaflow_envs.playtable.env import STATIC_CAMERA

    def texture() -> tuple:
        kind = texture_scene.TexturePool.KINDS[rng.integers(len(texture_scene.TexturePool.KINDS))]
        return kind, (*rng.uniform(0.3, 1.0, 3).tolist(), 1.0)

    light = texture_scene.Lighting.sample(rng)
    return Look(
        scene="ABCD"[rng.integers(4)],
        style=HandStyle.sample(rng),
        eye=np.array(STATIC_CAMERA["eye"]) + rng.normal(0, 0.08, 3),
        target=np.array(STATIC_CAMERA["target"]) + rng.normal(0, 0.03, 3),
        fov=float(STATIC_CAMERA["fov"] + rng.uniform(-1.5, 1.5)),
        lighting=texture_scene.Lighting(light.direction, light.colour, light.ambient, light.diffuse, light.specular,
                                        shadow=False),
        desk=texture() if rng.random() < 0.5 else None,
        floor=texture() if rng.random() < 0.5 else None,
    )


def hide_robot(env) -> None:
    """Make every link of the env's robot fully transparent: TinyRenderer draws and segments none of it."""
    p = env._p
    for link in range(-1, p.getNumJoints(env.robot, physicsClientId=env._cid)):
        p.changeVisualShape(env.robot, link, rgbaColor=[1, 1, 1, 0], physicsClientId=env._cid)


def hand_pose(robot_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """robot_obs (15,) -> palm centre (3,), quaternion (4,) and finger curl in [0, 1] of a hand doing the tcp's job.

    The fingers point away from the actor (+y, turned by the tcp's yaw from CALVIN's neutral pi/2) and
    FINGER_PITCH down, the back of the hand up; the curl follows the gripper width (0.08 m open).
    """
    yaw = float(robot_obs[5]) - math.pi / 2
    ahead = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    x = math.cos(FINGER_PITCH) * ahead - np.array([0, 0, math.sin(FINGER_PITCH)])
    z = math.sin(FINGER_PITCH) * ahead + np.array([0, 0, math.cos(FINGER_PITCH)])
    rot = frame_matrix(x, z)
    curl = 0.1 + 0.8 * float(np.clip(1 - robot_obs[6] / 0.08, 0, 1))
    return np.asarray(robot_obs[:3]) + rot @ PALM_OFFSET, mat_to_quat(rot), curl


def entity_names(placeholders: list[str]) -> list[str]:
    """Placeholders -> the env entity names their masks cover: each one's name, then its coupled part."""
    names: list[str] = []
    for phrase in placeholders:
        name = canonical_name(phrase)
        names += [name, *([COUPLED[name]] if name in COUPLED else [])]
    return list(dict.fromkeys(names))


def _moved_blocks(start: dict, end: dict) -> tuple[str, str]:
    """(the block that moved most, the block it touches at the start or end) as entity names ("red block")."""
    moved = max(start["blocks"], key=lambda b: np.linalg.norm(end["blocks"][b]["pos"] - start["blocks"][b]["pos"]))
    touching = (start["blocks"][moved]["contacts"] | end["blocks"][moved]["contacts"]) & set(start["blocks"])
    others = [b for b in start["blocks"] if b != moved]
    other = min(touching) if touching else min(others, key=lambda b: np.linalg.norm(
        end["blocks"][b]["pos"] - end["blocks"][moved]["pos"]))
    return moved.replace("_", " "), other.replace("_", " ")


def label(task: str, start: dict, end: dict) -> tuple[str, list[str]]:
    """The task's SthV2 template and its placeholders, the blocks filled in from the env's start / end info."""
    template, placeholders = TASK_LABELS[task]
    block, other = _moved_blocks(start, end)
    return template, [p.format(block=block, other=other) for p in placeholders]


class Renderer:
    """Renders the playtable with the robot hidden and a hand at the tcp into frames and entity masks."""

    def __init__(self, env, look: Look, size: tuple[int, int], rng: np.random.Generator):
        import pybullet as p

        self.p, self.env, self.size = p, env, size
        c = env._cid
        hide_robot(env)
        for body, tex in ((env.desk, look.desk), (env.floor_visual, look.floor)):
            if tex is not None:
                path = Path(env._tmp) / f"look_{body}.tga"
                texture_scene.write_tga(path, texture_scene.make_texture(tex[0], rng))
                p.changeVisualShape(body, -1, textureUniqueId=p.loadTexture(str(path), physicsClientId=c),
                                    rgbaColor=list(tex[1]), physicsClientId=c)
        self.hand = Hand(c, look.style)
        h, w = size
        self.view = p.computeViewMatrix(look.eye.tolist(), look.target.tolist(), [0, 0, 1])
        self.proj = p.computeProjectionMatrixFOV(look.fov, w / h, 0.5, 6.0)
        self.light = look.lighting.kwargs()
        self.skin = [self.hand.body + ((link + 1) << 24) for link in self.hand.skin_links]
        self.hand_raw = max(env.entity_names) + 1  # the hand's value among the env's entity ids

    def frame(self, robot_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """-> rgb uint8 (H, W, 3), env entity ids int16 (H, W) with the hand as `self.hand_raw`, robot pixels."""
        p, env, (h, w) = self.p, self.env, self.size
        env._show_lights()
        pos, quat, curl = hand_pose(robot_obs)
        self.hand.set_pose(pos, quat, curl)
        _, _, rgba, _, seg = p.getCameraImage(w, h, self.view, self.proj, renderer=p.ER_TINY_RENDERER,
                                              flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                                              physicsClientId=env._cid, **self.light)
        seg = np.asarray(seg).reshape(h, w)
        raw = env._entity_ids(seg)
        raw[np.isin(seg, self.skin)] = self.hand_raw
        robot = int(((seg >= 0) & ((seg & ((1 << 24) - 1)) == env.robot)).sum())
        return np.asarray(rgba, np.uint8).reshape(h, w, 4)[..., :3].copy(), raw, robot

    def masks(self, raw: np.ndarray, names: list[str]) -> tuple[np.ndarray, dict[int, str]]:
        """Env entity ids int16 (T, H, W) -> clip ids (1 = hand, 2.. = `names` in order, 0 = the rest), {id: name}."""
        by_name = {v: k for k, v in self.env.entity_names.items()}
        lut = np.zeros(self.hand_raw + 1, np.int16)
        lut[self.hand_raw] = HAND_ID
        for k, name in enumerate(names):
            lut[by_name[name]] = k + 2
        return lut[raw], {HAND_ID: "hand", **{k + 2: name for k, name in enumerate(names)}}


class ClipFailed(RuntimeError):
    """An attempt that the task oracle did not judge successful in time."""


def render_attempt(config: PlaytableConfig, index: int, attempt: int) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """One attempt of clip `index` -> frames uint8 (T, H, W, 3), ids int16 (T, H, W), names, meta.

    Raises ClipFailed when a preparatory task or the task fails, or the task needs more than max_frames.
    """
    from visaflow_envs.calvin.evaluate import protocol_for
    from visaflow_envs.calvin.recording import _start_state, move_tcp, start_offset
    from visaflow_envs.playtable.env import PlaytableEnv, SimulationError
    from visaflow_envs.playtable.expert import ExpertPolicy

    rng = np.random.default_rng([config.seed, index, attempt])
    task = config.tasks[rng.integers(len(config.tasks))]
    look = sample_look(rng)
    state, prefix = _start_state(task, rng)
    episode_seed = int(rng.integers(2**31))
    offset = start_offset(rng, START_NOISE_CM)

    env = PlaytableEnv(scene=look.scene, render=False)  # the "playtable" env plugin; no camera images per step
    try:
        proto = protocol_for(env)
        obs, _ = proto.reset(state, episode_seed)
        obs, _ = move_tcp(env, obs, offset)
        expert = ExpertPolicy(env=env, noise=EXPERT_NOISE, seed=episode_seed)
        for sub in prefix:
            expert.reset()
            start = proto.info()
            for _ in range(MAX_PREP_STEPS):
                obs, *_ = env.step(expert.step(obs, proto.instruction(sub)))
                if proto.success(start, proto.info(), sub):
                    break
            else:
                raise ClipFailed(f"preparatory task {sub} failed")
        renderer = Renderer(env, look, config.size, rng)
        expert.reset()
        start = proto.info()
        instruction = proto.instruction(task)
        shots = [renderer.frame(obs["robot_obs"])]
        steps, done = 0, False
        while not done or steps % config.stride:  # after success, hold until the next kept step shows the result
            hold = np.r_[np.zeros(6), obs["robot_obs"][14]]
            obs, *_ = env.step(hold if done else expert.step(obs, instruction))
            steps += 1
            done = done or proto.success(start, proto.info(), task)
            if steps % config.stride == 0:
                if len(shots) >= config.max_frames:
                    raise ClipFailed(f"{task} not done within {config.max_frames} frames")
                shots.append(renderer.frame(obs["robot_obs"]))
        template, placeholders = label(task, start, proto.info())
        ids, names = renderer.masks(np.stack([s[1] for s in shots]), entity_names(placeholders))
        entry = {"id": str(index + 1), "label": fill_template(template, placeholders), "template": template,
                 "placeholders": placeholders, "task": task}
        meta = {"scene": look.scene, "prefix": list(prefix), "initial_state": state, "steps": steps,
                "hand": {"handed": look.style.handed, "skin": list(look.style.skin)},
                "robot_pixels": sum(s[2] for s in shots), "entry": entry}
        return np.stack([s[0] for s in shots]), ids, names, meta
    except SimulationError as exc:
        raise ClipFailed(str(exc)) from exc
    finally:
        env.close()


def render_clip(config: PlaytableConfig, index: int) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """Clip `index`: the first successful attempt -> frames, ids, names, meta (with "attempt")."""
    failures = []
    for attempt in range(MAX_ATTEMPTS):
        try:
            frames, ids, names, meta = render_attempt(config, index, attempt)
        except ClipFailed as exc:
            failures.append(f"attempt {attempt}: {exc}")
            continue
        return frames, ids, names, {**meta, "attempt": attempt}
    raise RuntimeError(f"playtable clip {index}: no attempt succeeded:\n" + "\n".join(failures))


_config: PlaytableConfig | None = None


def init_worker(config: PlaytableConfig) -> None:
    global _config
    _config = config


def write_clip(args: tuple[int, str]) -> dict:
    """Render clip `index` and write <out>/<id>.webm + <id>.seg.npz (atomically) -> its entry and stats."""
    from visaflow_core.datasets.sthv2 import sidecar_path, write_sidecar
    from visaflow_core.video import write_video

    index, out = args
    start = time.perf_counter()
    frames, ids, names, meta = render_clip(_config, index)
    rendered = time.perf_counter()
    video = Path(out) / f"{meta['entry']['id']}.webm"
    write_video(video, frames, fps=_config.fps)
    write_sidecar(sidecar_path(video), ids, names, {"generator": _config.as_dict(), "index": index,
                                                    "frames": len(frames), **meta})
    return {"entry": meta["entry"], "render_s": rendered - start, "write_s": time.perf_counter() - rendered,
            "frames": len(frames), "attempt": meta["attempt"]}
