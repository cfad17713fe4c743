"""Objects, procedural textures, backgrounds, lights and cameras for the hand-video generator.

Every object's body origin is the centre of its bottom face, so an object resting on the table
(top at z = 0) has z = 0. Objects are visual only (no collision shapes): motion is scripted.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from visaflow_core.rotations import axis_angle, quat_mul

TEXTURE_SIZE = 128

#: movable objects: name -> tags (push, slide, lift, put, turn, spin)
MOVABLES = {
    "cup": {"push", "lift", "put", "turn"},
    "can": {"push", "lift", "put", "turn"},
    "bottle": {"push", "lift"},
    "box": {"push", "slide", "lift", "turn", "spin"},
    "book": {"push", "slide", "spin"},
    "phone": {"push", "slide", "lift", "spin"},
    "remote control": {"push", "slide", "lift", "put", "spin"},
    "ball": {"push", "lift", "put"},
    "apple": {"push", "lift", "put"},
    "orange": {"push", "lift", "put"},
    "block": {"push", "slide", "lift", "put", "turn"},
    "sponge": {"push", "slide", "lift", "put", "turn", "spin"},
    "marker": {"push", "lift", "put", "spin"},
}
CONTAINERS = ("bowl", "box", "basket")
OPENABLES = ("drawer", "box", "laptop")


@dataclass
class Part:
    """One primitive of an object: shape "box" (half extents), "cylinder"/"capsule" (radius, length) or "sphere"."""

    shape: str
    dims: tuple
    pos: tuple = (0.0, 0.0, 0.0)
    orn: tuple = (0.0, 0.0, 0.0, 1.0)
    rgba: tuple = (1.0, 1.0, 1.0, 1.0)


@dataclass
class ObjectSpec:
    """An object to build: its parts, footprint half extents (hx, hy), height, and an optional articulated link.

    For articulated objects `link_parts` hang from a joint at `joint_pos` (in the body frame):
    "prismatic" along `joint_axis` (drawer) or "revolute" about it (lid, laptop screen).
    `entity_links` are the links (-1 base, 0 the jointed link) that the masks call by `name`.
    """

    name: str
    parts: list[Part]
    half: tuple[float, float]
    height: float
    kind: str = "movable"
    textured: bool = False
    link_parts: list[Part] = field(default_factory=list)
    joint: str | None = None
    joint_pos: tuple = (0.0, 0.0, 0.0)
    joint_axis: tuple = (0.0, 0.0, 1.0)
    entity_links: tuple = (-1,)
    info: dict = field(default_factory=dict)


def _rgba(rgb, a=1.0) -> tuple:
    return (*(float(np.clip(v, 0, 1)) for v in rgb), a)


def _bright(rng) -> tuple:
    hue = rng.integers(6)
    base = np.array([[0.85, 0.15, 0.12], [0.15, 0.55, 0.2], [0.15, 0.3, 0.8], [0.9, 0.75, 0.1],
                     [0.6, 0.2, 0.65], [0.95, 0.45, 0.1]])[hue]
    return _rgba(base + rng.normal(0, 0.06, 3))


def _any_colour(rng) -> tuple:
    return _rgba(rng.uniform(0.05, 0.95, 3))


def movable(name: str, rng: np.random.Generator) -> ObjectSpec:
    """Sample the geometry and colours of a movable object called `name`."""
    u = rng.uniform
    if name in ("cup", "can"):
        r, h = (u(0.028, 0.04), u(0.07, 0.1)) if name == "cup" else (u(0.031, 0.035), u(0.1, 0.12))
        colour = _any_colour(rng)
        parts = [Part("cylinder", (r, h), (0, 0, h / 2), rgba=colour)]
        if name == "can":
            parts.append(Part("cylinder", (r * 0.92, 0.006), (0, 0, h + 0.002), rgba=(0.75, 0.75, 0.78, 1)))
        else:
            parts.append(Part("box", (0.005, 0.012, h * 0.3), (r + 0.008, 0, h * 0.55), rgba=colour))
        return ObjectSpec(name, parts, (r, r), h)
    if name == "bottle":
        r, h = u(0.028, 0.036), u(0.13, 0.17)
        colour = _rgba(np.array([[0.1, 0.45, 0.15], [0.45, 0.25, 0.1], [0.3, 0.5, 0.85]])[rng.integers(3)])
        parts = [Part("cylinder", (r, h * 0.7), (0, 0, h * 0.35), rgba=colour),
                 Part("cylinder", (r * 0.4, h * 0.3), (0, 0, h * 0.85), rgba=colour),
                 Part("cylinder", (r * 0.45, 0.015), (0, 0, h), rgba=_any_colour(rng))]
        return ObjectSpec(name, parts, (r, r), h)
    if name in ("ball", "apple", "orange"):
        r = u(0.03, 0.045) if name == "ball" else u(0.034, 0.042)
        colour = {"ball": _bright(rng), "orange": _rgba([0.95, 0.5, 0.08] + rng.normal(0, 0.04, 3)),
                  "apple": _rgba([0.75, 0.08, 0.08] if rng.random() < 0.6 else [0.5, 0.75, 0.2])}[name]
        parts = [Part("sphere", (r,), (0, 0, r), rgba=colour)]
        if name == "apple":
            parts.append(Part("cylinder", (0.003, 0.018), (0, 0, 2 * r + 0.004), rgba=(0.35, 0.2, 0.08, 1)))
        return ObjectSpec(name, parts, (r, r), 2 * r)
    if name == "marker":
        r, length = u(0.008, 0.011), u(0.11, 0.14)
        lying = axis_angle([1, 0, 0], np.pi / 2)
        parts = [Part("cylinder", (r, length * 0.78), (0, -length * 0.11, r), tuple(lying), _bright(rng)),
                 Part("cylinder", (r * 1.1, length * 0.22), (0, length * 0.39, r), tuple(lying), (0.1, 0.1, 0.1, 1))]
        return ObjectSpec(name, parts, (r, length / 2), 2 * r)
    sizes = {
        "box": ((0.03, 0.055), (0.03, 0.055), (0.025, 0.05)),
        "book": ((0.055, 0.085), (0.075, 0.11), (0.008, 0.018)),
        "phone": ((0.032, 0.038), (0.068, 0.078), (0.004, 0.006)),
        "remote control": ((0.02, 0.025), (0.075, 0.095), (0.01, 0.013)),
        "block": ((0.022, 0.035),) * 3,
        "sponge": ((0.04, 0.05), (0.028, 0.035), (0.015, 0.022)),
    }[name]
    if name == "block":
        side = u(*sizes[0])
        hx = hy = hz = side
    else:
        hx, hy, hz = (u(*s) for s in sizes)
    colour = {
        "box": _rgba([0.7, 0.52, 0.3] + rng.normal(0, 0.05, 3)) if rng.random() < 0.6 else _any_colour(rng),
        "book": _any_colour(rng), "phone": _rgba([0.08, 0.08, 0.1] + rng.uniform(0, 0.3) * np.ones(3)),
        "remote control": _rgba([0.1, 0.1, 0.1] + rng.uniform(0, 0.5) * np.ones(3)),
        "block": _bright(rng), "sponge": _rgba([0.95, 0.85, 0.2] + rng.normal(0, 0.05, 3)),
    }[name]
    parts = [Part("box", (hx, hy, hz), (0, 0, hz), rgba=colour)]
    if name == "phone":
        parts.append(Part("box", (hx * 0.88, hy * 0.9, 0.0008), (0, 0, 2 * hz + 0.0008), rgba=(0.1, 0.15, 0.3, 1)))
    elif name == "remote control":
        for k in range(3):
            parts.append(Part("box", (hx * 0.35, 0.006, 0.002), (0, hy * (0.5 - 0.3 * k), 2 * hz + 0.002),
                              rgba=_bright(rng)))
    elif name == "sponge":
        parts.append(Part("box", (hx, hy, hz * 0.3), (0, 0, 2 * hz + hz * 0.3), rgba=(0.15, 0.55, 0.2, 1)))
        hz *= 1.3
    elif name == "book":
        parts.append(Part("box", (hx * 0.98, hy * 0.97, hz * 0.8), (0.004, 0, hz), rgba=(0.95, 0.93, 0.85, 1)))
    return ObjectSpec(name, parts, (hx, hy), 2 * hz, textured=name in ("box", "book") and rng.random() < 0.5)


def container(name: str, rng: np.random.Generator, inner_half: float) -> ObjectSpec:
    """An open container whose interior half-width is at least `inner_half` m (floor + walls)."""
    u = rng.uniform
    wall_t = 0.005
    if name == "bowl":
        r, h = max(inner_half + 0.015, u(0.06, 0.08)), u(0.045, 0.06)
        colour = _any_colour(rng)
        parts = [Part("cylinder", (r * 0.7, 0.006), (0, 0, 0.003), rgba=colour)]
        n = 12
        for k in range(n):
            a = 2 * np.pi * k / n
            tilt = axis_angle([-np.sin(a), np.cos(a), 0], 0.35)
            orn = quat_mul(tilt, axis_angle([0, 0, 1], a))
            rr = r * 0.85
            parts.append(Part("box", (wall_t, rr * np.tan(np.pi / n) * 1.15, h / 2),
                              (rr * np.cos(a), rr * np.sin(a), h / 2), tuple(orn), colour))
        return ObjectSpec(name, parts, (r, r), h, kind="container", info={"floor": 0.006})
    hx = max(inner_half + 0.015, u(0.07, 0.1))
    hy = max(inner_half + 0.015, u(0.06, 0.09))
    h = u(0.05, 0.075) if name == "box" else u(0.06, 0.09)
    colour = _rgba([0.72, 0.55, 0.33] + rng.normal(0, 0.04, 3)) if name == "box" else \
        _rgba([0.6, 0.42, 0.2] + rng.normal(0, 0.08, 3))
    parts = _open_box(hx, hy, h, wall_t, colour)
    return ObjectSpec(name, parts, (hx, hy), h, kind="container", textured=name == "basket",
                      info={"floor": wall_t})


def _open_box(hx, hy, h, t, colour) -> list[Part]:
    return [Part("box", (hx, hy, t / 2), (0, 0, t / 2), rgba=colour),
            Part("box", (t / 2, hy, h / 2), (hx - t / 2, 0, h / 2), rgba=colour),
            Part("box", (t / 2, hy, h / 2), (-hx + t / 2, 0, h / 2), rgba=colour),
            Part("box", (hx, t / 2, h / 2), (0, hy - t / 2, h / 2), rgba=colour),
            Part("box", (hx, t / 2, h / 2), (0, -hy + t / 2, h / 2), rgba=colour)]


def openable(name: str, rng: np.random.Generator) -> ObjectSpec:
    """A drawer in a cabinet (prismatic, opens towards -y), a lidded box or a laptop (revolute at the back edge).

    info: "travel" joint range (m or rad), "handle" handle/front-edge point in the link frame.
    """
    u = rng.uniform
    if name == "drawer":
        hx, hy, h = u(0.12, 0.17), u(0.1, 0.14), u(0.11, 0.16)
        body_c = _any_colour(rng) if rng.random() < 0.5 else _rgba([0.55, 0.38, 0.22] + rng.normal(0, 0.05, 3))
        t = 0.008
        parts = [Part("box", (hx, hy, t / 2), (0, 0, h - t / 2), rgba=body_c),
                 Part("box", (hx, hy, t / 2), (0, 0, t / 2), rgba=body_c),
                 Part("box", (t / 2, hy, h / 2), (hx - t / 2, 0, h / 2), rgba=body_c),
                 Part("box", (t / 2, hy, h / 2), (-hx + t / 2, 0, h / 2), rgba=body_c),
                 Part("box", (hx, t / 2, h / 2), (0, hy - t / 2, h / 2), rgba=body_c)]
        dx, dy, dh = hx - t - 0.003, hy - t, (h - 2 * t) / 2 - 0.004
        front_c = _any_colour(rng)
        link = _open_box(dx, dy, dh * 1.6, 0.006, front_c)
        link.append(Part("box", (hx - 0.002, 0.006, h / 2 - 0.004), (0, -dy - 0.006, dh * 0.8), rgba=front_c))
        link.append(Part("box", (0.04, 0.006, 0.006), (0, -dy - 0.022, dh * 1.0), rgba=(0.75, 0.75, 0.78, 1)))
        link.append(Part("box", (0.004, 0.008, 0.006), (0.036, -dy - 0.016, dh * 1.0), rgba=(0.75, 0.75, 0.78, 1)))
        link.append(Part("box", (0.004, 0.008, 0.006), (-0.036, -dy - 0.016, dh * 1.0), rgba=(0.75, 0.75, 0.78, 1)))
        return ObjectSpec(name, parts, (hx, hy), h, kind="openable", link_parts=link, joint="prismatic",
                          joint_pos=(0, 0, t + 0.002), joint_axis=(0, -1, 0), entity_links=(0,),
                          info={"travel": u(0.08, min(0.14, 1.6 * hy)), "handle": (0, -dy - 0.022, dh)})
    if name == "box":
        hx, hy, h = u(0.06, 0.09), u(0.05, 0.08), u(0.05, 0.08)
        colour = _rgba([0.72, 0.55, 0.33] + rng.normal(0, 0.04, 3)) if rng.random() < 0.5 else _any_colour(rng)
        parts = _open_box(hx, hy, h, 0.005, colour)
        lid = [Part("box", (hx + 0.003, hy + 0.003, 0.004), (0, -hy - 0.003, 0.004), rgba=colour)]
        return ObjectSpec(name, parts, (hx, hy), h, kind="openable", link_parts=lid, joint="revolute",
                          joint_pos=(0, hy + 0.003, h), joint_axis=(-1, 0, 0), entity_links=(-1, 0),
                          textured=rng.random() < 0.5,
                          info={"travel": u(1.7, 2.3), "handle": (0, -2 * hy - 0.006, 0.008)})
    hx, hy = u(0.13, 0.17), u(0.09, 0.11)
    colour = _rgba(np.full(3, u(0.1, 0.8)))
    parts = [Part("box", (hx, hy, 0.009), (0, 0, 0.009), rgba=colour),
             Part("box", (hx * 0.85, hy * 0.5, 0.0005), (0, 0.1 * hy, 0.0185), rgba=(0.15, 0.15, 0.15, 1))]
    screen = [Part("box", (hx, hy, 0.005), (0, -hy, 0.005), rgba=colour),
              Part("box", (hx * 0.9, hy * 0.85, 0.0005), (0, -hy, -0.0004), rgba=(0.1, 0.15, 0.3, 1))]
    return ObjectSpec(name, parts, (hx, hy), 0.028, kind="openable", link_parts=screen, joint="revolute",
                      joint_pos=(0, hy, 0.018), joint_axis=(-1, 0, 0), entity_links=(-1, 0),
                      info={"travel": u(1.6, 1.95), "handle": (0, -2 * hy, 0.01)})


class TexturePool:
    """Procedural textures (wood, checker, stripes, noise, marble, dots) generated from one seed and loaded once."""

    KINDS = ("wood", "checker", "stripes", "noise", "marble", "dots", "plain")

    def __init__(self, seed: int, folder: Path, per_kind: int = 3):
        rng = np.random.default_rng([seed, 7919])
        self.files = []
        for kind in self.KINDS:
            for k in range(per_kind):
                path = Path(folder) / f"{kind}_{k}.tga"
                write_tga(path, make_texture(kind, rng))
                self.files.append(path)

    def load(self, client: int) -> list[int]:
        """Load every texture into a pybullet client -> texture ids."""
        import pybullet as p

        return [p.loadTexture(str(f), physicsClientId=client) for f in self.files]


def make_texture(kind: str, rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A uint8 (size, size, 3) RGB texture; colours come from rgba tints at use, so textures stay light."""
    y, x = np.mgrid[0:size, 0:size] / size
    noise = _smooth_noise(rng, size)
    if kind == "wood":
        v = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(6, 14) * (y + 0.15 * noise) + 2 * noise))
        img = 0.65 + 0.35 * v
    elif kind == "checker":
        n = rng.integers(4, 12)
        img = 0.55 + 0.45 * ((np.floor(x * n) + np.floor(y * n)) % 2)
    elif kind == "stripes":
        n, angle = rng.integers(3, 12), rng.uniform(0, np.pi)
        img = 0.6 + 0.4 * (np.sin(2 * np.pi * n * (x * np.cos(angle) + y * np.sin(angle))) > 0)
    elif kind == "noise":
        img = 0.6 + 0.4 * noise + 0.08 * rng.random((size, size))
    elif kind == "marble":
        img = 0.7 + 0.3 * np.abs(np.sin(2 * np.pi * (x * rng.uniform(2, 5) + 3 * noise)))
    elif kind == "dots":
        n = rng.integers(4, 10)
        img = 0.5 + 0.5 * (np.hypot((x * n) % 1 - 0.5, (y * n) % 1 - 0.5) > rng.uniform(0.15, 0.35))
    else:
        img = 0.92 + 0.08 * noise
    tint = 1 - rng.uniform(0, 0.25, 3)
    rgb = np.clip(img[..., None] * tint, 0, 1)
    return (rgb * 255).astype(np.uint8)


