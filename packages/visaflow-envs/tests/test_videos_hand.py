"""The articulated hand: five digits on revolute joints that curl, skin-coloured, driven kinematically."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def client():
    import pybullet as p

    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


def test_hand_has_jointed_fingers_that_curl(client):
    import pybullet as p
    from visaflow_envs.videos.actions import palm_down
    from visaflow_envs.videos.hand import Hand, HandStyle

    hand = Hand(client, HandStyle(scale=1.0, handed=1, skin=(0.86, 0.64, 0.5), sleeve=(0.2, 0.3, 0.7)))
    revolute = [j for j in range(p.getNumJoints(hand.body, physicsClientId=client))
                if p.getJointInfo(hand.body, j, physicsClientId=client)[2] == p.JOINT_REVOLUTE]
    assert len(revolute) == 15 and sorted(hand.finger_joints + hand.thumb_joints) == revolute

    tips = [hand.finger_joints[k] for k in (2, 5, 8, 11)] + [hand.thumb_joints[-1]]

    def tip_positions(curl):
        hand.set_pose([0, 0, 0.1], palm_down(0.0, 0.0), curl)
        return np.array([p.getLinkState(hand.body, j, computeForwardKinematics=True, physicsClientId=client)[4]
                         for j in tips])

    open_, fist = tip_positions(0.0), tip_positions(1.0)
    # curling pulls every fingertip back towards the wrist and down under the palm
    assert (fist[:4, 1] < open_[:4, 1] - 0.03).all() and (fist[:4, 2] < open_[:4, 2] - 0.01).all()
    colours = [v[7][:3] for v in p.getVisualShapeData(hand.body, physicsClientId=client)]
    assert sum(np.allclose(c, (0.86, 0.64, 0.5)) for c in colours) == len(colours) - 1  # all but the sleeve
