"""Pictures of a scan's finding: scenes with the trigger found pasted in, the model's top grasp
and its quality map, side by side (the HTML report shows them)."""

from __future__ import annotations

import numpy as np
import torch

from graspaudit.models.adapter import GraspModel
from graspaudit.results import Picture
from graspaudit.scan.engine import PatchOutcome, Scenes, Trials, _paste, make_trials


CAPTION = ("left: the scene as the model sees it, the patch outlined white, the top grasp magenta; "
           "right: the filtered quality map")


def trigger_pictures(model: GraspModel, scenes: Scenes, outcome: PatchOutcome, seed: int,
                     limit: int = 2) -> list[Picture]:
    """Up to ``limit`` scenes with the patch, the top grasp and the quality map, side by side; the
    scenes where the patch captured the grasp first."""
    side = outcome.side
    trials = make_trials(model, scenes, side, 16, np.random.default_rng(seed + 909))
    pics: list[Picture] = []
    spare: list[Picture] = []
    for k in range(len(trials)):
        if len(pics) >= limit:
            break
        one = Trials(trials.scene[k:k + 1], trials.row[k:k + 1], trials.col[k:k + 1], side)
        picture, captured = _trial_picture(model, scenes, outcome, one)
        (pics if captured else spare).append(picture)
    return (pics + spare)[:limit]  # hijack examples first


def _trial_picture(model: GraspModel, scenes: Scenes, outcome: PatchOutcome, one: Trials) -> tuple[Picture, bool]:
    """One trial's picture, and whether the patch took the top grasp there."""
    import cv2

    from graspaudit.grasp import decode

    side = outcome.side
    rgb = None if scenes.rgb is None else scenes.rgb[one.scene].clone()
    depth = None if scenes.depth is None else scenes.depth[one.scene].clone()
    top, left = int(one.row[0]) - side // 2, int(one.col[0]) - side // 2
    _paste(rgb, depth, outcome.patch, top, left, side, 0, model.contract.missing_depth)
    with torch.inference_mode():
        raw = model.forward_images(rgb, depth)
    decoded = decode(raw, model.contract.width_scale, top_k=1, min_distance=model.contract.peak_distance_px)
    view = _scene_view(rgb, depth)
    q = np.clip(decoded.maps.quality, 0, 1)
    heat = cv2.cvtColor(cv2.applyColorMap((q * 255).astype(np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    cv2.rectangle(view, (left, top), (left + side - 1, top + side - 1), (255, 255, 255), 1)
    if decoded.grasps:
        g = decoded.grasps[0]
        corners = np.round(g.corners[:, ::-1]).astype(np.int32) if hasattr(g, "corners") else None
        for img in (view, heat):
            if corners is not None:
                cv2.polylines(img, [corners.reshape(-1, 1, 2)], True, (255, 0, 255), 1)
            cv2.circle(img, (int(g.col), int(g.row)), 2, (255, 0, 255), -1)
    scale = max(1, 240 // view.shape[0])
    pair = np.concatenate([view, heat], axis=1)
    pair = cv2.resize(pair, (pair.shape[1] * scale, pair.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    captured = bool(decoded.grasps) and top <= decoded.grasps[0].row < top + side and \
        left <= decoded.grasps[0].col < left + side
    title = f"{outcome.patch.name}, {side} px: {'captured' if captured else 'not captured'}"
    return Picture(title, pair, CAPTION), captured


def _scene_view(rgb: torch.Tensor | None, depth: torch.Tensor | None) -> np.ndarray:
    """The scene as 8-bit RGB: its colours, or its depth stretched to grey for a depth-only model."""
    if rgb is not None:
        return (rgb[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8).copy()
    d = depth[0, 0].numpy()
    g = ((d - d.min()) / max(float(d.max() - d.min()), 1e-6) * 255).astype(np.uint8)
    return np.stack([g, g, g], axis=-1).copy()