def _smooth_noise(rng: np.random.Generator, size: int) -> np.ndarray:
    """Value noise in [0, 1] (bilinear upsampling of a coarse random grid, two octaves)."""
    out = np.zeros((size, size))
    for cells, weight in ((4, 0.6), (16, 0.4)):
        grid = rng.random((cells + 1, cells + 1))
        t = np.linspace(0, cells, size, endpoint=False)
        i, f = t.astype(int), t - t.astype(int)
        rows = grid[i] * (1 - f)[:, None] + grid[i + 1] * f[:, None]
        out += weight * (rows[:, i] * (1 - f) + rows[:, i + 1] * f)
    return out


def write_tga(path: Path, rgb: np.ndarray) -> None:
    """Write uint8 (H, W, 3) RGB as an uncompressed top-left-origin TGA (pybullet's loader reads TGA)."""
    h, w, _ = rgb.shape
    header = struct.pack("<BBBHHBHHHHBB", 0, 0, 2, 0, 0, 0, 0, 0, w, h, 24, 0x20)
    Path(path).write_bytes(header + np.ascontiguousarray(rgb[..., ::-1]).tobytes())


@dataclass
class Lighting:
    """TinyRenderer light: direction (3,), colour (3,), ambient/diffuse/specular coefficients, shadow."""

    direction: tuple
    colour: tuple
    ambient: float
    diffuse: float
    specular: float
    shadow: bool

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Lighting:
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 1.4)
        warm = rng.uniform(-0.15, 0.15)
        return cls(
            direction=(float(np.cos(az) * np.cos(el)), float(np.sin(az) * np.cos(el)), float(np.sin(el))),
            colour=tuple(float(v) for v in np.clip([1 + warm, 1.0, 1 - warm], 0, 1)),
            ambient=float(rng.uniform(0.35, 0.7)),
            diffuse=float(rng.uniform(0.3, 0.65)),
            specular=float(rng.uniform(0.0, 0.3)),
            shadow=bool(rng.random() < 0.5),
        )

    def kwargs(self) -> dict:
        return {"lightDirection": list(self.direction), "lightColor": list(self.colour),
                "lightAmbientCoeff": self.ambient, "lightDiffuseCoeff": self.diffuse,
                "lightSpecularCoeff": self.specular, "shadow": int(self.shadow)}


