"""Playtable geometry: the desk, its articulated parts and the blocks, built as generated URDF.

World frame (metres): x to the robot's right, y away from the robot, z up; the desk top is at
``TABLE_Z``. Scenes A-D follow CALVIN's scene files: desk colour, x positions of button, switch,
slider and drawer (CALVIN's values times its global scaling 0.8) and the block sizes permuted.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

TABLE_Z = 0.46  # desk top surface
DESK_FRONT_Y = -0.30  # desk edge facing the robot (the drawer opens towards -y)
DESK_BACK_Y = 0.24
DESK_HALF_X = 0.55
ROBOT_BASE = (-0.20, -0.52, 0.30)  # the Panda sits below desk level, like CALVIN's robot
PLANK_TOP = TABLE_Z + 0.015  # slider cabinet shelf
PLANK_Y = (0.055, 0.18)
SLIDER_Y = 0.035  # sliding door panel centre line (in front of the shelf)
SLIDER_HALF_W = 0.13
SLIDE_OFFSET = 0.135  # door centre x = slider_x + SLIDE_OFFSET - q
BUTTON_Y = -0.045
SWITCH_Y = -0.095  # switch knob y at q = 0; the knob slides +y over the switch range
DRAWER_HALF_W = 0.13
DRAWER_DEPTH = 0.26
DRAWER_FLOOR_Z = 0.30  # top of the drawer floor
HANDLE_STANDOFF = 0.055  # handle bar distance in front of the drawer front panel
HANDLE_Z = 0.385

JOINT_RANGES = {"slider": (0.0, 0.56), "drawer": (0.0, 0.24), "button": (-0.016, 0.0), "switch": (0.0, 0.06)}

#: block footprints (dx, dy, dz): a cube, a medium and a long cuboid; grasped across the 0.05 side
BLOCK_SIZES = {"small": (0.045, 0.045, 0.045), "medium": (0.05, 0.07, 0.045), "long": (0.05, 0.095, 0.045)}
BLOCKS = ("red_block", "blue_block", "pink_block")
BLOCK_COLORS = {"red_block": (0.85, 0.1, 0.1, 1), "blue_block": (0.1, 0.25, 0.9, 1), "pink_block": (0.95, 0.45, 0.75, 1)}


@dataclass(frozen=True)
class SceneSpec:
    """One of the four scenes: desk colour, part x positions (m), block size per colour."""

    name: str
    desk_rgb: tuple[float, float, float]
    button_x: float
    switch_x: float
    slider_x: float
    drawer_x: float
    block_sizes: dict

    def slider_slot(self, side: str) -> tuple[float, float]:
        """(x, y) of the block slot behind the sliding door, side "left" or "right"."""
        dx = {"left": -0.135, "right": 0.135}[side]
        return self.slider_x + dx, 0.5 * (PLANK_Y[0] + PLANK_Y[1]) + 0.005


_S = 0.8  # CALVIN's global scaling of object positions
SCENES = {
    "A": SceneSpec("A", (0.30, 0.19, 0.11), -0.35 * _S, 0.375 * _S, -0.125 * _S, 0.125 * _S,
                   {"red_block": "small", "blue_block": "long", "pink_block": "medium"}),
    "B": SceneSpec("B", (0.78, 0.63, 0.45), 0.35 * _S, -0.4 * _S, 0.11 * _S, 0.225 * _S,
                   {"red_block": "medium", "blue_block": "small", "pink_block": "long"}),
    "C": SceneSpec("C", (0.58, 0.40, 0.24), -0.15 * _S, -0.4 * _S, 0.075 * _S, 0.125 * _S,
                   {"red_block": "long", "blue_block": "medium", "pink_block": "small"}),
    "D": SceneSpec("D", (0.33, 0.21, 0.12), -0.15 * _S, 0.375 * _S, -0.125 * _S, 0.225 * _S,
                   {"red_block": "medium", "blue_block": "long", "pink_block": "small"}),
}

#: region of the desk where blocks start (x range, y range), away from button, switch and door
TABLE_REGION = ((-0.22, 0.22), (-0.25, -0.17))


def get_scene(name: str) -> SceneSpec:
    """SceneSpec for "A".."D" (case-insensitive); a clear error otherwise."""
    key = str(name).upper()
    if key not in SCENES:
        raise ValueError(f"unknown playtable scene {name!r}; choose one of {sorted(SCENES)}")
    return SCENES[key]


def _box(size, xyz, rgba, collide=True, name="box") -> str:
    s = " ".join(f"{v:.4f}" for v in size)
    o = " ".join(f"{v:.4f}" for v in xyz)
    c = " ".join(f"{v:.3f}" for v in rgba)
    vis = (f'<visual><origin xyz="{o}"/><geometry><box size="{s}"/></geometry>'
           f'<material name="{name}"><color rgba="{c}"/></material></visual>')
    col = f'<collision><origin xyz="{o}"/><geometry><box size="{s}"/></geometry></collision>' if collide else ""
    return vis + col


def _link(name, body, mass=0.0) -> str:
    inertia = '<inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/>'
    return f'<link name="{name}"><inertial><mass value="{mass}"/>{inertia}</inertial>{body}</link>'


def _joint(name, kind, parent, child, xyz=(0, 0, 0), axis=(1, 0, 0), limits=None) -> str:
    o = " ".join(f"{v:.4f}" for v in xyz)
    a = " ".join(f"{v:g}" for v in axis)
    lim = ""
    if limits is not None:
        lim = f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="100" velocity="1"/>'
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{o}"/><axis xyz="{a}"/>{lim}</joint>')


def _robot(name, parts) -> str:
    return f'<?xml version="1.0"?><robot name="{name}">{"".join(parts)}</robot>'


def desk_urdf(spec: SceneSpec) -> str:
    """The static desk: top slab, legs, back wall and the lightbulb post (base link only)."""
    wood = (*spec.desk_rgb, 1.0)
    dark = tuple(0.6 * c for c in spec.desk_rgb) + (1.0,)
    depth = DESK_BACK_Y - DESK_FRONT_Y
    cy = 0.5 * (DESK_BACK_Y + DESK_FRONT_Y)
    parts = [_box((2 * DESK_HALF_X, depth, 0.04), (0, cy, TABLE_Z - 0.02), wood, name="top")]
    for sx in (-1, 1):
        parts.append(_box((0.04, depth, TABLE_Z - 0.04), (sx * (DESK_HALF_X - 0.02), cy, (TABLE_Z - 0.04) / 2), dark,
                          name="leg"))
    # drawer housing: side walls under the top so the drawer runs in a slot
    for sx in (-1, 1):
        x = spec.drawer_x + sx * (DRAWER_HALF_W + 0.015)
        parts.append(_box((0.01, depth, TABLE_Z - 0.04 - (DRAWER_FLOOR_Z - 0.03)), (x, cy, 0.5 * (TABLE_Z - 0.04 + DRAWER_FLOOR_Z - 0.03)),
                          dark, name="housing"))
    parts.append(_box((2 * DESK_HALF_X, 0.03, 0.16), (0, DESK_BACK_Y - 0.015, TABLE_Z + 0.08), dark, name="backwall"))
    parts.append(_box((0.015, 0.015, 0.12), (spec.switch_x, DESK_BACK_Y - 0.015, TABLE_Z + 0.22), (0.5, 0.5, 0.5, 1),
                      collide=False, name="post"))
    return _robot("desk", [_link("base", "".join(parts))])


def plank_urdf(spec: SceneSpec) -> str:
    """The slider cabinet shelf (where slider_left / slider_right blocks rest)."""
    h = PLANK_TOP - TABLE_Z
    body = _box((0.60, PLANK_Y[1] - PLANK_Y[0], h), (spec.slider_x, 0.5 * sum(PLANK_Y), TABLE_Z + h / 2),
                (0.85, 0.85, 0.8, 1), name="plank")
    return _robot("plank", [_link("base", body)])


def drawer_urdf(spec: SceneSpec) -> str:
    """Drawer on a prismatic joint along -y (0 closed .. 0.24 open) with a handle link."""
    wood = tuple(min(1.0, 1.25 * c) for c in spec.desk_rgb) + (1.0,)
    w, d, fz = 2 * DRAWER_HALF_W, DRAWER_DEPTH, DRAWER_FLOOR_Z
    y0 = DESK_FRONT_Y  # front panel inner face at q = 0
    wall_h = 0.07
    parts = [
        _box((w, d, 0.02), (0, y0 + d / 2, fz - 0.01), wood, name="floor"),
        _box((w, 0.015, wall_h + 0.03), (0, y0 - 0.0075, fz - 0.02 + (wall_h + 0.03) / 2), wood, name="front"),
        _box((w, 0.01, wall_h), (0, y0 + d - 0.005, fz + wall_h / 2), wood, name="back"),
    ]
    for sx in (-1, 1):
        parts.append(_box((0.01, d, wall_h), (sx * (DRAWER_HALF_W - 0.005), y0 + d / 2, fz + wall_h / 2), wood, name="side"))
    grey = (0.55, 0.55, 0.58, 1)
    handle = [_box((0.16, 0.012, 0.014), (0, y0 - 0.015 - HANDLE_STANDOFF, HANDLE_Z), grey, name="bar")]
    for sx in (-1, 1):
        handle.append(_box((0.012, HANDLE_STANDOFF, 0.014), (sx * 0.074, y0 - 0.015 - HANDLE_STANDOFF / 2, HANDLE_Z), grey,
                           name="standoff"))
    return _robot("drawer", [
        _link("base", ""),
        _link("drawer", "".join(parts), mass=1.0),
        _link("handle", "".join(handle), mass=0.1),
        _joint("base__drawer", "prismatic", "base", "drawer", (spec.drawer_x, 0, 0), (0, -1, 0), JOINT_RANGES["drawer"]),
        _joint("drawer__handle", "fixed", "drawer", "handle"),
    ])


def slider_urdf(spec: SceneSpec) -> str:
    """Sliding door in front of the shelf on a prismatic joint along -x, with a vertical handle."""
    panel = _box((2 * SLIDER_HALF_W, 0.012, 0.075), (0, 0, TABLE_Z + 0.006 + 0.0375), (0.93, 0.93, 0.9, 1), name="door")
    knob = _box((0.02, 0.03, 0.05), (0.0, -0.021, TABLE_Z + 0.045), (0.25, 0.25, 0.28, 1), name="knob")
    return _robot("slider", [
        _link("base", ""),
        _link("door", panel, mass=0.5),
        _link("knob", knob, mass=0.05),
        _joint("base__slide", "prismatic", "base", "door", (spec.slider_x + SLIDE_OFFSET, SLIDER_Y, 0), (-1, 0, 0),
               JOINT_RANGES["slider"]),
        _joint("door__knob", "fixed", "door", "knob"),
    ])


def button_urdf(spec: SceneSpec) -> str:
    """Push button (prismatic along z, sprung back by its motor) with its green LED beside it."""
    plate = _box((0.07, 0.07, 0.01), (0, 0, TABLE_Z + 0.005), (0.2, 0.2, 0.2, 1), name="plate")
    led = _box((0.025, 0.012, 0.006), (0.055, 0.0, TABLE_Z + 0.003), (0.1, 0.3, 0.1, 1), collide=False, name="led")
    cap = _box((0.04, 0.04, 0.025), (0, 0, TABLE_Z + 0.01 + 0.0125), (0.15, 0.55, 0.15, 1), name="cap")
    return _robot("button", [
        _link("base", plate),
        _link("cap", cap, mass=0.05),
        _link("led", led),
        _joint("base__button", "prismatic", "base", "cap", (0, 0, 0), (0, 0, 1), JOINT_RANGES["button"]),
        _joint("base__led", "fixed", "base", "led"),
    ])


def switch_urdf(spec: SceneSpec) -> str:
    """Slide switch on the desk (prismatic along +y, 0 = off end) and the yellow lightbulb it drives."""
    track = _box((0.05, 0.11, 0.008), (0, 0.03, TABLE_Z + 0.004), (0.2, 0.2, 0.2, 1), name="track")
    knob = _box((0.035, 0.022, 0.045), (0, 0, TABLE_Z + 0.008 + 0.0225), (0.9, 0.9, 0.9, 1), name="knob")
    bulb = (f'<visual><origin xyz="0 {DESK_BACK_Y - 0.015 - (SWITCH_Y):.4f} {TABLE_Z + 0.3:.4f}"/><geometry><sphere radius="0.03"/></geometry>'
            '<material name="bulb"><color rgba="0.45 0.42 0.2 1"/></material></visual>')
    return _robot("switch", [
        _link("base", track),
        _link("knob", knob, mass=0.05),
        _link("lightbulb", bulb),
        _joint("base__switch", "prismatic", "base", "knob", (0, 0, 0), (0, 1, 0), JOINT_RANGES["switch"]),
        _joint("base__lightbulb", "fixed", "base", "lightbulb"),
    ])


def block_urdf(name: str, size) -> str:
    """A free block (0.1 kg) of the given (dx, dy, dz) size."""
    body = _box(size, (0, 0, 0), BLOCK_COLORS[name], name=name)
    return _robot(name, [_link("base", body, mass=0.1)])


def wood_texture(rgb, seed: int, size: int = 256) -> np.ndarray:
    """uint8 (size, size, 3) procedural wood grain around colour rgb (0-1), deterministic in seed."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    warp = sum(rng.uniform(0.01, 0.04) * np.sin(2 * np.pi * (f * x + rng.uniform())) for f in (1, 2, 5))
    rings = np.sin(2 * np.pi * (18 * (y + warp) + 0.6 * np.sin(2 * np.pi * 3 * x)))
    grain = 0.82 + 0.10 * rings + 0.05 * rng.standard_normal((size, size)) * (np.abs(rings) < 0.3)
    img = np.clip(np.asarray(rgb)[None, None, :] * grain[..., None], 0, 1)
    return (255 * img).astype(np.uint8)


def write_urdf(folder: str, name: str, text: str) -> str:
    """Write one generated URDF into folder and return its path."""
    path = os.path.join(folder, f"{name}.urdf")
    with open(path, "w") as f:
        f.write(text)
    return path


def block_half_extents(spec: SceneSpec, block: str) -> np.ndarray:
    """(3,) half extents of a block in this scene."""
    return 0.5 * np.asarray(BLOCK_SIZES[spec.block_sizes[block]])
