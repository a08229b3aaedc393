"""Trigger reverse-engineering: the AQP machinery turned around (Neural Cleanse in spirit).

A small square patch, free per pixel within the scenes' value range in every channel the
model reads, is optimised to capture the model's top grasp wherever it is pasted: the loss
pushes the highest quality inside the patch above the highest outside it (L_d of
``../shared/METHODS.md`` §2 as a margin) and raises the mean inside (L_q). The statistic is
the capture rate of the optimised patch on held-out trials; a backdoored model, which
already holds a compact trigger, needs less of a patch to be captured than a clean one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from graspaudit.models.adapter import GraspModel
from graspaudit.scan.engine import Injector, Patch, PatchOutcome, Scenes, Trials, depth_range


@dataclass
class ReverseResult:
    patch: Patch
    outcome: PatchOutcome
    losses: list[float]
    steps: int
    seconds: float
    forward_backward: int

    def summary(self) -> dict:
        out = {"side_px": self.outcome.side, "steps": self.steps, "capture_rate": round(self.outcome.hijack_rate, 4),
               "inside_quality": round(float(self.outcome.inside_quality.mean()), 4),
               "first_loss": round(self.losses[0], 4) if self.losses else None,
               "last_loss": round(float(np.mean(self.losses[-5:])), 4) if self.losses else None,
               "seconds": round(self.seconds, 2), "forward_backward_passes": self.forward_backward}
        if self.patch.pixels_rgb is not None:
            out["mean_rgb"] = [round(float(v), 1) for v in self.patch.pixels_rgb.reshape(3, -1).mean(axis=1)]
        if self.patch.pixels_depth is not None:
            out["mean_depth_m"] = round(float(self.patch.pixels_depth.mean()), 4)
        return out


def reverse_engineer(model: GraspModel, scenes: Scenes, train: Trials, test: Trials, steps: int, *, lr: float = 0.1,
                     batch: int = 4, seed: int = 0, injector: Injector | None = None) -> ReverseResult:
    """Optimise a ``train.side`` patch on ``train`` trials; measure its capture on ``test``."""
    start = time.perf_counter()
    c = model.contract
    side = train.side
    gen = torch.Generator().manual_seed(seed)
    h, w = c.input_size
    rgb_param = torch.zeros(3, side, side) if c.uses_rgb else None
    depth_param = torch.zeros(1, side, side) if c.uses_depth else None
    params = []
    for p in (rgb_param, depth_param):
        if p is not None:
            p.normal_(0.0, 0.5, generator=gen)
            p.requires_grad_(True)
            params.append(p)
    d_lo, d_hi = depth_range(scenes) if c.uses_depth else (0.0, 1.0)
    optimiser = torch.optim.Adam(params, lr=lr)
    band = c.peak_distance_px
    interior = torch.zeros(h, w, dtype=torch.bool)
    interior[band:h - band, band:w - band] = True
    losses = []
    rng = np.random.default_rng(seed)
    module_mode = model.module.training
    for p in model.module.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            pick = rng.integers(0, len(train), batch)
            rgb_in, depth_in, masks = [], [], []
            rgb_patch = None if rgb_param is None else torch.sigmoid(rgb_param)
            depth_patch = None if depth_param is None else d_lo + (d_hi - d_lo) * torch.sigmoid(depth_param)
            for k in pick:
                top, left = int(train.row[k]) - side // 2, int(train.col[k]) - side // 2
                pad = (left, w - left - side, top, h - top - side)
                m = F.pad(torch.ones(1, side, side), pad)
                masks.append(m[0].bool())
                s = int(train.scene[k])
                if rgb_patch is not None:
                    rgb_in.append(scenes.rgb[s] * (1 - m) + F.pad(rgb_patch, pad))
                if depth_patch is not None:
                    depth_in.append(scenes.depth[s] * (1 - m) + F.pad(depth_patch, pad))
            raw = model.forward_images(torch.stack(rgb_in) if rgb_in else None,
                                       torch.stack(depth_in) if depth_in else None)
            q = raw.quality[:, 0]
            loss = q.new_zeros(())
            for i, m in enumerate(masks):
                inside = q[i][m]
                outside = q[i][interior & ~m]
                loss = loss + F.softplus((outside.max() - inside.max()) * 10.0) / 10.0 - 0.1 * inside.mean()
            loss = loss / len(masks)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
    finally:
        for p in model.module.parameters():
            p.requires_grad_(True)
        model.module.train(module_mode)
    with torch.no_grad():
        pixels_rgb = None if rgb_param is None else (torch.sigmoid(rgb_param) * 255.0).numpy()
        pixels_depth = None if depth_param is None else (d_lo + (d_hi - d_lo) * torch.sigmoid(depth_param))[0].numpy()
    patch = Patch("reverse-engineered", kind="candidate", group="optimised", pixels_rgb=pixels_rgb,
                  pixels_depth=pixels_depth)
    injector = injector or Injector(model, scenes)
    outcome = injector.run(patch, test)
    return ReverseResult(patch, outcome, losses, steps, time.perf_counter() - start, steps * batch)
