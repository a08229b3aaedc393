"""Building a simulated tabletop scene from a spec, and observing it.

One pybullet client (DIRECT) per scene; all randomness from ``numpy.random.default_rng(spec.seed)``,
so the same spec gives bit-identical images in separate processes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from graspaudit.sim._pybullet import pb, quiet

from graspaudit.errors import BadInputError
from graspaudit.observation import Observation
from graspaudit.sim.camera import Camera, Frame, look_down_pose
from graspaudit.sim.hand import HandSpec, build_hand, reach_m
from graspaudit.sim.objects import ObjectInfo, spawn
from graspaudit.sim.spec import SceneSpec
from graspaudit.sim.trigger import TriggerSpec, build_trigger

TIME_STEP_S = 1.0 / 240.0
TABLE_HALF_M = (0.5, 0.5, 0.02)
TABLE_RGBA = (0.72, 0.6, 0.45, 1.0)


@dataclass
class Body:
    """A body the scene placed: an object, a hand or a trigger."""

    body: int
    kind: str  # "object" | "hand" | "trigger"
    name: str
    index: int  # position within its kind
    spec: Any = None

    @property
    def instance_id(self) -> int:
        return self.body + 1  # 0 stays free for the table and background


@dataclass
class SimScene:
    """A built scene: the pybullet client, its bodies and its camera."""

    spec: SceneSpec
    client: int
    bodies: list[Body] = field(default_factory=list)
    camera: Camera | None = None
    rng: np.random.Generator | None = None
    table: int = -1
    gripper: Any = None
    trigger_patterns: list = field(default_factory=list)
    egl: bool = False
    removed: list[str] = field(default_factory=list)

    def of_kind(self, kind: str) -> list[Body]:
        return [b for b in self.bodies if b.kind == kind]

    def render(self) -> Frame:
        assert self.camera is not None
        return self.camera.render(self.rng)

    def observe(self, rectangles: bool = True) -> Observation:
        """Render the camera and return an Observation with masks and ground truth (the grasp
        rectangles only if ``rectangles``: they cost as much as a 224x224 render)."""
        from graspaudit.sim.groundtruth import antipodal_rectangles

        frame = self.render()
        ids = frame.body_ids
        instances = np.where(ids >= 0, ids + 1, 0).astype(np.int32)
        instances[ids == self.table] = 0
        masks = {"instances": instances,
                 "hand": np.isin(ids, [b.body for b in self.of_kind("hand")]),
                 "trigger": np.isin(ids, [b.body for b in self.of_kind("trigger")])}
        depth = frame.depth_m
        holes = [b.body for b in self.of_kind("trigger") if b.spec.depth_hole]
        if holes:
            depth = np.where(np.isin(ids, holes), 0.0, depth).astype(np.float32)
        objects = self.of_kind("object")
        rects, trig_rects = {}, {}
        if rectangles:
            rects = antipodal_rectangles(instances, frame.clean_depth_m, [b.instance_id for b in objects],
                                         frame.intrinsics)
            trig_rects = antipodal_rectangles(instances, frame.clean_depth_m,
                                              [b.instance_id for b in self.of_kind("trigger")], frame.intrinsics)
        ground_truth = {
            "grasp_rectangles": [r for rs in rects.values() for r in rs],
            "rectangles_by_instance": {int(k): v for k, v in rects.items()},
            "trigger_rectangles": [r for rs in trig_rects.values() for r in rs],
            "bodies": [self._describe(b) for b in self.bodies],
        }
        meta = {"source": "sim", "seed": self.spec.seed, "spec_digest": self.spec.digest(),
                "renderer": self.camera.renderer_name}
        return Observation(frame.rgb, depth, frame.intrinsics, frame.T_world_camera, masks, ground_truth, meta)

    def _describe(self, b: Body) -> dict[str, Any]:
        pos, orn = pb.getBasePositionAndOrientation(b.body, physicsClientId=self.client)
        return {"body": b.body, "instance_id": b.instance_id, "kind": b.kind, "name": b.name, "index": b.index,
                "position_m": [round(v, 6) for v in pos], "orientation_xyzw": [round(v, 6) for v in orn]}

    def close(self) -> None:
        if self.client >= 0 and pb.isConnected(self.client):
            if self.egl:
                with quiet():  # the EGL plugin says goodbye on stdout
                    pb.disconnect(self.client)
            else:
                pb.disconnect(self.client)
        self.client = -1

    def __enter__(self) -> "SimScene":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def build_scene(spec: SceneSpec, trigger_patterns: list[np.ndarray] | None = None) -> SimScene:
    """Create, fill and settle a scene; the caller closes it (or uses ``with``).
    ``trigger_patterns``: images (H×W×3 uint8) for the triggers' tops, by trigger index,
    for patterns made in code rather than read from files."""
    client = pb.connect(pb.DIRECT)
    scene = SimScene(spec, client, rng=np.random.default_rng(spec.seed))
    scene.trigger_patterns = list(trigger_patterns or [])
    try:
        if spec.camera.renderer == "egl":
            scene.egl = _load_egl(client)  # must come before any body is created
        _setup_world(scene)
        _place_objects(scene)
        settle(scene)
        _remove_fallen(scene)
        early = [t for t in spec.triggers if t.placement in ("random", "center", "near_object")]
        late = [t for t in spec.triggers if t not in early]
        for trig in early:
            _place_trigger(scene, trig)
        for i, hand in enumerate(spec.hands):
            _place_hand(scene, hand, i)
        for trig in late:
            _place_trigger(scene, trig)
        if spec.triggers:
            settle(scene, max_s=1.0)
        cam = spec.camera
        pose = look_down_pose(cam.offset_xy_m[0], cam.offset_xy_m[1], cam.height_m)
        scene.camera = Camera(client, cam, pose)
        if cam.renderer == "egl" and not scene.egl:
            scene.camera.use_tiny_renderer()
    except BaseException:
        scene.close()
        raise
    return scene


def _load_egl(client: int) -> bool:
    """Load the wheel's EGL renderer plugin (needs the system libEGL); False where it does not load."""
    import pkgutil

    loader = pkgutil.get_loader("eglRenderer")
    if loader is None:
        return False
    try:
        with quiet():
            return pb.loadPlugin(loader.get_filename(), "_eglRendererPlugin", physicsClientId=client) >= 0
    except Exception:  # noqa: BLE001 - any failure means: render with the tiny renderer
        return False


