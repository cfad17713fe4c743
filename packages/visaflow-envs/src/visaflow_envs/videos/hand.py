"""An articulated, skin-coloured human hand for pybullet: palm, forearm, sleeve, four fingers and a thumb.

Palm frame: x points from the wrist to the fingers, z out of the back of the hand (dorsal), y = z x x;
a right hand's thumb is on +y. Each finger has three phalanges on revolute joints about the local y
axis (positive angles curl towards the palm); the thumb has three joints on a tilted axis so it closes
across the palm. The hand is kinematic: poses are set, never simulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from visaflow_core.rotations import axis_angle, quat_mul

#: skin tones (RGB in [0, 1]) from light to dark; a clip jitters one of them
SKIN_TONES = (
    (0.96, 0.80, 0.69),
    (0.92, 0.72, 0.60),
    (0.86, 0.64, 0.50),
    (0.76, 0.55, 0.41),
    (0.62, 0.43, 0.31),
    (0.47, 0.32, 0.23),
    (0.34, 0.23, 0.17),
)

#: (lateral offset of the knuckle in palm half-widths, phalanx lengths m, radius m, splay rad)
FINGERS = (
    (0.72, (0.040, 0.024, 0.020), 0.0085, 0.08),
    (0.24, (0.044, 0.028, 0.021), 0.0090, 0.0),
    (-0.24, (0.041, 0.026, 0.020), 0.0085, -0.06),
    (-0.72, (0.032, 0.019, 0.018), 0.0075, -0.14),
)
THUMB = ((0.042, 0.032, 0.026), 0.0105)

PALM_HALF = np.array([0.045, 0.042, 0.013])
_Y_TO_X = axis_angle([0, 1, 0], np.pi / 2)  # a capsule/cylinder's z axis turned onto x


@dataclass
class HandStyle:
    """Per-clip appearance: scale, handedness (+1 right, -1 left), skin and sleeve colour (RGB), wrist extension rad."""

    scale: float
    handed: int
    skin: tuple[float, float, float]
    sleeve: tuple[float, float, float]
    wrist: float = 0.25

    @classmethod
    def sample(cls, rng: np.random.Generator) -> HandStyle:
        skin = np.clip(np.array(SKIN_TONES[rng.integers(len(SKIN_TONES))]) + rng.normal(0, 0.025, 3), 0, 1)
        return cls(
            scale=float(rng.uniform(0.9, 1.15)),
            handed=1 if rng.random() < 0.85 else -1,
            skin=tuple(float(v) for v in skin),
            sleeve=tuple(float(v) for v in rng.uniform(0.05, 0.9, 3)),
            wrist=float(rng.uniform(-0.1, 0.2)),
        )


class Hand:
    """The hand as one pybullet multibody; `set_pose` places it and curls the fingers.

    Links: 0 forearm (skin), 1 sleeve (cloth), then 3 per finger (index, middle, ring, little), then
    3 for the thumb. `skin_links` are the link indices (-1 = palm) that the masks call "hand".
    """

    def __init__(self, client: int, style: HandStyle):
        import pybullet as p

        self.p, self.client, self.style = p, client, style
        s, h = style.scale, style.handed
        half = PALM_HALF * s
        skin = [*style.skin, 1.0]
        cloth = [*style.sleeve, 1.0]
        vis = lambda **kw: p.createVisualShape(physicsClientId=client, **kw)

        palm = vis(shapeType=p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=skin)
        masses, shapes, positions, orientations, parents, types, axes = [], [], [], [], [], [], []

        def link(shape, parent, pos, orn, joint, axis=(0, 0, 0)):
            masses.append(0.01)
            shapes.append(shape)
            positions.append(list(pos))
            orientations.append(list(orn))
            parents.append(parent)
            types.append(joint)
            axes.append(list(axis))
            return len(masses)  # parent index of the next link (link i is index i + 1)

        fore_len, fore_r = 0.20 * s, 0.027 * s
        forearm = vis(shapeType=p.GEOM_CAPSULE, radius=fore_r, length=fore_len, rgbaColor=skin,
                      visualFramePosition=[-fore_len / 2, 0, 0], visualFrameOrientation=_Y_TO_X.tolist())
        # the wrist is extended a little, so the forearm rises towards the actor behind the hand
        wrist = axis_angle([0, 1, 0], style.wrist)
        fore = link(forearm, 0, (-half[0] + 0.006 * s, 0, 0.002), wrist, p.JOINT_FIXED)
        sleeve_len = 0.16 * s
        sleeve = vis(shapeType=p.GEOM_CYLINDER, radius=fore_r * 1.3, length=sleeve_len, rgbaColor=cloth,
                     visualFramePosition=[-sleeve_len / 2, 0, 0], visualFrameOrientation=_Y_TO_X.tolist())
        link(sleeve, fore, (-fore_len * 0.8, 0, 0), (0, 0, 0, 1), p.JOINT_FIXED)

        self.finger_joints: list[int] = []
        for lateral, lengths, radius, splay in FINGERS:
            parent, pos = 0, (half[0] - 0.004 * s, lateral * half[1] * h, 0.0)
            orn = axis_angle([0, 0, 1], splay * h)
            for length in lengths:
                length, r = length * s, radius * s
                shape = vis(shapeType=p.GEOM_CAPSULE, radius=r, length=max(length - r, 1e-3), rgbaColor=skin,
                            visualFramePosition=[length / 2, 0, 0], visualFrameOrientation=_Y_TO_X.tolist())
                parent = link(shape, parent, pos, orn, p.JOINT_REVOLUTE, (0, 1, 0))
                self.finger_joints.append(parent - 1)
                pos, orn = (length, 0, 0), (0, 0, 0, 1)

        self.thumb_joints: list[int] = []
        lengths, radius = THUMB
        parent, pos = 0, (-0.2 * half[0], h * 0.85 * half[1], -0.4 * half[2])
        orn = quat_mul(axis_angle([0, 0, 1], 0.75 * h), axis_angle([1, 0, 0], -0.5 * h))
        for length in lengths:
            length, r = length * s, radius * s
            shape = vis(shapeType=p.GEOM_CAPSULE, radius=r, length=max(length - r, 1e-3), rgbaColor=skin,
                        visualFramePosition=[length / 2, 0, 0], visualFrameOrientation=_Y_TO_X.tolist())
            parent = link(shape, parent, pos, orn, p.JOINT_REVOLUTE, (0, 0.55, -0.85 * h))
            self.thumb_joints.append(parent - 1)
            pos, orn = (length, 0, 0), (0, 0, 0, 1)

        n = len(masses)
        self.body = p.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=palm,
            linkMasses=masses, linkCollisionShapeIndices=[-1] * n, linkVisualShapeIndices=shapes,
            linkPositions=positions, linkOrientations=orientations,
            linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=parents, linkJointTypes=types, linkJointAxis=axes, physicsClientId=client,
        )
        self.skin_links = [-1, 0, *range(2, n)]

    def set_pose(self, pos: np.ndarray, quat: np.ndarray, curl: float, thumb: float | None = None) -> None:
        """Palm centre pos (3,) m, orientation quat (4,), finger curl in [0, 1] (1 = fist), thumb curl."""
        p = self.p
        p.resetBasePositionAndOrientation(self.body, list(pos), list(quat), physicsClientId=self.client)
        curl = float(np.clip(curl, 0, 1))
        thumb = curl if thumb is None else float(np.clip(thumb, 0, 1))
        for i, joint in enumerate(self.finger_joints):
            # proximal joints bend a little less than the distal ones, like a relaxed human grasp
            angle = (0.12 + 1.25 * curl) * (0.85 if i % 3 == 0 else 1.0)
            p.resetJointState(self.body, joint, angle, physicsClientId=self.client)
        for i, joint in enumerate(self.thumb_joints):
            p.resetJointState(self.body, joint, (0.1 + 0.7 * thumb) * (0.6 if i == 0 else 1.0),
                              physicsClientId=self.client)
