"""A scenario's planned scenes written as scene specs that ``graspaudit record`` takes."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from graspaudit.scenarios.runner import EARLY_PLACEMENTS

if TYPE_CHECKING:
    from graspaudit.scenarios.runner import Case
    from graspaudit.scenarios.spec import Scenario


def export_specs(scenario: "Scenario", cases: list["Case"], out: Path) -> list[dict[str, Any]]:
    """Write the planned scenes as scene specs (JSON) that ``graspaudit record`` takes, trigger
    patterns as PNGs beside them: one spec per setting where its scenes differ only by seed,
    else one per scene. Returns what to record (spec file, first seed, frames, setting)."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    pattern_files: dict[str, str] = {}
    groups: dict[str, list[Case]] = {}
    for case in cases:
        groups.setdefault(case.setting, []).append(case)
    jobs = []
    for n, (setting, group) in enumerate(groups.items()):
        shared = len({json.dumps({**c.spec.to_dict(), "seed": 0}, sort_keys=True) for c in group}) == 1
        for case in group[:1] if shared else group:
            data = case.spec.to_dict()
            early = [i for i, t in enumerate(case.spec.triggers) if t.placement in EARLY_PLACEMENTS]
            order = early + [i for i in range(len(case.spec.triggers)) if i not in early]
            for placed, index in enumerate(order):  # patterns are in placement order, specs in their own
                pattern = case.patterns[placed] if placed < len(case.patterns) else None
                if pattern is None:
                    continue
                pixels = np.ascontiguousarray(pattern, dtype=np.uint8)
                digest = hashlib.sha256(pixels.tobytes() + str(pixels.shape).encode()).hexdigest()[:12]
                if digest not in pattern_files:
                    file = out / f"trigger-{digest}.png"
                    cv2.imwrite(str(file), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
                    pattern_files[digest] = str(file.resolve())
                data["triggers"][index]["pattern"] = pattern_files[digest]
            label = "".join(ch if ch.isalnum() else "_" for ch in setting).strip("_") or "scenes"
            name = f"{scenario.name}-{n:02d}-{label}" + ("" if shared else f"-seed{case.seed}") + ".json"
            (out / name).write_text(json.dumps(data, indent=2) + "\n")
            jobs.append({"spec": str(out / name), "seed": case.seed, "frames": len(group) if shared else 1,
                         "setting": setting})
    return jobs
