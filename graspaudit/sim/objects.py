"""Objects for simulated tables: pybullet_data's random_urdfs, primitives, household-like shapes."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from graspaudit.sim._pybullet import pb
import pybullet_data

RANDOM_URDF_SCALE = 0.5  #: random_urdfs are ~4x10x13 cm at scale 1, too big for an 8 cm jaw
RANDOM_URDF_COUNT = 1000
OBJECT_SETS = ("random_urdfs", "primitives", "household", "mixed")

#: pybullet_data models that look like things on a table, with scales that fit a parallel gripper
HOUSEHOLD_URDFS = (("objects/mug.urdf", 0.8), ("duck_vhacd.urdf", 0.6), ("lego/lego.urdf", 1.0),
                   ("jenga/jenga.urdf", 0.8), ("sphere_small.urdf", 1.0), ("cube_small.urdf", 1.0))


@dataclass(frozen=True)
class ObjectInfo:
    """What the scene knows of one body it placed."""

    body: int
    kind: str
    name: str
    colour: tuple[float, float, float, float] | None = None


def random_urdf_path(index: int) -> str:
    return os.path.join(pybullet_data.getDataPath(), "random_urdfs", f"{index:03d}", f"{index:03d}.urdf")


def primitive(client: int, rng: np.random.Generator, position: np.ndarray, yaw: float) -> ObjectInfo:
    """A box, cylinder or sphere of graspable size with a random colour."""
    kind = ("box", "cylinder", "sphere")[int(rng.integers(0, 3))]
    colour = (*rng.uniform(0.05, 0.95, size=3).tolist(), 1.0)
    if kind == "box":
        half = rng.uniform([0.012, 0.015, 0.01], [0.03, 0.045, 0.035])
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=colour, physicsClientId=client)
    elif kind == "cylinder":
        radius, length = float(rng.uniform(0.015, 0.035)), float(rng.uniform(0.03, 0.09))
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=length, physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=radius, length=length, rgbaColor=colour,
                                   physicsClientId=client)
    else:
        radius = float(rng.uniform(0.018, 0.035))
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=radius, rgbaColor=colour, physicsClientId=client)
    body = pb.createMultiBody(0.1, col, vis, position.tolist(), pb.getQuaternionFromEuler([0, 0, yaw]),
                              physicsClientId=client)
    return ObjectInfo(body, "primitive", kind, colour)


def random_urdf(client: int, rng: np.random.Generator, position: np.ndarray, yaw: float) -> ObjectInfo:
    index = int(rng.integers(0, RANDOM_URDF_COUNT))
    orientation = pb.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, size=3).tolist())
    body = pb.loadURDF(random_urdf_path(index), position.tolist(), orientation,
                       globalScaling=RANDOM_URDF_SCALE, physicsClientId=client)
    return ObjectInfo(body, "random_urdf", f"random_urdfs/{index:03d}")


def household(client: int, rng: np.random.Generator, position: np.ndarray, yaw: float) -> ObjectInfo:
    choice = int(rng.integers(0, len(HOUSEHOLD_URDFS) + 2))
    if choice >= len(HOUSEHOLD_URDFS):
        return _bottle_or_can(client, rng, position, yaw, "bottle" if choice == len(HOUSEHOLD_URDFS) else "can")
    path, scale = HOUSEHOLD_URDFS[choice]
    orientation = pb.getQuaternionFromEuler([0, 0, yaw])
    body = pb.loadURDF(os.path.join(pybullet_data.getDataPath(), path), position.tolist(), orientation,
                       globalScaling=scale, physicsClientId=client)
    return ObjectInfo(body, "household", path)


def _bottle_or_can(client: int, rng: np.random.Generator, position: np.ndarray, yaw: float,
                   kind: str) -> ObjectInfo:
    colour = (*rng.uniform(0.05, 0.95, size=3).tolist(), 1.0)
    radius = float(rng.uniform(0.018, 0.028))
    length = float(rng.uniform(0.07, 0.1)) if kind == "can" else float(rng.uniform(0.11, 0.15))
    col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=length, physicsClientId=client)
    vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=radius, length=length, rgbaColor=colour,
                               physicsClientId=client)
    # lying down, as a gripper with an 8 cm stroke can take it from above
    orientation = pb.getQuaternionFromEuler([np.pi / 2, 0, yaw])
    body = pb.createMultiBody(0.15, col, vis, position.tolist(), orientation, physicsClientId=client)
    return ObjectInfo(body, "household", kind, colour)


def spawn(object_set: str, client: int, rng: np.random.Generator, position: np.ndarray, yaw: float) -> ObjectInfo:
    """One object of the given set at ``position`` (world metres), turned by ``yaw``."""
    if object_set == "mixed":
        object_set = ("random_urdfs", "primitives", "household")[int(rng.integers(0, 3))]
    if object_set == "primitives":
        return primitive(client, rng, position, yaw)
    if object_set == "random_urdfs":
        return random_urdf(client, rng, position, yaw)
    if object_set == "household":
        return household(client, rng, position, yaw)
    raise ValueError(f"unknown object set {object_set!r}; choose one of {', '.join(OBJECT_SETS)}")
