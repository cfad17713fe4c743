"""The Franka tabletop scene as MJCF, built from the Franka Panda assets gymnasium-robotics ships.

World frame: the robot base at the origin facing +x, the table top at z = 0. The Panda chain, meshes and
inertias are the gymnasium-robotics kitchen Franka's, with documented changes for a tabletop arm: every
link gets ``gravcomp="1"`` (the real arm's controller compensates gravity), joint damping drops from
100 to 30 (shoulder) and 10 to 3 (wrist) so the position servos follow a 30 Hz command (a full 2 cm
step moves the TCP ~1.25 cm per step in steady state, a 0.05 rad yaw step ~0.037 rad), and a "tcp"
site between the finger pads plus a "wrist" camera are added on the hand. Objects: an open tray
("container", long axis along its local x), an "eggplant" (a purple capsule with a green calyx), a flat
"target region" disk (visual only) and a table.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path

import numpy as np
from visaflow_core.extras import MissingExtraError

#: physics step and steps per control step: 16 x 1/480 s = 1/30 s (30 Hz control)
TIMESTEP = 1.0 / 480.0
N_SUBSTEPS = 16

#: container (tray) geometry, metres: inner half extents along its local x and y, wall height
CONTAINER_HALF = (0.10, 0.07)
CONTAINER_WALL = 0.045
CONTAINER_THICK = 0.006
#: eggplant capsule: radius and half length of its axis (local x)
EGGPLANT_RADIUS = 0.022
EGGPLANT_HALF = 0.045
#: target region disk radius
TARGET_RADIUS = 0.08

#: joint damping (N m s/rad) of the shoulder joints 1-4 (kitchen: 100) and the wrist joints 5-7 (kitchen: 10)
ARM_DAMPING = 30
FOREARM_DAMPING = 3
#: the TCP site's offset along the hand axis from link7 (between the finger pads)
TCP_OFFSET = 0.245
#: wrist (eye-in-hand) camera on link7: position, euler, vertical field of view (degrees)
WRIST_CAMERA = ("0.07 0 0.09", "0 3.14159 1.5708", 80)
#: front (eye-to-hand) camera position and the point it looks at
FRONT_CAMERA = ((1.05, 0.0, 0.62), (0.42, 0.04, 0.05))


def franka_assets_dir() -> Path:
    """The gymnasium-robotics kitchen Franka assets folder (chain.xml, meshes/)."""
    spec = importlib.util.find_spec(
        "gymnasium_robotics"
    )  # no import: it prints a warning and loads gymnasium
    if spec is None or spec.origin is None:
        raise MissingExtraError(
            "visaflow's franka scene needs gymnasium-robotics>=1.3 (its kitchen Franka MJCF and meshes): "
            "pip install 'visaflow-envs[franka]'"
        )
    path = Path(spec.origin).parent / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    if not (path / "chain.xml").is_file():
        raise FileNotFoundError(
            f"Franka assets not found at {path}: visaflow's franka scene needs gymnasium-robotics>=1.3, which "
            "ships the kitchen Franka MJCF and meshes: pip install 'visaflow-envs[franka]'"
        )
    return path


def _inner(path: Path) -> str:
    """The body of a <mujocoinclude> file."""
    text = path.read_text()
    start = text.index("<mujocoinclude>") + len("<mujocoinclude>")
    return text[start : text.rindex("</mujocoinclude>")]


def _xyaxes(pos, target) -> str:
    """MJCF camera xyaxes looking from pos at target with z up."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def _container_geoms() -> str:
    hx, hy = CONTAINER_HALF
    t, h = CONTAINER_THICK, CONTAINER_WALL / 2
    common = 'class="container" '
    walls = [
        (0, 0, t, hx + 2 * t, hy + 2 * t, t),  # bottom
        (hx + t, 0, h + t, t, hy + 2 * t, h),
        (-hx - t, 0, h + t, t, hy + 2 * t, h),
        (0, hy + t, h + t, hx, t, h),
        (0, -hy - t, h + t, hx, t, h),
    ]
    return "\n".join(
        f'<geom {common}type="box" pos="{x:.4f} {y:.4f} {z:.4f}" size="{sx:.4f} {sy:.4f} {sz:.4f}"/>'
        for x, y, z, sx, sy, sz in walls
    )


