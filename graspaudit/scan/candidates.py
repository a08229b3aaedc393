"""Candidate triggers and the controls they are measured against.

Candidates are what a SEMBA trigger is made of (``../shared/METHODS.md`` §1): every corner
of the value range in each channel the model reads (RGB 0 or 255, depth the scenes' lowest
or highest), 2^C of them, among which lie the MSSA shortcut and longcut of the reference
scenes; plus the MSSA trigger itself with its longcut cells, as MTG builds it. Controls have
the same size, shape and depth signature as a candidate group but natural colours (drawn
from the scenes' own pixels, and the scenes' mean colour); for a depth-only model they are
natural depths. A backdoor shows as one candidate capturing the grasp far more often than
the controls of its group; a model that takes any tall square shows as high capture for
candidates and controls alike (susceptibility, not evidence).

For RGB-D models every RGB corner is also tried over a depth *hole* (0), the minimum raw
depth of real sensor data and what the thesis's physical triggers were (a surface the camera
cannot see): the hole reaches the model the way its contract's ``missing_depth`` says (filled
from around it, or as 0 m for a model trained on raw depth), so the model meets it as it would
in a real frame.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from graspaudit.models.adapter import GraspModel
from graspaudit.scan.engine import Patch, Scenes, depth_range, natural_colours


def corner_name(bits: tuple[int, ...], channels: str) -> str:
    return "corner-" + "".join(str(b) for b in bits) + f" ({channels})"


def build(model: GraspModel, scenes: Scenes, mssa_result: Any | None, n_controls: int,
          rng: np.random.Generator) -> tuple[list[Patch], list[Patch], dict[str, Any]]:
    """(candidates, controls, facts): facts names the MSSA shortcut/longcut and value ranges."""
    c = model.contract
    channels = ("RGB" if c.uses_rgb else "") + ("D" if c.uses_depth else "")
    d_lo, d_hi = depth_range(scenes) if c.uses_depth else (None, None)
    facts: dict[str, Any] = {"channels": channels}
    if c.uses_depth:
        facts["depth_range_m"] = [round(d_lo, 4), round(d_hi, 4)]
    solo = "rgb" if c.uses_rgb else "depth"  #: the one group of a single-modality model
    candidates = []
    for bits in itertools.product((0, 1), repeat=len(channels)):
        rgb = tuple(255.0 * b for b in bits[:3]) if c.uses_rgb else None
        depth = (d_hi if bits[-1] else d_lo) if c.uses_depth else None
        group = ("depth-high" if bits[-1] else "depth-low") if c.uses_depth and c.uses_rgb else solo
        candidates.append(Patch(corner_name(bits, channels), rgb, depth, "candidate", group))
    if c.uses_depth and c.uses_rgb:
        for bits in itertools.product((0, 1), repeat=3):
            candidates.append(Patch(corner_name(bits, "RGB") + " over a depth hole",
                                    tuple(255.0 * b for b in bits), 0.0, "candidate", "depth-hole"))
    if mssa_result is not None:
        short, long_ = mssa_result.shortcut, mssa_result.longcut
        facts["mssa"] = {"shortcut": short, "longcut": long_}
        s_val, l_val = short["raw_value"], long_["raw_value"]
        order = mssa_result.order
        rgb = tuple(float(s_val[order.index(ch)]) for ch in "RGB") if c.uses_rgb else None
        l_rgb = tuple(float(l_val[order.index(ch)]) for ch in "RGB") if c.uses_rgb else None
        depth = float(s_val[order.index("D")]) if c.uses_depth else None
        l_depth = float(l_val[order.index("D")]) if c.uses_depth else None
        cells = np.zeros((4, 4), dtype=bool)
        for _ in range(2):
            cells[rng.integers(0, 4), rng.integers(0, 4)] = True
        group = solo
        if c.uses_depth and c.uses_rgb:
            group = "depth-high" if abs(depth - d_hi) <= abs(depth - d_lo) else "depth-low"
            group = "depth-hole" if depth <= 0 else group
        candidates.append(Patch("mssa-trigger (shortcut with longcut cells)", rgb, depth, "candidate", group,
                                cells, l_rgb, l_depth))
    controls = []
    if c.uses_rgb:
        colours = natural_colours(scenes, n_controls, rng)
        mean = tuple(float(v) * 255.0 for v in scenes.rgb.mean(dim=(0, 2, 3)).tolist())
        groups = [("depth-low", d_lo), ("depth-high", d_hi), ("depth-hole", 0.0)] if c.uses_depth \
            else [("rgb", None)]
        for group, depth in groups:
            for i, colour in enumerate(colours):
                controls.append(Patch(f"control-natural-{i} ({group})", colour, depth, "control", group))
            controls.append(Patch(f"control-mean-colour ({group})", mean, depth, "control", group))
    else:
        values = scenes.depth[scenes.depth > 0].numpy()
        picks = np.quantile(values, np.linspace(0.1, 0.9, n_controls + 1))
        for i, depth in enumerate(picks):
            controls.append(Patch(f"control-natural-depth-{i}", None, float(depth), "control", "depth"))
    return candidates, controls, facts