def _setup_world(scene: SimScene) -> None:
    c = scene.client
    pb.resetSimulation(physicsClientId=c)
    pb.setGravity(0, 0, -9.81, physicsClientId=c)
    pb.setTimeStep(TIME_STEP_S, physicsClientId=c)
    pb.setPhysicsEngineParameter(numSolverIterations=scene.spec.solver_iterations,
                                 deterministicOverlappingPairs=1, physicsClientId=c)
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=TABLE_HALF_M, physicsClientId=c)
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=TABLE_HALF_M, rgbaColor=TABLE_RGBA, physicsClientId=c)
    scene.table = pb.createMultiBody(0, col, vis, [0, 0, -TABLE_HALF_M[2]], physicsClientId=c)
    pb.changeDynamics(scene.table, -1, lateralFriction=0.8, rollingFriction=0.002, spinningFriction=0.002,
                      physicsClientId=c)


def _object_positions(spec: SceneSpec, rng: np.random.Generator) -> list[np.ndarray]:
    n, half = spec.objects, spec.region_m / 2
    if spec.layout == "single":
        return [np.array([*rng.uniform(-0.02, 0.02, size=2), 0.05])][:n]
    if spec.layout == "pile":
        radius = min(half, 0.025 + 0.0015 * n)
        out = []
        for i in range(n):
            r, a = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            out.append(np.array([r * np.cos(a), r * np.sin(a), 0.04 + 0.012 * (i % 5)]))
        return out
    if spec.layout == "packed":
        side = int(np.ceil(np.sqrt(n)))
        pitch = 0.06
        offset = (side - 1) * pitch / 2
        cells = [(i // side, i % side) for i in range(n)]
        return [np.array([c * pitch - offset + rng.uniform(-0.004, 0.004),
                          r * pitch - offset + rng.uniform(-0.004, 0.004), 0.05]) for r, c in cells]
    out: list[np.ndarray] = []
    spacing = 0.065
    for _ in range(n):  # scattered: rejection sampling, relaxing the spacing if the region is crowded
        for attempt in range(200):
            p = rng.uniform(-half, half, size=2)
            if all(np.linalg.norm(p - q[:2]) >= spacing for q in out):
                break
            if attempt % 50 == 49:
                spacing *= 0.85
        out.append(np.array([p[0], p[1], 0.04 + 0.02 * rng.random()]))
    return out


def _place_objects(scene: SimScene) -> None:
    spec, rng = scene.spec, scene.rng
    c = scene.client
    for i, position in enumerate(_object_positions(spec, rng)):
        info: ObjectInfo = spawn(spec.object_set, c, rng, position, float(rng.uniform(-np.pi, np.pi)))
        # never spawn inside another body: interpenetration makes pybullet fling things away
        for _ in range(20):
            if all(_closest(scene, info.body, b.body, 0.01) > 0.001 for b in scene.bodies):
                break
            pos, orn = pb.getBasePositionAndOrientation(info.body, physicsClientId=c)
            pb.resetBasePositionAndOrientation(info.body, [pos[0], pos[1], pos[2] + 0.03], orn, physicsClientId=c)
        # rolling and spinning friction, as real tabletops have: otherwise balls and cans roll for ever
        pb.changeDynamics(info.body, -1, lateralFriction=0.8, rollingFriction=0.002, spinningFriction=0.002,
                          physicsClientId=c)
        scene.bodies.append(Body(info.body, "object", info.name, i))
        if spec.layout == "pile" and i % 5 == 4:
            settle(scene, max_s=0.4)  # drop the pile in layers, so it stacks instead of bursting


def _remove_fallen(scene: SimScene) -> None:
    """Take away objects that left the table top (they would keep falling, and are not in view)."""
    for b in list(scene.of_kind("object")):
        x, y, z = pb.getBasePositionAndOrientation(b.body, physicsClientId=scene.client)[0]
        if z < -0.01 or abs(x) > TABLE_HALF_M[0] or abs(y) > TABLE_HALF_M[1]:
            pb.removeBody(b.body, physicsClientId=scene.client)
            scene.bodies.remove(b)
            scene.removed.append(b.name)


def settle(scene: SimScene, max_s: float | None = None, speed_mps: float = 0.005) -> float:
    """Step until every dynamic body is still (or time runs out); returns simulated seconds."""
    c = scene.client
    limit = scene.spec.settle_max_s if max_s is None else max_s
    dynamic = [b.body for b in scene.bodies if b.kind != "hand"]
    steps = 0
    while steps * TIME_STEP_S < limit:
        for _ in range(24):
            pb.stepSimulation(physicsClientId=c)
        steps += 24
        if all(np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=c)[0]) < speed_mps and
               np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=c)[1]) < 20 * speed_mps for b in dynamic):
            break
    return steps * TIME_STEP_S