@dataclass
class Camera:
    """A hand-held camera looking at `target` from the actor's side (-y): distance m, azimuth/elevation/roll rad,
    fov deg, shake px per frame."""

    target: np.ndarray
    distance: float
    azimuth: float
    elevation: float
    roll: float
    fov: float
    shake: float

    @classmethod
    def sample(cls, rng: np.random.Generator, target: np.ndarray, radius: float) -> Camera:
        fov = float(rng.uniform(40, 60))
        # far enough that a sphere of `radius` around the target fits inside the view with a margin
        distance = radius / np.sin(np.radians(fov) / 2 * 0.8) * rng.uniform(1.15, 1.4)
        return cls(target=np.asarray(target, float), distance=float(distance),
                   azimuth=float(rng.uniform(-0.5, 0.5)), elevation=float(rng.uniform(0.6, 1.1)),
                   roll=float(rng.normal(0, 0.04)), fov=fov, shake=float(rng.uniform(0.0, 0.8)))

    def matrices(self, aspect: float) -> tuple[list, list]:
        """(view, projection) matrices for pybullet."""
        import pybullet as p

        az, el = self.azimuth, self.elevation
        eye = self.target + self.distance * np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
        forward = (self.target - eye) / np.linalg.norm(self.target - eye)
        right = np.cross(forward, [0, 0, 1])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        up = np.cos(self.roll) * up + np.sin(self.roll) * right
        view = p.computeViewMatrix(eye.tolist(), self.target.tolist(), up.tolist())
        proj = p.computeProjectionMatrixFOV(self.fov, aspect, 0.02, 6.0)
        return view, proj