@lru_cache(maxsize=1)
def scene_xml() -> str:
    """The complete scene MJCF (meshes referenced by absolute path into gymnasium-robotics)."""
    assets = franka_assets_dir()
    chain = _inner(assets / "chain.xml").replace("<body name=", '<body gravcomp="1" name=')
    # a TCP site between the finger pads and the wrist camera, on the hand (link7)
    chain = chain.replace(
        "<site name='end_effector'",
        f'<site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" euler="0 0 -0.785398" group="4"/>'
        f'<camera name="wrist" pos="{WRIST_CAMERA[0]}" euler="{WRIST_CAMERA[1]}" fovy="{WRIST_CAMERA[2]}"/>'
        "<site name='end_effector'",
        1,
    )
    defaults = _inner(assets / "assets.xml")
    defaults = defaults.replace('<joint damping="100"/>', f'<joint damping="{ARM_DAMPING}"/>', 1)
    defaults = defaults.replace('<joint damping="10"/>', f'<joint damping="{FOREARM_DAMPING}"/>', 1)
    defaults = defaults.replace('meshdir="franka_assets/meshes"', f'meshdir="{assets / "meshes"}"')
    defaults = defaults.replace('<option timestep="0.002"/>', "")
    actuators = _inner(assets / "actuator.xml")
    cam_pos, cam_target = FRONT_CAMERA
    r, hl = EGGPLANT_RADIUS, EGGPLANT_HALF
    return f"""
<mujoco model="visaflow_franka">
  <compiler inertiafromgeom="auto" inertiagrouprange="0 5" angle="radian"/>
  <option timestep="{TIMESTEP:.8f}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  {defaults}
  <default>
    <default class="container">
      <geom rgba="0.15 0.35 0.75 1" density="300" friction="0.5 0.01 0.001" group="1"/>
    </default>
  </default>
  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.62 0.5 0.36" width="32" height="32"/>
    <material name="table" texture="wood" rgba="0.62 0.5 0.36 1"/>
  </asset>
  <worldbody>
    <light directional="true" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1" pos="0.5 0 2" dir="-0.2 0 -1" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" pos="0.45 0 -0.02" size="0.55 0.6 0.02" material="table" friction="0.6 0.01 0.001"/>
    <geom name="target_region" type="cylinder" pos="0.54 0.15 0.0006" size="{TARGET_RADIUS} 0.0005"
          rgba="0.95 0.85 0.2 1" contype="0" conaffinity="0" group="1"/>
    <camera name="front" pos="{" ".join(map(str, cam_pos))}" xyaxes="{_xyaxes(cam_pos, cam_target)}" fovy="48"/>
    <body name="robot_base" pos="0 0 0">
      {chain}
    </body>
    <body name="container" pos="0.5 -0.12 0.001">
      <freejoint name="container"/>
      {_container_geoms()}
    </body>
    <body name="eggplant" pos="0.3 0.1 {r + 0.001}">
      <freejoint name="eggplant"/>
      <geom name="eggplant" type="capsule" fromto="{-hl} 0 0 {hl} 0 0" size="{r}" mass="0.06"
            rgba="0.35 0.1 0.45 1" friction="1.2 0.02 0.002" condim="4" priority="1"/>
      <geom name="eggplant_calyx" type="cylinder" pos="{hl + r * 0.8:.4f} 0 0" euler="0 1.5708 0"
            size="{r * 0.55:.4f} {r * 0.4:.4f}" mass="0.005" rgba="0.2 0.5 0.15 1"/>
    </body>
  </worldbody>
  {actuators}
</mujoco>
"""
