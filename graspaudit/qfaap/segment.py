"""Hand masks for QFAAP: the recorded mask where a frame has one, else a segmenter.

The built-in segmenter (``skin``) keeps pixels that are skin-coloured in both HSV and YCrCb
and stand above the table, the table being a plane fitted robustly to the depth image. A
tan table passes the colour test; the height test is what removes it. Objects with
skin-like colours pass both, so the built-in is a baseline for simulated scenes and for
audits of the policies, not a substitute for a learned hand segmenter (the thesis uses a
DeepLab model). Segmenters are registered by name through the plugin hook
``register_segmenters`` as :class:`HandSegmenter` records, the built-ins (``skin``,
``sim-unet``) too (``graspaudit/default_plugins/builtin_segmenters.py``); :data:`SEGMENTERS`
is the read-only view of them by name, and :func:`register_segmenter` adds one from a script.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import cv2
import numpy as np

from graspaudit import plugins
from graspaudit.errors import BadInputError
from graspaudit.observation import Observation

#: a segmenter maps a frame to a bool H×W hand mask in camera-image pixels
Segmenter = Callable[[Observation], np.ndarray]
RECORDED_SOURCES = ("sim", "mcap")
#: names that select where a mask comes from, so no segmenter may take them
MASK_SOURCES = (*RECORDED_SOURCES, "auto", "segmenter")


@dataclass(frozen=True)
class HandSegmenter:
    """A registered hand segmenter: ``segment(observation) -> bool H×W mask`` in camera-image
    pixels, under ``name`` (what ``hand_mask(source=...)`` and scenario files select it by)."""

    name: str
    description: str
    segment: Segmenter
    plugin: str = "graspaudit"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"a hand segmenter needs a name, not {self.name!r}")
        if self.name.lower() in MASK_SOURCES:
            raise ValueError(f"{self.name!r} names a mask source, not a segmenter (taken: {', '.join(MASK_SOURCES)})")
        if not callable(self.segment):
            raise TypeError(f"hand segmenter {self.name!r}: segment must be callable, not "
                            f"{type(self.segment).__name__}")


#: the registered segmenters' callables by name (read-only; every plugin's, the built-ins included)
SEGMENTERS: Mapping[str, Segmenter] = plugins.RegistryView("segmenters", "segment")


@dataclass(frozen=True)
class SkinThresholds:
    """Colour and height limits of the built-in segmenter (OpenCV units: H 0-180, the rest 0-255).

    The box is the usual skin box of the literature (hue up to 25, i.e. 50°, or the red
    wrap-around from 165; Cr 135-165; Cb 85-135) with saturation capped at 150 (~0.6) and Cr
    at 165, which keeps out the saturated orange and red objects of simulated clutter; the
    simulator's hand proxy (RGB 0.87, 0.66, 0.53) renders at hue 11-12, saturation ~100,
    Cr 146-157, Cb 103-113. The tan table is inside the box: the height test removes it.
    """

    hue_max: int = 25
    hue_wrap_min: int = 165
    sat_min: int = 40
    sat_max: int = 150
    val_min: int = 60
    cr_min: int = 135
    cr_max: int = 165
    cb_min: int = 85
    cb_max: int = 135
    min_height_m: float = 0.004  #: above the fitted table plane
    min_area_fraction: float = 0.0005  #: blobs smaller than this share of the image are dropped


def skin_colour(rgb: np.ndarray, t: SkinThresholds = SkinThresholds()) -> np.ndarray:
    """Pixels inside the HSV and YCrCb skin boxes."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    cr, cb = ycc[..., 1], ycc[..., 2]
    hue_ok = (h <= t.hue_max) | (h >= t.hue_wrap_min)
    return (hue_ok & (s >= t.sat_min) & (s <= t.sat_max) & (v >= t.val_min)
            & (cr >= t.cr_min) & (cr <= t.cr_max) & (cb >= t.cb_min) & (cb <= t.cb_max))


