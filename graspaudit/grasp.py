"""Grasp decoding with the conventions of skumra/robotic-grasping and dougsm/ggcnn.

Angle = atan2(sin 2θ, cos 2θ)/2; width × the contract's scale; Gaussian filtering
(σ 2 on quality and angle, 1 on width, scipy's ``nearest`` mode); peaks as skimage's
``peak_local_max(min_distance=20, threshold_abs=0.2)`` finds them; a grasp is a rotated
rectangle whose length is the jaw opening and whose width is half of it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import cv2
import numpy as np

from graspaudit.imaging import gaussian_filter

if TYPE_CHECKING:
    import torch

    from graspaudit.imaging import FitTransform

PEAK_MIN_DISTANCE_PX = 20
PEAK_THRESHOLD = 0.2


class RawMaps(NamedTuple):
    """The four network outputs, N×1×H×W tensors: quality, cos 2θ, sin 2θ, width (net units)."""

    quality: torch.Tensor
    cos2: torch.Tensor
    sin2: torch.Tensor
    width: torch.Tensor


@dataclass(frozen=True)
class GraspMaps:
    """Post-processed maps (H×W float32): quality, angle (rad), jaw opening (px)."""

    quality: np.ndarray
    angle: np.ndarray
    width_px: np.ndarray


@dataclass(frozen=True)
class Grasp:
    """A 4-DOF grasp as a rotated rectangle, in model-input pixels.

    ``angle`` is the jaw line's angle to the image x-axis (radians, counter-clockwise
    with y up, in (-π/2, π/2]); ``opening_px`` the jaw opening (the rectangle's length);
    ``jaw_px`` the jaw size (its width, half the opening by convention).
    """

    row: int
    col: int
    angle: float
    opening_px: float
    jaw_px: float
    quality: float

    @property
    def corners(self) -> np.ndarray:
        """The rectangle's corners as (row, col), 4×2, in the peer's order."""
        return rectangle_corners(self.row, self.col, self.angle, self.opening_px, self.jaw_px)

    def to_dict(self) -> dict[str, Any]:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else int(v)) for k, v in asdict(self).items()}


def rectangle_corners(row: float, col: float, angle: float, length: float, width: float) -> np.ndarray:
    """Corners of a grasp rectangle, exactly as ``Grasp.as_gr`` in skumra/robotic-grasping."""
    xo, yo = np.cos(angle), np.sin(angle)
    y1, x1 = row + length / 2 * yo, col - length / 2 * xo
    y2, x2 = row - length / 2 * yo, col + length / 2 * xo
    return np.array([
        [y1 - width / 2 * xo, x1 - width / 2 * yo],
        [y2 - width / 2 * xo, x2 - width / 2 * yo],
        [y2 + width / 2 * xo, x2 + width / 2 * yo],
        [y1 + width / 2 * xo, x1 + width / 2 * yo],
    ], dtype=np.float64)


def post_process(quality: np.ndarray, cos2: np.ndarray, sin2: np.ndarray, width: np.ndarray,
                 width_scale: float) -> GraspMaps:
    """Raw H×W network maps to filtered quality, angle and opening maps."""
    angle = (np.arctan2(sin2, cos2) / 2.0).astype(np.float32)
    width_px = (width * width_scale).astype(np.float32)
    return GraspMaps(gaussian_filter(quality.astype(np.float32), 2.0), gaussian_filter(angle, 2.0),
                     gaussian_filter(width_px, 1.0))


def peak_local_max(image: np.ndarray, min_distance: int = PEAK_MIN_DISTANCE_PX,
                   threshold_abs: float | None = PEAK_THRESHOLD, num_peaks: int | None = None) -> np.ndarray:
    """Local maxima as (row, col), strongest first, like skimage's ``peak_local_max``
    with ``exclude_border=True``: a square non-maximum filter of side 2·d+1 (edge pixels
    replicated), no peaks within d of the border, greedy spacing (Chebyshev distance ≥ d)."""
    image = np.asarray(image, dtype=np.float32)
    size = 2 * min_distance + 1
    image_max = cv2.dilate(image, np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)
    mask = image == image_max
    if mask.all():  # a constant image has no peak
        return np.empty((0, 2), dtype=np.int64)
    threshold = image.min() if threshold_abs is None else threshold_abs
    mask &= image > threshold
    d = min_distance
    if d > 0:
        mask[:d], mask[-d:], mask[:, :d], mask[:, -d:] = False, False, False, False
    rows, cols = np.nonzero(mask)
    order = np.argsort(-image[rows, cols], kind="stable")
    coords = np.stack([rows[order], cols[order]], axis=1)
    kept: list[np.ndarray] = []
    for point in coords:
        if all(np.max(np.abs(point - k)) >= d for k in kept):
            kept.append(point)
            if num_peaks is not None and len(kept) >= num_peaks:
                break
    return np.array(kept, dtype=np.int64).reshape(-1, 2)


def detect_grasps(maps: GraspMaps, top_k: int = 1, min_distance: int = PEAK_MIN_DISTANCE_PX,
                  threshold: float = PEAK_THRESHOLD) -> list[Grasp]:
    """The top-k grasps at the quality peaks, as the peer's ``detect_grasps`` finds them."""
    grasps = []
    for row, col in peak_local_max(maps.quality, min_distance, threshold, top_k):
        opening = float(maps.width_px[row, col])
        grasps.append(Grasp(int(row), int(col), float(maps.angle[row, col]), opening, opening / 2,
                            float(maps.quality[row, col])))
    return grasps


@dataclass(frozen=True)
class Decoded:
    """One image's raw maps (numpy), post-processed maps and top grasps."""

    raw: dict[str, np.ndarray]
    maps: GraspMaps
    grasps: list[Grasp]


def decode(raw: RawMaps, width_scale: float, top_k: int = 5, index: int = 0,
           min_distance: int = PEAK_MIN_DISTANCE_PX) -> Decoded:
    """Decode image ``index`` of a batch of raw network outputs."""
    arrays = {name: t[index, 0].detach().cpu().numpy() for name, t in raw._asdict().items()}
    maps = post_process(arrays["quality"], arrays["cos2"], arrays["sin2"], arrays["width"], width_scale)
    return Decoded(arrays, maps, detect_grasps(maps, top_k, min_distance=min_distance))


@dataclass(frozen=True)
class ImageGrasp:
    """A grasp mapped back to camera-image pixels."""

    row: float
    col: float
    angle: float
    opening_px: float
    quality: float

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Prediction:
    """A model's answer for one camera frame: maps and grasps in input and image pixels."""

    decoded: Decoded
    transform: "FitTransform"
    image_grasps: list[ImageGrasp]

    @classmethod
    def from_raw(cls, decoded: Decoded, transform: "FitTransform") -> "Prediction":
        out = []
        for g in decoded.grasps:
            row, col = transform.to_image(g.row, g.col)
            angle, opening = transform.angle_length_to_image(g.angle, g.opening_px)
            out.append(ImageGrasp(row, col, angle, opening, g.quality))
        return cls(decoded, transform, out)

    @property
    def grasps(self) -> list[Grasp]:
        return self.decoded.grasps

    @property
    def maps(self) -> GraspMaps:
        return self.decoded.maps
