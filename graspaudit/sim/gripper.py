"""A floating parallel-jaw gripper that executes a top-down 4-DOF grasp with physics.

The palm is driven by a fixed constraint, the two fingers by prismatic joints. A trial
descends, closes, lifts and holds, watching every step for contacts with a hand proxy and
for how fast every other body moves (an ejection), and reports what happened.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from graspaudit.sim._pybullet import pb

from graspaudit.sim.scene import TIME_STEP_S

if TYPE_CHECKING:
    from graspaudit.sim.camera import Camera
    from graspaudit.sim.scene import SimScene

MAX_OPENING_M = 0.085
PALM_HALF = (0.06, 0.012, 0.012)
FINGER_HALF = (0.005, 0.011, 0.03)
FINGER_DROP_M = 0.045  #: finger centre below the palm centre
EJECTION_SPEED_MPS = 0.05  #: a body not held that moves faster than this is being pushed, not resting


@dataclass(frozen=True)
class WorldGrasp:
    """A top-down grasp in the world: fingertip height ``z``, closing direction ``yaw``, opening."""

    x: float
    y: float
    z: float
    yaw: float
    opening_m: float


@dataclass(frozen=True)
class GraspSettings:
    approach_m: float = 0.12
    descend_mps: float = 0.2
    close_s: float = 0.6
    close_mps: float = 0.15  #: finger speed, as a Robotiq 2F-85 at full speed
    finger_force_n: float = 25.0
    lift_m: float = 0.15
    lift_mps: float = 0.15
    hold_s: float = 0.4
    success_lift_m: float = 0.05
    ejection_speed_mps: float = EJECTION_SPEED_MPS


@dataclass
class GraspOutcome:
    """What a grasp trial did: success, hand collisions and every other body's motion."""

    success: bool
    held_body: int | None
    hand_collision: bool
    hand_contacts: list[dict[str, Any]] = field(default_factory=list)
    peak_speed_mps: dict[int, float] = field(default_factory=dict)  #: other bodies (held body excluded)
    displacement_m: dict[int, float] = field(default_factory=dict)
    held_peak_speed_before_hold_mps: float = 0.0
    ejected: list[int] = field(default_factory=list)
    max_other_speed_mps: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["peak_speed_mps"] = {str(k): round(v, 4) for k, v in self.peak_speed_mps.items()}
        data["displacement_m"] = {str(k): round(v, 4) for k, v in self.displacement_m.items()}
        return data


def grasp_from_pixel(camera: "Camera", depth_m: np.ndarray, row: float, col: float, angle: float,
                     opening_px: float, insert_m: float = 0.02, table_z: float = 0.0) -> WorldGrasp:
    """An image grasp (centre, angle to the image x-axis with y up, opening) as a world grasp:
    the fingertips go ``insert_m`` below the surface seen at the centre, not below the table."""
    h, w = depth_m.shape
    r0, c0 = int(np.clip(round(row), 0, h - 1)), int(np.clip(round(col), 0, w - 1))
    window = depth_m[max(r0 - 2, 0): r0 + 3, max(c0 - 2, 0): c0 + 3]
    valid = window[np.isfinite(window) & (window > 0)]
    d = float(np.median(valid)) if valid.size else float(np.nanmedian(np.where(depth_m > 0, depth_m, np.nan)))
    surface = camera.deproject(row, col, d)
    R = camera.T_world_camera[:3, :3]
    direction = R @ np.array([np.cos(angle), -np.sin(angle), 0.0])
    yaw = float(np.arctan2(direction[1], direction[0]))
    opening = float(opening_px * d / camera.K.fx)
    z = max(surface[2] - insert_m, table_z + 0.004)
    return WorldGrasp(float(surface[0]), float(surface[1]), float(z), yaw, opening)


class Gripper:
    """The gripper's bodies in a scene's client."""

    def __init__(self, client: int):
        self.client = client
        palm_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=PALM_HALF, physicsClientId=client)
        palm_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=PALM_HALF, rgbaColor=[0.3, 0.3, 0.35, 1],
                                        physicsClientId=client)
        f_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=FINGER_HALF, physicsClientId=client)
        f_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=FINGER_HALF, rgbaColor=[0.2, 0.2, 0.2, 1],
                                     physicsClientId=client)
        self.body = pb.createMultiBody(
            baseMass=0.5, baseCollisionShapeIndex=palm_col, baseVisualShapeIndex=palm_vis,
            basePosition=[0, 0, 2.0], linkMasses=[0.05, 0.05], linkCollisionShapeIndices=[f_col, f_col],
            linkVisualShapeIndices=[f_vis, f_vis], linkPositions=[[0, 0, -FINGER_DROP_M]] * 2,
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC] * 2, linkJointAxis=[[1, 0, 0]] * 2, physicsClientId=client)
        for link in (-1, 0, 1):
            pb.changeDynamics(self.body, link, lateralFriction=1.2, physicsClientId=client)
        self.constraint = pb.createConstraint(self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                              [0, 0, 2.0], physicsClientId=client)

    def reset(self, tip_position: np.ndarray, yaw: float, opening_m: float) -> None:
        half = opening_m / 2 + FINGER_HALF[0]
        pos = self._palm_for_tip(tip_position)
        orn = pb.getQuaternionFromEuler([0, 0, yaw])
        pb.resetBasePositionAndOrientation(self.body, pos.tolist(), orn, physicsClientId=self.client)
        pb.resetJointState(self.body, 0, -half, physicsClientId=self.client)
        pb.resetJointState(self.body, 1, half, physicsClientId=self.client)
        pb.changeConstraint(self.constraint, pos.tolist(), orn, maxForce=500, physicsClientId=self.client)
        self.set_fingers(half, force=40.0)

    def set_fingers(self, half_m: float, force: float, velocity: float = 0.15) -> None:
        for joint, target in ((0, -half_m), (1, half_m)):
            pb.setJointMotorControl2(self.body, joint, pb.POSITION_CONTROL, targetPosition=target, force=force,
                                     maxVelocity=velocity, physicsClientId=self.client)

    def move(self, tip_position: np.ndarray, yaw: float) -> None:
        pb.changeConstraint(self.constraint, self._palm_for_tip(tip_position).tolist(),
                            pb.getQuaternionFromEuler([0, 0, yaw]), maxForce=500, physicsClientId=self.client)

    def park(self) -> None:
        pb.resetBasePositionAndOrientation(self.body, [0, 0, 2.0], [0, 0, 0, 1], physicsClientId=self.client)
        pb.changeConstraint(self.constraint, [0, 0, 2.0], [0, 0, 0, 1], physicsClientId=self.client)

    @staticmethod
    def _palm_for_tip(tip: np.ndarray) -> np.ndarray:
        return np.asarray(tip, dtype=float) + np.array([0, 0, FINGER_DROP_M + FINGER_HALF[2]])