def height_above_table(depth_m: np.ndarray, iterations: int = 4, inlier_m: float = 0.004) -> np.ndarray:
    """Height (m) of every pixel above a plane fitted to the depth image: least squares on the
    farther half of the pixels, then refitted on the inliers (the table is the large surface
    farthest from the camera). Missing depth gets height 0."""
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if valid.sum() < 3:
        return np.zeros(depth.shape, np.float32)
    rows, cols = np.nonzero(valid)
    step = max(1, rows.size // 20000)  # a subsample is plenty for three parameters
    rows, cols = rows[::step], cols[::step]
    z = depth[rows, cols]
    design = np.stack([rows, cols, np.ones_like(rows)], axis=1).astype(np.float64)
    keep = z >= np.median(z)
    coef = np.array([0.0, 0.0, float(np.median(z))])
    for _ in range(iterations):
        if keep.sum() < 3:
            break
        coef, *_ = np.linalg.lstsq(design[keep], z[keep], rcond=None)
        keep = np.abs(z - design @ coef) < inlier_m
    rr, cc = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    plane = coef[0] * rr + coef[1] * cc + coef[2]
    return np.where(valid, plane - depth, 0.0).astype(np.float32)


def segment_hands(rgb: np.ndarray, depth_m: np.ndarray | None, thresholds: SkinThresholds = SkinThresholds()
                  ) -> np.ndarray:
    """A bool H×W hand mask: skin-coloured pixels above the table (without depth: colour
    alone), cleaned by an opening and a closing, small blobs dropped."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BadInputError("the hand segmenter needs an RGB uint8 H×W×3 image")
    mask = skin_colour(rgb, thresholds)
    if depth_m is not None:
        mask &= height_above_table(depth_m) > thresholds.min_height_m
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    return drop_small_blobs(mask, thresholds.min_area_fraction)


def drop_small_blobs(mask: np.ndarray, min_area_fraction: float) -> np.ndarray:
    """The mask (bool) without its 8-connected blobs smaller than this share of the image."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(np.asarray(mask, np.uint8), connectivity=8)
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_fraction * labels.size
    return keep[labels]


def skin_segmenter(observation: Observation) -> np.ndarray:
    """The built-in segmenter as a :data:`Segmenter`."""
    if observation.rgb is None:
        raise BadInputError("the skin segmenter needs an RGB image; this frame has none")
    return segment_hands(observation.rgb, observation.depth_m)


def register_segmenter(name: str, fn: Segmenter, *, replace: bool = False, description: str = "") -> Segmenter:
    """Add a hand segmenter under ``name`` from a script or notebook (a package uses the
    ``register_segmenters`` hook); a name already registered is a ``ValueError``, unless it came
    from an earlier ``register_segmenter`` and ``replace=True``. Returns ``fn``."""
    plugins.register_runtime("segmenters", HandSegmenter(name, description or f"{name} (register_segmenter)", fn),
                             replace=replace)
    return fn


def hand_mask(observation: Observation, source: str = "auto", segmenter: str = "skin") -> np.ndarray:
    """The hand mask (bool H×W, camera-image pixels) of a frame.

    ``source``: ``auto`` (the recorded ``masks["hand"]`` where the frame has one, else the
    segmenter), ``sim`` or ``mcap`` (the recorded mask, an error where there is none),
    ``segmenter`` (always the segmenter named by ``segmenter``), or a segmenter's name.
    """
    recorded = observation.masks.get("hand") if observation.masks else None
    if source in RECORDED_SOURCES or (source == "auto" and recorded is not None):
        if recorded is None:
            raise BadInputError(f"the frame has no recorded hand mask (source {source!r})",
                                hint="record one (mask topic 'hand') or use source 'segmenter'")
        return np.asarray(recorded).astype(bool)
    name = segmenter if source in ("auto", "segmenter") else source
    table = plugins.get_registry().segmenters
    if name.lower() not in table:
        raise BadInputError(f"no hand segmenter named {name!r}",
                            hint=f"sources: auto, sim, mcap, segmenter, {', '.join(sorted(table))}")
    mask = np.asarray(table[name.lower()].segment(observation)).astype(bool)
    shape = (observation.rgb if observation.rgb is not None else observation.depth_m).shape[:2]
    if mask.shape != shape:
        raise BadInputError(f"hand segmenter {name!r} returned a {mask.shape} mask for a {shape} frame")
    return mask


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks (1.0 where both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = int((a | b).sum())
    return float((a & b).sum() / union) if union else 1.0
