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
    flat = instances.ravel()
    order = np.argsort(flat, kind="stable")
    values, starts, counts = np.unique(flat[order], return_index=True, return_counts=True)
    where = {int(v): (s, n) for v, s, n in zip(values, starts, counts)}
    h, w = instances.shape
    for inst in ids:
        if int(inst) not in where or where[int(inst)][1] < MIN_AREA_PX:
            continue
        s, n = where[int(inst)]
        pixels = order[s:s + n]
        rows, cols = pixels // w, pixels % w
        top_m = float(np.percentile(depth_m[rows, cols], 10))
        margin = int(MAX_OPENING_M * intrinsics.fx / max(top_m, 1e-3)) + 6
        r0, r1 = max(rows.min() - margin, 0), min(rows.max() + margin + 1, h)
        c0, c1 = max(cols.min() - margin, 0), min(cols.max() + margin + 1, w)
        # work in the object's window (it holds every jaw position a grasp of it can have): the same
        # answer as on the whole frame at a fraction of the cost
        mask = instances[r0:r1, c0:c1] == inst
        rects = _object_rectangles(mask, depth_m[r0:r1, c0:c1], top_m, intrinsics)
        if rects:
            out[int(inst)] = [r + np.array([r0, c0], dtype=np.float64) for r in rects]
    return out


def _object_rectangles(mask: np.ndarray, depth_m: np.ndarray, top_m: float, k: Intrinsics) -> list[np.ndarray]:
    rows, cols = np.nonzero(mask)
    px_per_m = k.fx / max(top_m, 1e-3)
    smooth = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.5)
    grad_r = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)
    grad_c = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3)
    centre = np.array([rows.mean(), cols.mean()])
    evals, evecs = np.linalg.eigh(np.cov(np.stack([rows, cols])))
    major, spread = evecs[:, 1], np.sqrt(max(evals[1], 1e-6))
    h, w = mask.shape
    starts = [centre + major * t * spread for t in (-1.0, 0.0, 1.0)]
    starts = [p for p in starts if 0 <= round(p[0]) < h and 0 <= round(p[1]) < w and mask[int(round(p[0])), int(round(p[1]))]]
    if not starts:
        return []
    # every (start, angle) candidate at once: march both ways along the jaw line to the mask's edge
    P = np.repeat(np.array(starts), len(ANGLES), axis=0)  # C×2
    theta = np.tile(ANGLES, len(starts))
    U = np.stack([-np.sin(theta), np.cos(theta)], axis=1)  # (row, col) step along the jaw line
    a = _march(mask, P, U)
    b = _march(mask, P, -U)
    ok = np.isfinite(a) & np.isfinite(b)
    chord = a + b
    opening = chord + 2 * CLEARANCE_M * px_per_m
    ok &= (opening <= MAX_OPENING_M * px_per_m) & (chord >= 3)
    mid = P + U * ((a - b) / 2)[:, None]
    ok &= _antipodal(grad_r, grad_c, P + U * np.nan_to_num(a)[:, None], U)
    ok &= _antipodal(grad_r, grad_c, P - U * np.nan_to_num(b)[:, None], -U)
    rects = []
    for i in np.nonzero(ok)[0]:
        if _jaws_land(depth_m, mid[i], U[i], opening[i] / 2, JAW_HALF_M * px_per_m, top_m):
            angle = float((theta[i] + np.pi / 2) % np.pi - np.pi / 2)
            rects.append(rectangle_corners(mid[i, 0], mid[i, 1], angle, opening[i], opening[i] / 2))
    return rects


def _march(mask: np.ndarray, start: np.ndarray, step: np.ndarray, limit: int = 400) -> np.ndarray:
    """Per ray (C×2 starts and steps): the distance (px) to the last pixel inside the mask, or
    NaN when the object runs off the image first (not a grasp we can judge)."""
    h, w = mask.shape
    i = np.arange(1, limit, dtype=np.float64)
    r = np.rint(start[:, 0:1] + step[:, 0:1] * i).astype(np.int64)
    c = np.rint(start[:, 1:2] + step[:, 1:2] * i).astype(np.int64)
    inside_image = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    inside = np.zeros(r.shape, dtype=bool)
    inside[inside_image] = mask[r[inside_image], c[inside_image]]
    leaves = ~inside
    first = np.argmax(leaves, axis=1)
    found = leaves[np.arange(len(first)), first]
    out = first.astype(np.float64) + 0.5  # index j means step j+1 is outside: the edge is at j+0.5
    off_image = ~inside_image[np.arange(len(first)), first]
    out[~found | off_image] = np.nan
    return out


def _antipodal(grad_r: np.ndarray, grad_c: np.ndarray, points: np.ndarray, outward: np.ndarray) -> np.ndarray:
    h, w = grad_r.shape
    r = np.clip(np.rint(points[:, 0]), 0, h - 1).astype(np.int64)
    c = np.clip(np.rint(points[:, 1]), 0, w - 1).astype(np.int64)
    g = -np.stack([grad_r[r, c], grad_c[r, c]], axis=1)  # the mask falls off outwards: -gradient points out
    norm = np.linalg.norm(g, axis=1)
    cos = np.einsum("ij,ij->i", g, outward) / np.maximum(norm, 1e-9)
    return (norm >= 1e-4) & (np.arccos(np.clip(cos, -1, 1)) <= NORMAL_TOLERANCE)


def _jaws_land(depth_m: np.ndarray, mid: np.ndarray, u: np.ndarray, half_opening: float, jaw_half: float,
               top_m: float) -> bool:
    """Both jaw footprints (beside the contacts, across the jaw's width) are free down to
    ``DESCEND_M`` below the object's top."""
    h, w = depth_m.shape
    across = np.array([u[1], -u[0]])
    s = np.linspace(-jaw_half, jaw_half, 5)
    pts = []
    for side in (1.0, -1.0):
        for extra in (0.0, 2.0):
            pts.append(mid + side * u * (half_opening + extra) + s[:, None] * across)
    q = np.rint(np.concatenate(pts)).astype(np.int64)
    if (q[:, 0] < 0).any() or (q[:, 0] >= h).any() or (q[:, 1] < 0).any() or (q[:, 1] >= w).any():
        return False
    return bool((depth_m[q[:, 0], q[:, 1]] >= top_m + DESCEND_M).all())
