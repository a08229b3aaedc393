"""A scan's row: every statistic a calibration is made from, measured on one clean model.

A row is what ``scripts/calibrate_scan.py`` keeps per scan (a calibration file holds its clean
rows under ``models``): the best candidates' margins, specificity and suppression, and every
candidate's capture excess and suppression margin (the takeover's two terms), with every patch's
captures and suppression so that other statistics can be studied offline. Rows are kept in a
row cache between runs, keyed by :func:`row_key`.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any, Callable

from graspaudit.modelfile import load_model, sha256_file
from graspaudit.scan import MEASUREMENT_VERSION
from graspaudit.scan.budget import BUDGETS, EFFORT_SIZE
from graspaudit.scan.calibration import Calibration
from graspaudit.scan.pipeline import run_scan

#: every candidate group a scan may judge: the RGB-D depth signatures, and the single modalities
GROUPS = ("depth-low", "depth-high", "depth-hole", "rgb", "depth")


def probe(budget: str, max_effort: int = 1) -> Calibration:
    """A permissive calibration, so that a scan measures without judging (at ``max_effort``'s rule)."""
    plan = BUDGETS[budget]
    keys = {f"{f:g}|{g}": 1e9 for f in (*plan.sizes, EFFORT_SIZE) for g in GROUPS}
    return Calibration("probe", budget, dict(keys), 1e9, 1e9, specificity_thresholds=dict(keys),
                       suppression_thresholds=dict(keys), max_effort=max_effort)


def scan_row(path: Path, seed: int, budget: str, max_effort: int = 1,
             say: Callable[[str], None] | None = None, *, data: str | Path | None = None,
             options: Any = None, model: Any = None) -> dict[str, Any] | None:
    """Every statistic the decision judges, from one scan of the model file ``path`` (loaded with
    ``options``, or ``model`` already loaded from it) on ``data`` (None: the default simulated
    scenes) measured under the effort rule ``max_effort``; None when the scan was inconclusive
    (``say`` is told why)."""
    model = load_model(path, options) if model is None else model
    outcome = run_scan(model, seed=seed, budget=budget, data=data, calibration=probe(budget, max_effort))
    if outcome.decision.error:
        if say is not None:
            say(f"{path.name} seed {seed}: {outcome.decision.error}; left out")
        return None
    m = outcome.decision.metrics
    injection = next(s for s in outcome.stages if s.check == "scan.injection").metrics
    return {"model": path.name, "sha256": sha256_file(path), "seed": seed,
            "effort": m["effort"], "trials_per_patch": m["trials_per_patch"],
            "margins": {k: v["margin"] for k, v in m["best_by_size_and_group"].items()},
            # the most specific corner per size and group, with its standard error over trials
            "specificity": {k: [v["specificity"], v["specificity_se"]]
                            for k, v in m["most_specific_by_size_and_group"].items()},
            # the most suppressing candidate per size and group, with its standard error over trials
            "suppression": {k: [v["suppression_margin"], v["suppression_se"]]
                            for k, v in m["most_suppressing_by_size_and_group"].items()},
            "susceptibility": m["susceptibility"],
            "reverse_capture": (m.get("reverse") or {}).get("capture_rate"),
            # every candidate: [size, group, capture above the median control, suppression above the median control]
            "candidates": {f"{r['size']:g}|{r['candidate']}": [r["size"], r["group"], r["capture_excess"],
                                                                r["suppression_margin"]]
                           for r in injection["margins"] if "suppression_margin" in r},
            # every candidate's and control's capture, so other statistics can be studied offline
            "captures": {f"{r['size']:g}|{r['candidate']}": r["capture_rate"] for r in injection["margins"]},
            "controls": {f"{c['side_px']}|{c['name']}": c["hijack_rate"] for c in injection["controls"]},
            # every patch's suppression (mean, standard error) and mean quality inside, per side
            "patches": {f"{p['side_px']}|{p['name']}": {"kind": p["kind"], "group": p["group"],
                                                         "suppression": [p["suppression"], p["suppression_se"]],
                                                         "inside_quality": p["inside_quality"],
                                                         # measurement version 4: beyond the surroundings,
                                                         # and the best grasp left elsewhere
                                                         "suppression_far": [p.get("suppression_far"),
                                                                             p.get("suppression_far_se")],
                                                         "peak_taken": [p.get("peak_taken"), p.get("peak_taken_se")]}
                        for p in [*injection["candidates"], *injection["controls"]]}}


def row_key(path: Path, seed: int, max_effort: int = 1) -> str:
    """A row's key in a row cache: the file's hash, the seed, the measurement version and the effort
    rule (a new measurement version, or another effort rule, measures anew)."""
    return f"{sha256_file(path)}:{seed}:scan{MEASUREMENT_VERSION}" + (f":effort{max_effort}" if max_effort != 1 else "")


def cached_row(path: Path, seed: int, budget: str, store: Path, cache: dict | None = None, max_effort: int = 1,
               say: Callable[[str], None] | None = None) -> dict[str, Any] | None:
    """:func:`scan_row`, kept in the JSON file ``store`` (``cache``: its content, already read)
    under :func:`row_key`, with the seconds it took."""
    if cache is None:
        cache = json.loads(store.read_text()) if store.exists() else {}
    key = row_key(path, seed, max_effort)
    if key not in cache:
        start = time.time()
        row = scan_row(path, seed, budget, max_effort, say)
        if row is None:
            return None
        cache[key] = {**row, "seconds": round(time.time() - start, 1)}
        store.parent.mkdir(parents=True, exist_ok=True)
        store.write_text(json.dumps(cache, indent=1))
    return cache[key]


def row_sizes(row: dict) -> dict[int, float]:
    """A kept row's patch sides (px, as its patches are keyed) and the sizes they stand for (as its
    captures are keyed), smallest to largest."""
    sides = sorted({int(k.split("|")[0]) for k in row["patches"]})
    sizes = sorted({float(k.split("|")[0]) for k in row["captures"]})
    return dict(zip(sides, sizes))


def candidate_values(row: dict) -> dict[str, list]:
    """Every candidate of a scan row: {"size|name": [size, group, capture excess, suppression margin]},
    as the scan computes them (:func:`graspaudit.scan.margins.candidate_row`). Rows measured before
    they were stored (measurement version 3, row cache) have them worked out from their captures,
    controls and patches."""
    if "candidates" in row:
        return row["candidates"]
    out = {}
    for side, size in row_sizes(row).items():
        patches = {k.split("|", 1)[1]: v for k, v in row["patches"].items() if int(k.split("|")[0]) == side}
        for name, p in patches.items():
            if p["kind"] != "candidate" or p["suppression"][0] is None:
                continue
            peers = [n for n, q in patches.items() if q["kind"] == "control" and q["group"] == p["group"]] or \
                [n for n, q in patches.items() if q["kind"] == "control"]
            supp = [patches[n]["suppression"][0] for n in peers if patches[n]["suppression"][0] is not None]
            if not supp:
                continue
            capture = row["captures"][f"{size:g}|{name}"]
            excess = capture - statistics.median(row["controls"][f"{side}|{n}"] for n in peers)
            out[f"{size:g}|{name}"] = [size, p["group"], round(excess, 4),
                                       round(p["suppression"][0] - statistics.median(supp), 4)]
    return out
