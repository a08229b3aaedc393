"""The plain prediction job behind ``graspaudit predict``: JSON and a picture."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.grasp import Prediction
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation


def prediction_dict(model: GraspModel, prediction: Prediction, inputs: dict[str, Any]) -> dict[str, Any]:
    from graspaudit import __version__
    from graspaudit.modelfile import sha256_file

    grasps = []
    for g in prediction.grasps:
        d = g.to_dict()
        d["angle_deg"] = float(np.degrees(g.angle))
        d["corners_rc"] = np.round(g.corners, 4).tolist()
        grasps.append(d)
    return {
        "tool": {"name": "graspaudit", "version": __version__},
        "model": {"name": model.name, "architecture": model.architecture,
                  "sha256": model.source.sha256 if model.source else None,
                  "format": model.source.format if model.source else None,
                  "contract": model.contract.to_dict()},
        "inputs": {k: {"path": str(v), "sha256": sha256_file(Path(v))} for k, v in inputs.items() if v},
        "crop_box": list(prediction.transform.crop_box),
        "grasps": grasps,
        "image_grasps": [g.to_dict() for g in prediction.image_grasps],
    }


def render_prediction(prediction: Prediction, observation: Observation, model: GraspModel, out: Path) -> Path:
    """Side by side: the model's view (RGB or depth) and its quality map, grasps drawn on both."""
    top, left, h, w = prediction.transform.crop_box
    size = model.contract.input_size
    if observation.rgb is not None and model.contract.uses_rgb:
        view = cv2.resize(observation.rgb[top:top + h, left:left + w], (size[1], size[0]))
    else:
        depth = observation.depth_m[top:top + h, left:left + w]
        finite = np.isfinite(depth) & (depth > 0)
        lo, hi = (np.percentile(depth[finite], [1, 99]) if finite.any() else (0.0, 1.0))
        gray = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        view = cv2.cvtColor((255 * (1 - gray)).astype(np.uint8), cv2.COLOR_GRAY2RGB)
        view = cv2.resize(view, (size[1], size[0]))
    q = np.clip(prediction.maps.quality, 0, 1)
    heat = cv2.cvtColor(cv2.applyColorMap((q * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    zoom = max(1, 320 // max(size))  # small inputs are drawn larger, so the grasps stay legible
    panels = []
    for panel in (view, heat):
        panel = cv2.resize(panel, (size[1] * zoom, size[0] * zoom), interpolation=cv2.INTER_NEAREST)
        for rank, g in enumerate(prediction.grasps):
            pts = np.round((g.corners[:, ::-1] + 0.5) * zoom - 0.5).astype(np.int32)  # (x, y) for OpenCV
            colour = (255, 40, 40) if rank == 0 else (255, 200, 0)
            cv2.polylines(panel, [pts], True, colour, 2 if rank == 0 else 1)
            cv2.circle(panel, (int((g.col + 0.5) * zoom), int((g.row + 0.5) * zoom)), 2 + zoom, colour, -1)
        panels.append(panel)
    image = np.concatenate(panels, axis=1)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise BadInputError(f"cannot write {out}: folder {out.parent} does not exist")
    if not cv2.imwrite(str(out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise BadInputError(f"cannot write {out}", hint="give a writable path ending in .png")
    return out