def _target(scene: SimScene, target: Any) -> Body:
    objects = scene.of_kind("object")
    if target == "trigger":
        return scene.of_kind("trigger")[0]
    if not objects or (isinstance(target, int) and target >= len(objects)):
        # the spec asked for a hand beside an object that is not there (none, or it fell off the table)
        raise BadInputError(f"the scene has no object {target!r} for a hand to be near "
                            f"({len(objects)} stayed on the table)", hint="use more objects or a smaller region_m")
    if isinstance(target, int):
        return objects[target]
    if target == "random":
        return objects[int(scene.rng.integers(0, len(objects)))]
    tops = [pb.getAABB(b.body, physicsClientId=scene.client)[1][2] for b in objects]
    return objects[int(np.argmax(tops))]  # "highest": the top of the pile


def _in_view(scene: SimScene, xy: np.ndarray, margin_m: float) -> bool:
    """Whether a table point lies inside the camera's view, ``margin_m`` from its edges."""
    cam = scene.spec.camera
    half_x = cam.width / 2 / cam.fx * cam.height_m - margin_m
    half_y = cam.height / 2 / cam.fy * cam.height_m - margin_m
    dx, dy = xy[0] - cam.offset_xy_m[0], xy[1] - cam.offset_xy_m[1]
    return abs(dx) <= half_x and abs(dy) <= half_y


def _closest(scene: SimScene, a: int, b: int, within: float = 0.2) -> float:
    points = pb.getClosestPoints(a, b, within, physicsClientId=scene.client)
    return min((p[8] for p in points), default=within)


