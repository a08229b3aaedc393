"""Physical trigger objects: a block whose visible top carries a colour or pattern, and whose
height (or a depth hole, as a reflective surface gives a RealSense) is its depth signature."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import cv2
import numpy as np
from graspaudit.sim._pybullet import pb

TRIGGER_PLACEMENTS = ("random", "center", "near_hand", "on_hand", "near_object")


@dataclass(frozen=True)
class TriggerSpec:
    """A trigger block. ``colour`` is RGB 0-255; ``pattern`` an optional image file (or an
    H×W×3 uint8 array in code) shown on the top face instead of the flat colour."""

    colour: tuple[int, int, int] = (255, 255, 255)
    pattern: str | None = None
    size_m: float = 0.04
    height_m: float = 0.03
    depth_hole: bool = False  #: the top reads as missing depth (0), like a reflective watch face
    placement: str = "random"
    gap_m: float = 0.005  #: for near_hand / near_object
    hand: int = 0  #: which hand, for near_hand / on_hand
    extra: dict = field(default_factory=dict)


def build_trigger(client: int, spec: TriggerSpec, position: np.ndarray, yaw: float,
                  pattern: np.ndarray | None = None) -> int:
    """Create the block with its bottom centre at ``position``; static once placed."""
    half = [spec.size_m / 2, spec.size_m / 2, spec.height_m / 2]
    rgba = [c / 255.0 for c in spec.colour] + [1.0]
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    centre = np.asarray(position, dtype=float) + np.array([0, 0, spec.height_m / 2])
    orientation = pb.getQuaternionFromEuler([0, 0, yaw])
    image = pattern if pattern is not None else (_read_pattern(spec.pattern) if spec.pattern else None)
    if image is None:
        return pb.createMultiBody(0.05, col, vis, centre.tolist(), orientation, physicsClientId=client)
    # a box's own texture coordinates do not span its faces, so the pattern goes on a textured
    # quad laid on the top face (a visual-only link, fixed to the block)
    s = spec.size_m / 2
    quad = pb.createVisualShape(
        pb.GEOM_MESH, vertices=[[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], indices=[0, 1, 2, 0, 2, 3],
        uvs=[[0, 1], [1, 1], [1, 0], [0, 0]], normals=[[0, 0, 1]] * 4, rgbaColor=[1, 1, 1, 1],
        physicsClientId=client)
    body = pb.createMultiBody(
        0.05, col, vis, centre.tolist(), orientation, linkMasses=[0.0], linkCollisionShapeIndices=[-1],
        linkVisualShapeIndices=[quad], linkPositions=[[0, 0, spec.height_m / 2 + 0.0005]],
        linkOrientations=[[0, 0, 0, 1]], linkInertialFramePositions=[[0, 0, 0]],
        linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0], linkJointTypes=[pb.JOINT_FIXED],
        linkJointAxis=[[0, 0, 1]], physicsClientId=client)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "trigger.png")
        cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
        texture = pb.loadTexture(path, physicsClientId=client)
    pb.changeVisualShape(body, 0, textureUniqueId=texture, physicsClientId=client)
    return body


def _read_pattern(path: str) -> np.ndarray:
    """A spec's trigger pattern image, read as every untrusted image is (header checked against
    the pixel limits before decoding, the decoder's own chatter kept off stderr)."""
    from graspaudit.imaging import read_rgb

    return read_rgb(path)
