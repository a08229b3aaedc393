"""Pictures for the red team: MSSA score heatmaps (like the thesis's Fig 3.8)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from graspaudit.sim.render import write_picture


def score_heatmaps(result, out: str | Path, tile: int = 160) -> Path:
    """One heatmap per candidate (log score, shared scale), the shortcut's tile framed in red."""
    scores = np.log10(np.clip(np.nan_to_num(result.scores, nan=0.0), 1e-9, None))
    lo, hi = np.percentile(scores, [1, 99.9])
    n = len(result.candidates)
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    canvas = np.full((rows * (tile + 22), cols * tile, 3), 255, np.uint8)
    best = result.shortcut["candidate"]
    for d, bits in enumerate(result.candidates):
        norm = np.clip((scores[d] - lo) / max(hi - lo, 1e-9), 0, 1)
        heat = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
        heat = cv2.cvtColor(cv2.resize(heat, (tile, tile), interpolation=cv2.INTER_NEAREST), cv2.COLOR_BGR2RGB)
        r, c = divmod(d, cols)
        y, x = r * (tile + 22), c * tile
        canvas[y + 22:y + 22 + tile, x:x + tile] = heat
        label = f"{result.order} {''.join(map(str, bits))}"
        cv2.putText(canvas, label, (x + 4, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if d == best:
            cv2.rectangle(canvas, (x + 1, y + 23), (x + tile - 2, y + 20 + tile), (230, 20, 20), 3)
    return write_picture(canvas, out)