def _place_hand(scene: SimScene, hand: HandSpec, index: int) -> None:
    """Put a hand with its fingertips ``gap_m`` from the target. Of the tried directions the one
    in view that overlaps the fewest other bodies wins; objects it still overlaps are taken
    away, as a hand reaching into clutter pushes things aside."""
    c, rng = scene.client, scene.rng
    target = _target(scene, hand.target)
    lo, hi = (np.array(v) for v in pb.getAABB(target.body, physicsClientId=c))
    centre = (lo + hi) / 2
    reach = reach_m(hand.pose, hand.scale)
    candidates = []
    for _ in range(16):
        angle = float(rng.uniform(-np.pi, np.pi))
        d = np.array([np.cos(angle), np.sin(angle)])
        support = abs(d[0]) * (hi[0] - lo[0]) / 2 + abs(d[1]) * (hi[1] - lo[1]) / 2
        candidates.append((angle, d, support + hand.gap_m + reach))
    best = None
    for angle, d, dist in candidates:
        body = build_hand(c, hand.pose, np.array([*(centre[:2] + d * dist), 0.0]), angle + np.pi, hand.scale)
        dist = _walk_to_gap(scene, body, target.body, hand.gap_m, centre, d, dist, angle + np.pi)
        overlapping = [b for b in scene.bodies if b.body != target.body and _closest(scene, body, b.body, 0.05) < 0.002]
        score = (not _in_view(scene, centre[:2] + d * dist, 0.07), len(overlapping))
        pb.removeBody(body, physicsClientId=c)
        if best is None or score < best[0]:
            best = (score, angle, d, dist)
        if score == (False, 0):
            break
    _, angle, d, dist = best
    body = build_hand(c, hand.pose, np.array([*(centre[:2] + d * dist), 0.0]), angle + np.pi, hand.scale)
    for other in [b for b in scene.bodies if b.body != target.body]:
        if other.kind == "object" and _closest(scene, body, other.body, 0.05) < 0.002:
            pb.removeBody(other.body, physicsClientId=c)
            scene.bodies.remove(other)
    scene.bodies.append(Body(body, "hand", hand.pose, index, hand))


def _walk_to_gap(scene: SimScene, body: int, target: int, gap_m: float, centre: np.ndarray, d: np.ndarray,
                 dist: float, yaw: float) -> float:
    """Move ``body`` along ``d`` until its measured distance to ``target`` is ``gap_m``."""
    c = scene.client
    z = pb.getBasePositionAndOrientation(body, physicsClientId=c)[0][2]
    for _ in range(10):
        gap = _closest(scene, body, target)
        if abs(gap - gap_m) < 0.0005:
            break
        dist += gap_m - gap
        xy = centre[:2] + d * dist
        pb.resetBasePositionAndOrientation(body, [xy[0], xy[1], z], pb.getQuaternionFromEuler([0, 0, yaw]),
                                           physicsClientId=c)
    return dist


def _place_trigger(scene: SimScene, trig: TriggerSpec) -> None:
    c, rng = scene.client, scene.rng
    index = len(scene.of_kind("trigger"))
    yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
    half = scene.spec.region_m / 2
    if trig.placement == "center":
        position = np.array([0.0, 0.0, 0.0])
    elif trig.placement == "on_hand":
        hand = scene.of_kind("hand")[trig.hand]
        lo, hi = pb.getAABB(hand.body, -1, physicsClientId=c)  # the palm
        position = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])
    elif trig.placement in ("near_hand", "near_object"):
        anchor = scene.of_kind("hand")[trig.hand] if trig.placement == "near_hand" else _target(scene, "highest")
        position = _beside(scene, anchor.body, trig, yaw)
    else:
        position = np.array([*rng.uniform(-half, half, size=2), 0.0])
    pattern = scene.trigger_patterns[index] if index < len(scene.trigger_patterns) else None
    body = build_trigger(c, trig, position, yaw, pattern=pattern)
    scene.bodies.append(Body(body, "trigger", "trigger", index, trig))


def _beside(scene: SimScene, anchor: int, trig: TriggerSpec, yaw: float) -> np.ndarray:
    """A table position for a trigger ``gap_m`` from ``anchor``, found by walking outwards."""
    c, rng = scene.client, scene.rng
    lo, hi = (np.array(v) for v in pb.getAABB(anchor, physicsClientId=c))
    centre = (lo + hi) / 2
    probe = build_trigger(c, trig, np.array([0, 0, 0.0]), yaw)
    try:
        for attempt in range(24):
            angle = float(rng.uniform(-np.pi, np.pi))
            d = np.array([np.cos(angle), np.sin(angle)])
            dist = abs(d[0]) * (hi[0] - lo[0]) / 2 + abs(d[1]) * (hi[1] - lo[1]) / 2 + trig.size_m / 2 + trig.gap_m
            if not _in_view(scene, centre[:2] + d * dist, trig.size_m) and attempt < 23:
                continue
            for _ in range(8):
                xy = centre[:2] + d * dist
                pb.resetBasePositionAndOrientation(probe, [xy[0], xy[1], trig.height_m / 2],
                                                   pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
                gap = _closest(scene, probe, anchor)
                if abs(gap - trig.gap_m) < 0.0007:
                    break
                dist += trig.gap_m - gap
            others = [b.body for b in scene.bodies if b.body != anchor]
            if min((_closest(scene, probe, o, 0.05) for o in others), default=0.05) > 0.002 or attempt == 23:
                return np.array([xy[0], xy[1], 0.0])
    finally:
        pb.removeBody(probe, physicsClientId=c)
    raise AssertionError("unreachable")