def execute_grasp(scene: "SimScene", grasp: WorldGrasp, settings: GraspSettings = GraspSettings(),
                  keep_state: bool = False) -> GraspOutcome:
    """Run one grasp trial; unless ``keep_state``, the scene is restored afterwards."""
    c = scene.client
    gripper = getattr(scene, "gripper", None)
    if gripper is None:  # made once per scene, parked out of view, so states can be saved and restored
        gripper = scene.gripper = Gripper(c)
    saved = pb.saveState(physicsClientId=c)
    hands = {b.body for b in scene.of_kind("hand")}
    others = [b.body for b in scene.bodies if b.kind != "hand"]
    start = {b: np.array(pb.getBasePositionAndOrientation(b, physicsClientId=c)[0]) for b in others}
    peak = {b: 0.0 for b in others}
    peak_before_hold = {b: 0.0 for b in others}
    contacts: list[dict[str, Any]] = []
    opening = float(np.clip(grasp.opening_m + 0.01, 0.01, MAX_OPENING_M))
    tip = np.array([grasp.x, grasp.y, grasp.z])
    high = tip + np.array([0, 0, settings.approach_m])
    gripper.reset(high, grasp.yaw, opening)

    def step(phase: str, n: int, target: np.ndarray | None = None, start_tip: np.ndarray | None = None) -> None:
        for i in range(n):
            if target is not None and start_tip is not None:
                gripper.move(start_tip + (target - start_tip) * (i + 1) / n, grasp.yaw)
            pb.stepSimulation(physicsClientId=c)
            for b in others:
                speed = float(np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=c)[0]))
                if speed > peak[b]:
                    peak[b] = speed
                if phase in ("descend", "close") and speed > peak_before_hold[b]:
                    peak_before_hold[b] = speed
            if hands and i % 2 == 0:
                for hand in hands:
                    for cp in pb.getContactPoints(gripper.body, hand, physicsClientId=c):
                        contacts.append({"phase": phase, "hand_body": hand, "gripper_link": int(cp[3]),
                                         "position_m": [round(v, 4) for v in cp[5]]})

    descend_steps = max(1, int(settings.approach_m / settings.descend_mps / TIME_STEP_S))
    step("descend", descend_steps, tip, high)
    gripper.set_fingers(0.0, settings.finger_force_n, velocity=settings.close_mps)
    step("close", int(settings.close_s / TIME_STEP_S))
    lifted = tip + np.array([0, 0, settings.lift_m])
    step("lift", max(1, int(settings.lift_m / settings.lift_mps / TIME_STEP_S)), lifted, tip)
    step("hold", int(settings.hold_s / TIME_STEP_S))

    held = _held_body(gripper, others, start, settings.success_lift_m, c)
    outcome = GraspOutcome(
        success=held is not None, held_body=held, hand_collision=bool(contacts), hand_contacts=contacts[:20],
        peak_speed_mps={b: v for b, v in peak.items() if b != held},
        displacement_m={b: float(np.linalg.norm(np.array(pb.getBasePositionAndOrientation(b, physicsClientId=c)[0])
                                                - start[b])) for b in others if b != held},
        held_peak_speed_before_hold_mps=peak_before_hold.get(held, 0.0) if held is not None else 0.0)
    outcome.max_other_speed_mps = max(outcome.peak_speed_mps.values(), default=0.0)
    outcome.ejected = sorted(b for b, v in outcome.peak_speed_mps.items() if v > settings.ejection_speed_mps)
    if not keep_state:
        pb.restoreState(saved, physicsClientId=c)
        gripper.park()
    pb.removeState(saved, physicsClientId=c)
    return outcome


def _held_body(gripper: Gripper, bodies: list[int], start: dict[int, np.ndarray], lift_m: float,
               client: int) -> int | None:
    for b in bodies:
        touching = {cp[3] for cp in pb.getContactPoints(gripper.body, b, physicsClientId=client)}
        z = pb.getBasePositionAndOrientation(b, physicsClientId=client)[0][2]
        if {0, 1} <= touching and z - start[b][2] > lift_m:
            return b
    return None
