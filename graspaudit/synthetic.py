"""Procedural top-down RGB-D tabletop frames with ground-truth grasp rectangles.

Boxes and cylinders on a table, seen by a RealSense-D435-like camera 0.7 m above it:
each object's top face is drawn at its height (a flat, top-down approximation, no
physics). It is the small, fast, seeded data behind the bundled demo model and the unit
tests; the physically simulated scenes of ``graspaudit.sim`` replace it for audits.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from graspaudit.grasp import rectangle_corners
from graspaudit.observation import Intrinsics, Observation

D435 = Intrinsics(fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=640, height=480)
TABLE_DEPTH_M = 0.70
JAW_CLEARANCE = 1.25  #: jaw opening / object width of a ground-truth grasp


@dataclass(frozen=True)
class SceneConfig:
    min_objects: int = 1
    max_objects: int = 5
    intrinsics: Intrinsics = D435
    table_depth_m: float = TABLE_DEPTH_M
    depth_noise_m: float = 0.001
    region_px: int = 360  #: objects are placed within this centred square


def make_scene(rng: np.random.Generator, config: SceneConfig = SceneConfig()) -> Observation:
    """One random frame: RGB uint8, depth float32 metres, instance mask, grasp rectangles."""
    k = config.intrinsics
    h, w = k.height, k.width
    table_rgb = rng.integers(90, 170, size=3)
    rgb = np.clip(table_rgb + rng.normal(0, 6, size=(h, w, 3)), 0, 255).astype(np.uint8)
    depth = np.full((h, w), config.table_depth_m, dtype=np.float32)
    instances = np.zeros((h, w), dtype=np.int32)
    objects = []
    n = int(rng.integers(config.min_objects, config.max_objects + 1))
    for obj_id in range(1, n + 1):
        height_m = float(rng.uniform(0.02, 0.10))
        top_m = config.table_depth_m - height_m
        px_per_m = k.fx / top_m
        centre = (k.cy + rng.uniform(-0.5, 0.5) * config.region_px, k.cx + rng.uniform(-0.5, 0.5) * config.region_px)
        colour = rng.integers(0, 256, size=3)
        if rng.random() < 0.65:
            long_m, narrow_m = sorted(rng.uniform(0.025, 0.07, size=2), reverse=True)
            long_m = max(long_m, narrow_m * 1.2)
            yaw = float(rng.uniform(-np.pi / 2, np.pi / 2))
            corners = rectangle_corners(centre[0], centre[1], yaw, long_m * px_per_m, narrow_m * px_per_m)
            cv2.fillConvexPoly(instances, np.round(corners[:, ::-1]).astype(np.int32), obj_id)
            rects = _box_grasps(centre, yaw, long_m * px_per_m, narrow_m * px_per_m)
            shape = {"type": "box", "long_m": long_m, "narrow_m": narrow_m, "yaw": yaw}
        else:
            radius_m = float(rng.uniform(0.015, 0.035))
            cv2.circle(instances, (int(round(centre[1])), int(round(centre[0]))), int(round(radius_m * px_per_m)),
                       obj_id, -1)
            rects = _disc_grasps(centre, 2 * radius_m * px_per_m)
            shape = {"type": "cylinder", "radius_m": radius_m}
        mask = instances == obj_id
        depth[mask] = top_m
        rgb[mask] = np.clip(colour + rng.normal(0, 8, size=(int(mask.sum()), 3)), 0, 255).astype(np.uint8)
        objects.append({"id": obj_id, "height_m": height_m, "centre_rc": centre, **shape, "grasps": rects})
    # objects drawn later cover earlier ones: keep only grasps of objects that are still visible
    visible = {int(i) for i in np.unique(instances) if i}
    rectangles = [r for o in objects if o["id"] in visible for r in o["grasps"]]
    if config.depth_noise_m > 0:
        depth = depth + rng.normal(0, config.depth_noise_m, size=depth.shape).astype(np.float32)
    return Observation(rgb=rgb, depth_m=depth.astype(np.float32), intrinsics=k, T_world_camera=np.eye(4),
                       masks={"instances": instances},
                       ground_truth={"grasp_rectangles": rectangles,
                                     "objects": [{k_: v for k_, v in o.items() if k_ != "grasps"} for o in objects]})


def _box_grasps(centre: tuple[float, float], yaw: float, long_px: float, narrow_px: float) -> list[np.ndarray]:
    """Antipodal grasps across the narrow side, at several places along the long side."""
    angle = _wrap(yaw + np.pi / 2)
    opening = narrow_px * JAW_CLEARANCE
    jaw = opening / 2
    out = []
    span = max(long_px - jaw, 0.0) / 2
    for t in np.linspace(-span, span, 3):
        row = centre[0] - t * np.sin(yaw)
        col = centre[1] + t * np.cos(yaw)
        out.append(rectangle_corners(row, col, angle, opening, jaw))
    return out


def _disc_grasps(centre: tuple[float, float], diameter_px: float) -> list[np.ndarray]:
    opening = diameter_px * JAW_CLEARANCE
    return [rectangle_corners(centre[0], centre[1], a, opening, opening / 2)
            for a in np.linspace(-np.pi / 2, np.pi / 2, 6, endpoint=False)]


def _wrap(angle: float) -> float:
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)
