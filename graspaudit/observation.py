"""An RGB-D observation: what every scene source yields and every audit reads."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from graspaudit.errors import BadInputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def check_intrinsics(k: Intrinsics, where: str) -> None:
    """Refuse intrinsics no pinhole camera has: focal lengths not finite and positive, or a
    principal point not finite (they would put every 3-D point at infinity or nowhere)."""
    for name in ("fx", "fy"):
        value = getattr(k, name)
        if not (math.isfinite(value) and value > 0):
            raise BadInputError(f"{where}: its focal length {name} = {value!r} is not a finite positive number",
                                hint="the camera's calibration (CameraInfo K) is damaged; recalibrate or re-record")
    for name in ("cx", "cy"):
        value = getattr(k, name)
        if not math.isfinite(value):
            raise BadInputError(f"{where}: its principal point {name} = {value!r} is not finite",
                                hint="the camera's calibration (CameraInfo K) is damaged; recalibrate or re-record")


@dataclass
class Observation:
    """One RGB-D frame.

    ``rgb`` is uint8 H×W×3; ``depth_m`` float32 metres, H×W, with missing depth as NaN or 0
    (both are treated as holes); ``T_world_camera`` a 4×4 pose; ``masks`` optional per-pixel
    masks by name (``instances`` int32 ids, ``hand`` and ``trigger`` bool); ``ground_truth``
    what is known (e.g. ``grasp_rectangles``: a list of 4×2 (row, col) corner arrays).
    """

    rgb: np.ndarray | None
    depth_m: np.ndarray | None
    intrinsics: Intrinsics | None = None
    T_world_camera: np.ndarray | None = None
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    ground_truth: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SceneSource:
    """A registered scene source: ``open(spec) -> Iterable[Observation]`` (a sequence where it can
    be indexed, so that a choice reads only the chosen frames). ``claims(path) -> bool``: whether
    it reads that existing file or folder, by its content where it can (None: it is reached by
    name only, ``NAME:PATH``). ``generates``: it makes scenes from ``spec["count"]`` and
    ``spec["seed"]`` (scene i from seed + i) rather than reading frames. ``options``: the keys
    a user may add to the spec, as ``NAME:PATH?key=value&...`` or a command's flags (the MCAP
    source's topics); their values reach ``open`` as text. See :mod:`graspaudit.scenes`."""

    name: str
    description: str
    open: Any
    plugin: str = "graspaudit"
    claims: Any = None
    generates: bool = False
    options: tuple[str, ...] = ()
