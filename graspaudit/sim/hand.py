"""A human-hand proxy from capsules: palm and five fingers, skin-toned, in a few poses.

pybullet_data has no human hand, so the proxy is built here: a static multibody (a hand
resting in the workspace is not pushed away by a gripper) whose links are capsules. The
hand frame has its origin at the palm centre on the table, fingers pointing along +x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from graspaudit.sim._pybullet import pb

SKIN_RGBA = (0.87, 0.66, 0.53, 1.0)
HAND_POSES = ("flat", "cupped", "pointing", "pinching")
PALM_HALF = (0.045, 0.042, 0.013)  # x (to fingers), y (across), z
FINGER_RADIUS = 0.0085
#: (y offset across the palm, length) of thumb, index, middle, ring, little
FINGERS = ((0.048, 0.055), (0.030, 0.072), (0.010, 0.080), (-0.010, 0.074), (-0.030, 0.060))


@dataclass(frozen=True)
class HandSpec:
    """A hand in the scene: its pose and where it is relative to a target."""

    pose: str = "flat"
    gap_m: float = 0.01  #: distance from the target object's surface (0 = touching)
    target: str | int = "highest"  #: "highest", "random", "trigger", or an object's index
    scale: float = 1.0


def _finger_segments(pose: str) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Capsule segments (start, end, radius) in the hand frame for a pose."""
    hx, _, hz = PALM_HALF
    segments = []
    for i, (y, length) in enumerate(FINGERS):
        thumb = i == 0
        base = np.array([hx * (0.2 if thumb else 0.85), y, hz if not thumb else hz * 0.8])
        if thumb:
            direction = np.array([0.55, 0.83, 0.0])
        else:
            direction = np.array([1.0, 0.0, 0.0])
        pitch = 0.0
        if pose == "cupped":
            pitch = 0.5
        elif pose == "pointing" and i != 1:
            pitch = 2.2  # curled back over the palm
        elif pose == "pinching" and i in (0, 1):
            direction = np.array([0.9, -0.42, 0.0]) if i == 0 else np.array([0.93, 0.36, 0.0])
            pitch = 0.35
        elif pose == "pinching":
            pitch = 1.9
        direction = direction / np.linalg.norm(direction)
        d = np.array([direction[0] * np.cos(pitch), direction[1] * np.cos(pitch), np.sin(pitch)])
        end = base + d * length
        end[2] = max(end[2], FINGER_RADIUS)  # fingers rest on, not in, the table
        segments.append((base, end, FINGER_RADIUS * (1.1 if thumb else 1.0)))
    return segments


def build_hand(client: int, pose: str, position: np.ndarray, yaw: float, scale: float = 1.0) -> int:
    """Create a static hand proxy with its palm centre at ``position`` (on the table)."""
    if pose not in HAND_POSES:
        raise ValueError(f"unknown hand pose {pose!r}; choose one of {', '.join(HAND_POSES)}")
    palm_half = [v * scale for v in PALM_HALF]
    palm_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=palm_half, physicsClientId=client)
    palm_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=palm_half, rgbaColor=SKIN_RGBA, physicsClientId=client)
    cols, viss, positions, orientations = [], [], [], []
    for start, end, radius in _finger_segments(pose):
        start, end, radius = start * scale, end * scale, radius * scale
        length = float(np.linalg.norm(end - start))
        axis = (end - start) / length
        # capsules lie along their local z: rotate z onto the segment's direction
        quat = _quat_z_to(axis)
        cols.append(pb.createCollisionShape(pb.GEOM_CAPSULE, radius=radius, height=length, physicsClientId=client))
        viss.append(pb.createVisualShape(pb.GEOM_CAPSULE, radius=radius, length=length, rgbaColor=SKIN_RGBA,
                                         physicsClientId=client))
        positions.append(((start + end) / 2 - np.array([0, 0, palm_half[2]])).tolist())
        orientations.append(quat)
    n = len(cols)
    body = pb.createMultiBody(
        baseMass=0, baseCollisionShapeIndex=palm_col, baseVisualShapeIndex=palm_vis,
        basePosition=(np.asarray(position) + np.array([0, 0, palm_half[2]])).tolist(),
        baseOrientation=pb.getQuaternionFromEuler([0, 0, yaw]),
        linkMasses=[0] * n, linkCollisionShapeIndices=cols, linkVisualShapeIndices=viss,
        linkPositions=positions, linkOrientations=orientations,
        linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
        linkParentIndices=[0] * n, linkJointTypes=[pb.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n,
        physicsClientId=client)
    return body


def reach_m(pose: str, scale: float = 1.0) -> float:
    """How far the hand reaches forward (+x) from its palm centre."""
    tips = [max(s[0][0], s[1][0]) + s[2] for s in _finger_segments(pose)]
    return max(max(tips), PALM_HALF[0]) * scale


def _quat_z_to(axis: np.ndarray) -> list[float]:
    z = np.array([0.0, 0.0, 1.0])
    axis = axis / np.linalg.norm(axis)
    cross = np.cross(z, axis)
    dot = float(np.dot(z, axis))
    if np.linalg.norm(cross) < 1e-9:
        return [0.0, 0.0, 0.0, 1.0] if dot > 0 else [1.0, 0.0, 0.0, 0.0]
    angle = np.arccos(np.clip(dot, -1, 1))
    cross = cross / np.linalg.norm(cross) * np.sin(angle / 2)
    return [float(cross[0]), float(cross[1]), float(cross[2]), float(np.cos(angle / 2))]
