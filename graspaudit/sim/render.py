"""Pictures of observations: RGB, depth and masks side by side (``graspaudit scene render``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.observation import Observation


def depth_picture(depth_m: np.ndarray) -> np.ndarray:
    """Depth as a colour map (near = warm), holes black."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    lo, hi = (np.percentile(depth_m[valid], [1, 99.5]) if valid.any() else (0.0, 1.0))
    scaled = np.clip((hi - depth_m) / max(hi - lo, 1e-6), 0, 1)
    picture = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    picture[~valid] = 0
    return cv2.cvtColor(picture, cv2.COLOR_BGR2RGB)


def mask_picture(observation: Observation) -> np.ndarray:
    """Instances in distinct colours, the hand in white, triggers in red."""
    instances = observation.masks.get("instances")
    h, w = observation.depth_m.shape if observation.depth_m is not None else observation.rgb.shape[:2]
    picture = np.zeros((h, w, 3), np.uint8)
    if instances is not None:
        ids = np.unique(instances)
        palette = np.random.default_rng(0).integers(60, 230, size=(int(ids.max()) + 1, 3)).astype(np.uint8)
        picture = np.where(instances[..., None] > 0, palette[instances], picture)
    if "hand" in observation.masks:
        picture[observation.masks["hand"]] = (255, 255, 255)
    if "trigger" in observation.masks:
        picture[observation.masks["trigger"]] = (230, 20, 20)
    return picture


def scene_picture(observation: Observation, rectangles: bool = True) -> np.ndarray:
    rgb = observation.rgb.copy()
    if rectangles:
        for corners in observation.ground_truth.get("grasp_rectangles", []):
            cv2.polylines(rgb, [np.round(corners[:, ::-1]).astype(np.int32)], True, (255, 40, 40), 1)
    panels = [rgb, depth_picture(observation.depth_m), mask_picture(observation)]
    gap = np.full((rgb.shape[0], 6, 3), 255, np.uint8)
    return np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)


def write_picture(picture: np.ndarray, out: str | Path) -> Path:
    out = Path(out)
    if not out.parent.exists():
        raise BadInputError(f"cannot write {out}: folder {out.parent} does not exist")
    if not cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise BadInputError(f"cannot write {out}", hint="give a path ending in .png")
    return out
