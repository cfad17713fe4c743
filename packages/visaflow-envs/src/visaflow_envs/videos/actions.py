"""Scripted hand-object interactions with SthV2 templates: hand keyframes + object motion, pure numpy.

World frame: table top at z = 0, the actor (and the camera) on the -y side, so "left to right" is +x
in the image. Each planner returns a `Plan`: the template, its placeholders, the entity objects and
their per-frame poses, the hand's per-frame pose and finger curl.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from visaflow_core.rotations import axis_angle, frame_matrix, mat_to_quat, quat_mul, quat_to_mat, slerp

from visaflow_envs.videos import scene
from visaflow_envs.videos.hand import PALM_HALF, HandStyle

#: template -> planner name; the order fixes labels.json's class indices
TEMPLATES = {
    "Pushing [something] from left to right": "push_right",
    "Pushing [something] from right to left": "push_left",
    "Moving [something] across a surface without it falling down": "slide",
    "Lifting [something] up completely without letting it drop down": "lift",
    "Putting [something] into [something]": "put_into",
    "Taking [something] out of [something]": "take_out",
    "Opening [something]": "open",
    "Closing [something]": "close",
    "Turning [something] upside down": "turn_upside_down",
    "Spinning [something] that quickly stops spinning": "spin",
}


def fill_template(template: str, placeholders: list[str]) -> str:
    """ "Putting [something] into [something]", ["cup", "bowl"] -> "Putting cup into bowl"."""
    parts = template.split("[something]")
    if len(parts) - 1 != len(placeholders):
        raise ValueError(f"template {template!r} has {len(parts) - 1} placeholders, got {placeholders}")
    out = parts[0]
    for name, rest in zip(placeholders, parts[1:]):
        out += name + rest
    return out


def min_jerk(s: np.ndarray | float) -> np.ndarray:
    """Minimum-jerk time scaling of s in [0, 1] (zero velocity and acceleration at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


class HandTimeline:
    """Per-frame hand state: pos (T, 3), quat (T, 4), curl (T,), thumb (T,). Moves hold their target afterwards."""

    def __init__(self, n: int, pos, quat, curl: float, thumb: float | None = None):
        self.n = n
        self.pos = np.tile(np.asarray(pos, float), (n, 1))
        self.quat = np.tile(np.asarray(quat, float), (n, 1))
        self.curl = np.full(n, float(curl))
        self.thumb = np.full(n, float(curl if thumb is None else thumb))

    def move(self, t0: int, t1: int, pos=None, quat=None, curl=None, thumb=None) -> None:
        """Minimum-jerk move from the state at frame t0 to the given targets at frame t1."""
        t1 = max(t1, t0 + 1)
        for t in range(t0 + 1, self.n):
            s = float(min_jerk((t - t0) / (t1 - t0)))
            if pos is not None:
                self.pos[t] = (1 - s) * self.pos[t0] + s * np.asarray(pos, float)
            if quat is not None:
                self.quat[t] = slerp(self.quat[t0], quat, s)
            if curl is not None:
                self.curl[t] = (1 - s) * self.curl[t0] + s * curl
                if thumb is None:
                    self.thumb[t] = (1 - s) * self.thumb[t0] + s * curl
            if thumb is not None:
                self.thumb[t] = (1 - s) * self.thumb[t0] + s * thumb

    def follow(self, t0: int, t1: int, fn: Callable[[int], tuple]) -> None:
        """Frames t0..t1 take (pos, quat) from fn(t); later frames hold fn(t1)."""
        for t in range(t0, self.n):
            self.pos[t], self.quat[t] = fn(min(t, t1))


@dataclass
class ObjectTrack:
    """An entity object and its per-frame body pose pos (T, 3), quat (T, 4) and joint value (T,)."""

    spec: scene.ObjectSpec
    pos: np.ndarray
    quat: np.ndarray
    joint: np.ndarray

    @classmethod
    def still(cls, spec, n: int, pos, yaw: float = 0.0, joint: float = 0.0) -> ObjectTrack:
        q = axis_angle([0, 0, 1], yaw)
        return cls(spec, np.tile(np.asarray(pos, float), (n, 1)), np.tile(q, (n, 1)), np.full(n, float(joint)))

    def attach(self, hand: HandTimeline, t0: int, t1: int) -> None:
        """Move rigidly with the hand from frame t0 to t1 (the grasp), then stay where released."""
        rh0 = quat_to_mat(hand.quat[t0])
        r_rel = rh0.T @ quat_to_mat(self.quat[t0])
        p_rel = rh0.T @ (self.pos[t0] - hand.pos[t0])
        for t in range(t0, len(self.pos)):
            k = min(t, t1)
            rh = quat_to_mat(hand.quat[k])
            self.pos[t] = hand.pos[k] + rh @ p_rel
            self.quat[t] = mat_to_quat(rh @ r_rel)


@dataclass
class Plan:
    """One clip's script: template, placeholders (entity names in order), entity tracks, hand timeline."""

    template: str
    placeholders: list[str]
    objects: list[ObjectTrack]
    hand: HandTimeline
    info: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return fill_template(self.template, self.placeholders)


def palm_down(yaw: float, pitch: float) -> np.ndarray:
    """Palm facing the table, fingers pointing away from the actor (rotated by yaw) and down by pitch."""
    fwd = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    x = np.cos(pitch) * fwd - np.sin(pitch) * up
    z = np.sin(pitch) * fwd + np.cos(pitch) * up
    return mat_to_quat(frame_matrix(x, z))


def palm_facing(direction: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """Palm (the inside of the hand) facing `direction`, fingers pointing along `fingers`."""
    return mat_to_quat(frame_matrix(fingers, -np.asarray(direction, float)))


def _frames(n: int, fractions: list[float], rng: np.random.Generator) -> list[int]:
    """Phase boundaries: strictly increasing frame indices near fractions of the clip (jittered)."""
    out, last = [], 0
    for f in fractions:
        t = round(f * (n - 1) + rng.uniform(-0.6, 0.6))
        t = min(max(t, last + 1), n - 1 - (len(fractions) - len(out) - 1))
        out.append(t)
        last = t
    return out


def _start(contact: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Where the hand enters from: towards the actor (-y) and up from its first contact."""
    return contact + np.array([rng.uniform(-0.08, 0.08), -rng.uniform(0.06, 0.12), rng.uniform(0.04, 0.08)])


def _pick(rng: np.random.Generator, tag: str, exclude: tuple = ()) -> str:
    names = [n for n, tags in scene.MOVABLES.items() if tag in tags and n not in exclude]
    return names[rng.integers(len(names))]


def _extent(spec: scene.ObjectSpec, yaw: float, axis: int) -> float:
    """Half extent of a footprint rotated by yaw along world x (axis 0) or y (axis 1)."""
    hx, hy = spec.half
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    return c * hx + s * hy if axis == 0 else s * hx + c * hy


def plan_push(rng, n, style: HandStyle, direction: int) -> Plan:
    name = _pick(rng, "push")
    spec = scene.movable(name, rng)
    yaw = rng.uniform(-0.35, 0.35)
    obj = ObjectTrack.still(spec, n, [-direction * rng.uniform(0.04, 0.09), rng.uniform(-0.03, 0.06), 0], yaw)
    d = np.array([direction, 0.0, 0.0])
    s = style.scale
    contact = obj.pos[0] - d * (_extent(spec, yaw, 0) + PALM_HALF[2] * s + 0.002)
    contact[2] = max(0.046 * s, min(0.5 * spec.height, 0.07))
    quat = palm_facing(d, np.array([rng.uniform(-0.15, 0.15), 1.0, -0.1]))
    hand = HandTimeline(n, _start(contact - d * 0.06, rng), quat, 0.3)
    tc, te = _frames(n, [0.3, 0.78], rng)
    hand.move(0, tc, pos=contact, curl=rng.uniform(0.1, 0.35))
    end = contact + d * rng.uniform(0.12, 0.2) + np.array([0, rng.uniform(-0.03, 0.03), 0])
    hand.move(tc, te, pos=end)
    obj.attach(hand, tc, te)
    hand.move(te, n - 1, pos=end + np.array([-direction * 0.03, -0.05, 0.06]), curl=0.2)
    template = "Pushing [something] from left to right" if direction > 0 else "Pushing [something] from right to left"
    return Plan(template, [name], [obj], hand)


def _grasp_pose(spec, pos, yaw, style, pitch=0.35):
    """Palm-down grasp above an object resting at pos -> (palm position, quat, closed curl)."""
    s = style.scale
    quat = palm_down(yaw, pitch)
    fwd = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    palm = np.asarray(pos, float) + np.array([0, 0, spec.height + PALM_HALF[2] * s + 0.01]) - fwd * 0.02 * s
    closed = float(np.clip(0.85 - 4.0 * max(spec.half), 0.3, 0.75))
    return palm, quat, closed


def plan_lift(rng, n, style) -> Plan:
    name = _pick(rng, "lift")
    spec = scene.movable(name, rng)
    obj = ObjectTrack.still(spec, n, [rng.uniform(-0.06, 0.06), rng.uniform(-0.02, 0.08), 0], rng.uniform(-0.5, 0.5))
    yaw = rng.uniform(-0.4, 0.4)
    grasp, quat, closed = _grasp_pose(spec, obj.pos[0], yaw, style)
    hand = HandTimeline(n, _start(grasp, rng), quat, 0.15)
    t1, t2, t3, t4 = _frames(n, [0.22, 0.34, 0.42, 0.8], rng)
    hand.move(0, t1, pos=grasp + [0, 0, 0.05], curl=0.05)
    hand.move(t1, t2, pos=grasp)
    hand.move(t2, t3, curl=closed)
    top = grasp + np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.06, 0.0), rng.uniform(0.08, 0.15)])
    hand.move(t3, t4, pos=top)
    hand.move(t4, n - 1, pos=top + rng.normal(0, 0.01, 3))
    obj.attach(hand, t3, n - 1)
    return Plan("Lifting [something] up completely without letting it drop down", [name], [obj], hand)


def _container_pair(rng):
    """A small object and a container it fits into, side by side: names, specs and resting positions."""
    name = _pick(rng, "put")
    spec = scene.movable(name, rng)
    choices = [c for c in scene.CONTAINERS if c != name]
    cname = choices[rng.integers(len(choices))]
    cont = scene.container(cname, rng, inner_half=max(spec.half) + 0.008)
    side = 1 if rng.random() < 0.5 else -1
    gap = max(spec.half) + max(cont.half) + rng.uniform(0.06, 0.1)
    x_obj = -side * gap / 2 + rng.uniform(-0.02, 0.02)
    obj_pos = np.array([x_obj, rng.uniform(-0.02, 0.05), 0.0])
    cont_pos = np.array([x_obj + side * gap, rng.uniform(0.0, 0.08), 0.0])
    return name, spec, cname, cont, obj_pos, cont_pos


def plan_put_into(rng, n, style) -> Plan:
    name, spec, cname, cont, obj_pos, cont_pos = _container_pair(rng)
    obj = ObjectTrack.still(spec, n, obj_pos, rng.uniform(-0.5, 0.5))
    box = ObjectTrack.still(cont, n, cont_pos, rng.uniform(-0.3, 0.3))
    yaw = rng.uniform(-0.3, 0.3)
    grasp, quat, closed = _grasp_pose(spec, obj_pos, yaw, style)
    hand = HandTimeline(n, _start(grasp, rng), quat, 0.15)
    t = _frames(n, [0.16, 0.26, 0.32, 0.44, 0.62, 0.74, 0.82], rng)
    lift = grasp[2] + cont.height + 0.03
    over = cont_pos + (grasp - obj_pos)
    hand.move(0, t[0], pos=grasp + [0, 0, 0.05], curl=0.05)
    hand.move(t[0], t[1], pos=grasp)
    hand.move(t[1], t[2], curl=closed)
    hand.move(t[2], t[3], pos=[grasp[0], grasp[1], lift])
    hand.move(t[3], t[4], pos=[over[0], over[1], lift])
    hand.move(t[4], t[5], pos=over + [0, 0, cont.info["floor"] + 0.002])
    obj.attach(hand, t[2], t[5])
    hand.move(t[5], t[6], curl=0.05)
    hand.move(t[6], n - 1, pos=over + np.array([0, -0.05, cont.height + 0.08]))
    return Plan("Putting [something] into [something]", [name, cname], [obj, box], hand)


def plan_take_out(rng, n, style) -> Plan:
    name, spec, cname, cont, obj_pos, cont_pos = _container_pair(rng)
    inside = cont_pos + np.array([0, 0, cont.info["floor"] + 0.002])
    obj = ObjectTrack.still(spec, n, inside, rng.uniform(-0.5, 0.5))
    box = ObjectTrack.still(cont, n, cont_pos, rng.uniform(-0.3, 0.3))
    yaw = rng.uniform(-0.3, 0.3)
    grasp, quat, closed = _grasp_pose(spec, inside, yaw, style)
    hand = HandTimeline(n, _start(grasp + [0, 0, cont.height], rng), quat, 0.15)
    t = _frames(n, [0.18, 0.3, 0.37, 0.52, 0.7, 0.8, 0.87], rng)
    lift = grasp[2] + cont.height + 0.03
    down = obj_pos + (grasp - inside)
    hand.move(0, t[0], pos=grasp + [0, 0, cont.height + 0.03], curl=0.05)
    hand.move(t[0], t[1], pos=grasp)
    hand.move(t[1], t[2], curl=closed)
    hand.move(t[2], t[3], pos=[grasp[0], grasp[1], lift])
    hand.move(t[3], t[4], pos=[down[0], down[1], lift])
    hand.move(t[4], t[5], pos=down)
    obj.attach(hand, t[2], t[5])
    hand.move(t[5], t[6], curl=0.05)
    hand.move(t[6], n - 1, pos=down + np.array([0, -0.05, 0.08]))
    return Plan("Taking [something] out of [something]", [name, cname], [obj, box], hand)


def plan_open_close(rng, n, style, opening: bool) -> Plan:
    name = scene.OPENABLES[rng.integers(len(scene.OPENABLES))]
    spec = scene.openable(name, rng)
    travel = spec.info["travel"]
    if not opening and spec.joint == "revolute":
        travel = min(travel, 1.6)  # a lid to close stands about upright, within reach from the front
    q0, q1 = (0.0, travel) if opening else (travel, 0.0)
    base = np.array([rng.uniform(-0.05, 0.05), rng.uniform(0.04, 0.12), 0.0])
    obj = ObjectTrack.still(spec, n, base, 0.0, joint=q0)
    s = style.scale
    tc, te = _frames(n, [0.32, 0.78], rng)
    joint_pos = base + np.asarray(spec.joint_pos)
    handle = np.asarray(spec.info["handle"], float)
    if spec.joint == "prismatic":
        # hook the handle to pull it open; push the front with a fist to close it
        pitch, curl = (0.7, 0.75) if opening else (0.3, 0.95)
        offset = np.array([0, -0.055 * s, 0.035 * s]) if opening else np.array([0, -0.085 * s, 0.015])
        quat = palm_down(rng.uniform(-0.15, 0.15), pitch)
        contact = joint_pos + handle + np.array([0, -q0, 0]) + offset
        hand = HandTimeline(n, _start(contact, rng), quat, 0.2)
        hand.move(0, tc, pos=contact, curl=curl)
        hand.move(tc, te, pos=contact + np.array([0, q0 - q1, 0]))
        for t in range(tc, n):
            obj.joint[t] = q0 + (contact[1] - hand.pos[min(t, te), 1])
    else:
        # fingertips at the lid's front edge; the hand follows the edge and tilts a little with the lid,
        # so the forearm keeps rising towards the actor below the camera's line of sight
        quat0 = palm_down(rng.uniform(-0.15, 0.15), 0.15)
        offset = np.array([0, -0.07 * s, 0.012])
        share = 0.15

        def edge(theta):
            return joint_pos + quat_to_mat(axis_angle([-1, 0, 0], theta)) @ handle

        def at(theta):
            tilt = axis_angle([-1, 0, 0], theta * share)
            return edge(theta) + quat_to_mat(tilt) @ offset, quat_mul(tilt, quat0)

        # opening, the fingers lift the edge until the lid stands about upright and it falls open alone
        reach = min(q1, 1.35) if opening else q0
        contact, quat = at(q0)
        hand = HandTimeline(n, _start(contact, rng), quat, 0.2)
        hand.move(0, tc, pos=contact, curl=0.45)
        angles = q0 + (reach - q0 if opening else q1 - q0) * min_jerk((np.arange(n) - tc) / max(te - tc, 1))
        hand.follow(tc, te, lambda t: at(angles[t]))
        if opening and q1 > reach:
            fall = min(n - 1, te + max(2, (n - te) // 2))
            angles[te:] = reach + (q1 - reach) * min_jerk((np.arange(n - te)) / max(fall - te, 1))
        obj.joint[tc:] = angles[tc:]
    hand.move(te, n - 1, pos=hand.pos[te] + np.array([0, -0.08, 0.05]), curl=0.2)
    return Plan("Opening [something]" if opening else "Closing [something]", [name], [obj], hand)


def plan_slide(rng, n, style) -> Plan:
    name = _pick(rng, "slide")
    spec = scene.movable(name, rng)
    obj = ObjectTrack.still(spec, n, [rng.uniform(-0.06, 0.06), rng.uniform(-0.02, 0.06), 0], rng.uniform(-0.4, 0.4))
    yaw = rng.uniform(-0.4, 0.4)
    fwd = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    quat = palm_down(yaw, 0.05)
    contact = obj.pos[0] + np.array([0, 0, spec.height + PALM_HALF[2] * style.scale + 0.002]) - fwd * 0.03
    hand = HandTimeline(n, _start(contact, rng), quat, 0.2)
    tc, tm, te = _frames(n, [0.3, 0.55, 0.8], rng)
    heading = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(heading), np.sin(heading) * 0.6, 0.0])
    dist = rng.uniform(0.1, 0.18)
    side = np.array([-direction[1], direction[0], 0.0]) * rng.uniform(-0.03, 0.03)
    turn = rng.uniform(-0.35, 0.35)
    hand.move(0, tc, pos=contact, curl=0.08)
    hand.move(tc, tm, pos=contact + direction * dist / 2 + side, quat=quat_mul(axis_angle([0, 0, 1], turn / 2), quat))
    hand.move(tm, te, pos=contact + direction * dist, quat=quat_mul(axis_angle([0, 0, 1], turn), quat))
    obj.attach(hand, tc, te)
    hand.move(te, n - 1, pos=hand.pos[te] + np.array([0, -0.06, 0.07]), curl=0.25)
    return Plan("Moving [something] across a surface without it falling down", [name], [obj], hand)


def plan_turn_upside_down(rng, n, style) -> Plan:
    name = _pick(rng, "turn")
    spec = scene.movable(name, rng)
    obj = ObjectTrack.still(spec, n, [rng.uniform(-0.05, 0.05), rng.uniform(-0.02, 0.06), 0], rng.uniform(-0.3, 0.3))
    side = 1 if rng.random() < 0.5 else -1
    d = np.array([side, 0.0, 0.0])
    s = style.scale
    quat = palm_facing(d, np.array([0.0, 1.0, -0.15]))
    contact = obj.pos[0] - d * (_extent(spec, 0.3, 0) + PALM_HALF[2] * s + 0.002)
    contact[2] = max(0.046 * s, 0.5 * spec.height)
    hand = HandTimeline(n, _start(contact - d * 0.05, rng), quat, 0.2)
    tc, tg, tl, tr, td, to = _frames(n, [0.25, 0.32, 0.45, 0.66, 0.8, 0.87], rng)
    hand.move(0, tc, pos=contact, curl=0.1)
    hand.move(tc, tg, curl=0.55)
    lifted = contact + np.array([0, 0, 0.07 + spec.height])
    hand.move(tg, tl, pos=lifted)
    centre = obj.pos[0] + np.array([0, 0, 0.07 + spec.height + spec.height / 2])
    angles = -side * np.pi * min_jerk((np.arange(n) - tl) / max(tr - tl, 1))

    def roll(t):
        r = axis_angle([0, 1, 0], angles[t])
        return centre + quat_to_mat(r) @ (lifted - centre), quat_mul(r, quat)

    hand.follow(tl, tr, roll)
    drop = 0.07 + spec.height  # the flipped object's top face comes back to the table
    hand.move(tr, td, pos=hand.pos[tr] - [0, 0, drop])
    obj.attach(hand, tg, td)
    hand.move(td, to, curl=0.1)
    hand.move(to, n - 1, pos=hand.pos[td] + np.array([-side * 0.05, -0.05, 0.06]))
    return Plan("Turning [something] upside down", [name], [obj], hand)


def plan_spin(rng, n, style) -> Plan:
    name = _pick(rng, "spin")
    spec = scene.movable(name, rng)
    centre = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.02, 0.06), 0])
    obj = ObjectTrack.still(spec, n, centre, rng.uniform(-0.5, 0.5))
    yaw = rng.uniform(-0.3, 0.3)
    fwd = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    quat = palm_down(yaw, 0.4)
    contact = centre + np.array([0, 0, spec.height + 0.025 * style.scale]) - fwd * 0.05 * style.scale
    hand = HandTimeline(n, _start(contact, rng), quat, 0.2)
    tc, te = _frames(n, [0.35, 0.55], rng)
    hand.move(0, tc, pos=contact, curl=0.45)
    twist = (1 if rng.random() < 0.5 else -1) * rng.uniform(0.8, 1.4)
    rates = np.linspace(0, 1, te - tc + 1)

    def turn(t):
        r = axis_angle([0, 0, 1], twist * rates[t - tc])
        return centre + quat_to_mat(r) @ (contact - centre), quat_mul(r, quat)

    hand.follow(tc, te, turn)
    obj.attach(hand, tc, te)
    # released with the twist's angular velocity, the object spins on and stops within a few frames
    omega, decay = twist / max(te - tc, 1), rng.uniform(0.2, 0.35)
    for t in range(te + 1, n):
        extra = omega * (1 - np.exp(-decay * (t - te))) / decay
        obj.quat[t] = quat_mul(axis_angle([0, 0, 1], extra), obj.quat[te])
    hand.move(te, n - 1, pos=hand.pos[te] + np.array([0, -0.07, 0.07]), curl=0.2)
    return Plan("Spinning [something] that quickly stops spinning", [name], [obj], hand)


PLANNERS: dict[str, Callable[..., Plan]] = {
    "push_right": lambda rng, n, style: plan_push(rng, n, style, 1),
    "push_left": lambda rng, n, style: plan_push(rng, n, style, -1),
    "slide": plan_slide,
    "lift": plan_lift,
    "put_into": plan_put_into,
    "take_out": plan_take_out,
    "open": lambda rng, n, style: plan_open_close(rng, n, style, True),
    "close": lambda rng, n, style: plan_open_close(rng, n, style, False),
    "turn_upside_down": plan_turn_upside_down,
    "spin": plan_spin,
}
