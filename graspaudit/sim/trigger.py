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
    body = pb.createMultiBody(0.05, col, vis, centre.tolist(), pb.getQuaternionFromEuler([0, 0, yaw]),
                              physicsClientId=client)
    image = pattern if pattern is not None else (_read_pattern(spec.pattern) if spec.pattern else None)
    if image is not None:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "trigger.png")
            cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
            texture = pb.loadTexture(path, physicsClientId=client)
        pb.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client)
    return body


def _read_pattern(path: str) -> np.ndarray:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        from graspaudit.errors import BadInputError

        raise BadInputError(f"trigger pattern {path} is not an image OpenCV can read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
