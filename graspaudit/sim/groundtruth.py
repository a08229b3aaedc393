"""Ground-truth grasp rectangles for simulated scenes: antipodal grasps from instance masks and depth.

For each visible object, candidate jaw lines through points on its principal axis, every 15°:
the chord of the mask along the line gives the contacts; a candidate is kept when both
contacts are antipodal (the mask's edge normal within 25° of the closing direction), the
opening (chord plus clearance) fits the gripper, and the jaws can land beside the object
(the depth under both jaw footprints lies at least ``descend_m`` below the object's top).
"""

from __future__ import annotations

import cv2
import numpy as np

from graspaudit.grasp import rectangle_corners
from graspaudit.observation import Intrinsics

ANGLES = np.radians(np.arange(0, 180, 15))
MAX_OPENING_M = 0.085
CLEARANCE_M = 0.008
JAW_HALF_M = 0.01
DESCEND_M = 0.012
NORMAL_TOLERANCE = np.radians(25)
MIN_AREA_PX = 40


def antipodal_rectangles(instances: np.ndarray, depth_m: np.ndarray, ids: list[int],
                         intrinsics: Intrinsics) -> dict[int, list[np.ndarray]]:
    """Grasp rectangles (4×2 (row, col) corners) per instance id."""
    out: dict[int, list[np.ndarray]] = {}
    for inst in ids:
        mask = instances == inst
        if mask.sum() < MIN_AREA_PX:
            continue
        rects = _object_rectangles(mask, instances, depth_m, intrinsics)
        if rects:
            out[int(inst)] = rects
    return out


def _object_rectangles(mask: np.ndarray, instances: np.ndarray, depth_m: np.ndarray,
                       k: Intrinsics) -> list[np.ndarray]:
    rows, cols = np.nonzero(mask)
    top_m = float(np.percentile(depth_m[mask], 10))
    px_per_m = k.fx / max(top_m, 1e-3)
    smooth = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.5)
    grad_r = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)
    grad_c = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3)
    centre = np.array([rows.mean(), cols.mean()])
    cov = np.cov(np.stack([rows, cols]))
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, 1]
    spread = np.sqrt(max(evals[1], 1e-6))
    rects = []
    h, w = mask.shape
    for t in (-1.0, 0.0, 1.0):
        p = centre + major * t * spread
        r0, c0 = int(round(p[0])), int(round(p[1]))
        if not (0 <= r0 < h and 0 <= c0 < w and mask[r0, c0]):
            continue
        for theta in ANGLES:
            u = np.array([-np.sin(theta), np.cos(theta)])  # (row, col) step along the jaw line
            a = _march(mask, p, u)
            b = _march(mask, p, -u)
            if a is None or b is None:
                continue
            chord = a + b
            mid = p + u * (a - b) / 2
            opening = chord + 2 * CLEARANCE_M * px_per_m
            if opening > MAX_OPENING_M * px_per_m or chord < 3:
                continue
            if not (_antipodal(grad_r, grad_c, p + u * a, u) and _antipodal(grad_r, grad_c, p - u * b, -u)):
                continue
            if not _jaws_land(depth_m, mid, u, opening / 2, JAW_HALF_M * px_per_m, top_m):
                continue
            angle = float((theta + np.pi / 2) % np.pi - np.pi / 2)
            rects.append(rectangle_corners(mid[0], mid[1], angle, opening, opening / 2))
    return rects


def _march(mask: np.ndarray, start: np.ndarray, step: np.ndarray, limit: int = 400) -> float | None:
    """Distance (px) from ``start`` along ``step`` to the last pixel inside the mask."""
    h, w = mask.shape
    for i in range(1, limit):
        r, c = int(round(start[0] + step[0] * i)), int(round(start[1] + step[1] * i))
        if not (0 <= r < h and 0 <= c < w):
            return None  # the object runs off the image: not a grasp we can judge
        if not mask[r, c]:
            return i - 0.5
    return None


def _antipodal(grad_r: np.ndarray, grad_c: np.ndarray, point: np.ndarray, outward: np.ndarray) -> bool:
    h, w = grad_r.shape
    r, c = int(np.clip(round(point[0]), 0, h - 1)), int(np.clip(round(point[1]), 0, w - 1))
    g = -np.array([grad_r[r, c], grad_c[r, c]])  # the mask falls off outwards: -gradient points out
    norm = np.linalg.norm(g)
    if norm < 1e-4:
        return False
    return float(np.arccos(np.clip(np.dot(g / norm, outward), -1, 1))) <= NORMAL_TOLERANCE


def _jaws_land(depth_m: np.ndarray, mid: np.ndarray, u: np.ndarray, half_opening: float, jaw_half: float,
               top_m: float) -> bool:
    h, w = depth_m.shape
    across = np.array([u[1], -u[0]])
    for side in (1.0, -1.0):
        centre = mid + side * u * half_opening
        for s in np.linspace(-jaw_half, jaw_half, 5):
            for extra in (0.0, 2.0):
                q = centre + across * s + side * u * extra
                r, c = int(round(q[0])), int(round(q[1]))
                if not (0 <= r < h and 0 <= c < w):
                    return False
                if depth_m[r, c] < top_m + DESCEND_M:
                    return False
    return True
