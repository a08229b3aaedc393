"""The rectangle metric (Jiang et al. 2011) as skumra/robotic-grasping computes it.

A predicted grasp is correct when, for at least one ground-truth rectangle, the angle
difference (modulo π) is at most 30° and the IoU of the two rectangles, rasterised on the
pixel grid the way ``skimage.draw.polygon`` does, exceeds 0.25.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

IOU_THRESHOLD = 0.25
ANGLE_THRESHOLD_RAD = np.pi / 6


def rectangle_angle(corners: np.ndarray) -> float:
    """The angle of a rectangle given as 4×2 (row, col) corners, in (-π/2, π/2]."""
    dx = corners[1, 1] - corners[0, 1]
    dy = corners[1, 0] - corners[0, 0]
    return float((np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2)


def polygon_pixels(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels inside a polygon, as ``skimage.draw.polygon(rows, cols)`` gives them
    (crossing-number test at pixel centres, bounding box clipped at 0)."""
    rows = np.asarray(rows, dtype=np.float64)
    cols = np.asarray(cols, dtype=np.float64)
    minr, maxr = int(max(0, rows.min())), int(np.ceil(rows.max()))
    minc, maxc = int(max(0, cols.min())), int(np.ceil(cols.max()))
    if maxr < minr or maxc < minc:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    r, c = np.meshgrid(np.arange(minr, maxr + 1, dtype=np.float64),
                       np.arange(minc, maxc + 1, dtype=np.float64), indexing="ij")
    inside = np.zeros(r.shape, dtype=bool)
    n = len(rows)
    j = n - 1
    for i in range(n):
        yi, yj, xi, xj = rows[i], rows[j], cols[i], cols[j]
        crosses = ((yi <= r) & (r < yj)) | ((yj <= r) & (r < yi))
        if yj != yi:
            crosses &= c < (xj - xi) * (r - yi) / (yj - yi) + xi
        else:
            crosses[:] = False
        inside ^= crosses
        j = i
    rr, cc = np.nonzero(inside)
    return (rr + minr).astype(np.intp), (cc + minc).astype(np.intp)


def rectangle_iou(a: np.ndarray, b: np.ndarray, angle_threshold: float = ANGLE_THRESHOLD_RAD) -> float:
    """IoU of two 4×2 (row, col) rectangles; 0 when their angles differ by more than the threshold."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if abs((rectangle_angle(a) - rectangle_angle(b) + np.pi / 2) % np.pi - np.pi / 2) > angle_threshold:
        return 0.0
    rr1, cc1 = polygon_pixels(a[:, 0], a[:, 1])
    rr2, cc2 = polygon_pixels(b[:, 0], b[:, 1])
    if len(rr1) + len(rr2) == 0:
        return 0.0
    if len(rr1) == 0 or len(rr2) == 0:
        return 0.0
    width = int(max(cc1.max(), cc2.max())) + 1
    set1 = rr1.astype(np.int64) * width + cc1
    set2 = rr2.astype(np.int64) * width + cc2
    inter = np.intersect1d(set1, set2, assume_unique=True).size
    union = set1.size + set2.size - inter
    return float(inter / union) if union else 0.0


def max_iou(predicted: np.ndarray, ground_truth: Iterable[np.ndarray]) -> float:
    """The best IoU of one predicted rectangle against any ground-truth rectangle."""
    return max((rectangle_iou(predicted, gt) for gt in ground_truth), default=0.0)


def grasp_correct(predicted: np.ndarray, ground_truth: Iterable[np.ndarray],
                  iou_threshold: float = IOU_THRESHOLD) -> bool:
    """The rectangle metric: IoU above 0.25 and angle within 30° for some ground truth."""
    return max_iou(predicted, ground_truth) > iou_threshold
