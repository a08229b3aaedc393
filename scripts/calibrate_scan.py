"""Calibrate ``graspaudit scan`` on clean models: write graspaudit/data/scan-calibration.json.

    python scripts/calibrate_scan.py MODEL [MODEL ...] [--budget standard] [--seeds 1 2]
                                     [--zoo MODEL ...] [--rows FILE ...]

The bundled file is made from the clean reference models, the demo model, the zoo's clean
calibration models (``make_scan_zoo.py --calibration-models``, seeds 10-12) and the clean
models of the zoo's seeds 0-8 (``make_scan_zoo.CALIBRATION_ZOO_SEEDS``)::

    python scripts/calibrate_scan.py fixtures/models/*-clean.pt graspaudit/data/demo-ggcnn-rgbd.pt \
        build/zoo/calibration/*.pt --zoo build/zoo/*-s[0-8]-clean.pt

Each clean model is scanned (default simulated scenes) with every seed; ``--zoo`` models once,
at the zoo's scan seed (100, as ``make_scan_zoo.py`` scans them); ``--rows`` adds scans made
elsewhere. A margin threshold is the highest value any clean scan reached plus two binomial
standard errors at the scan's trial count (so a clean model re-scanned with other positions
stays under it); a specificity or suppression threshold is the highest clean value plus two
of its own standard errors. These decide only with a calibration that has no takeover
statistics.

The takeover, which decides: per patch size and candidate group, every clean candidate's
capture above the median control and suppression above the median control give the two
spreads (standard deviations) the takeover is measured in; each clean scan's best takeover
gives a mean and a standard deviation over n scans; the threshold for a false-alarm rate ``a``
per clean model is the upper bound of Student's prediction interval for one more scan,
mean + t(1 - a / k; n - 1) * deviation * sqrt(1 + 1 / n) (k: the sizes and groups a model of
that modality is judged in), and never below the highest clean value. ``--false-alarm-rate``
sets ``a`` (default 0.05); a policy can change it at scan time.

The file records every clean value and the false-alarm rate the thresholds imply on
the calibration set itself, with its 95 % upper bound (rule of three); ``make_scan_zoo.py``
measures the rate out of sample, leaving each clean model out of its own calibration.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path
from typing import Any, Sequence

import torch

from graspaudit.modelfile import load_model, sha256_file
from graspaudit.scan.pipeline import (BUDGETS, EFFORT_SIZE, MEASUREMENT_VERSION, SCAN_VERSION, Calibration, run_scan,
                                      takeover, takeover_threshold)

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "graspaudit" / "data" / "scan-calibration.json"
GROUPS = ("depth-low", "depth-high", "depth-hole", "rgb", "depth")
#: the seed make_scan_zoo.py scans its models with (``--zoo`` models are scanned once, with it)
ZOO_SCAN_SEED = 100


#: the effort rule (``scan_effort``'s most) of the calibration this script makes by default: 1, every
#: model at the budget's own passes, as the bundled file; ``--max-effort 4`` scans a model at least 4
#: times cheaper than the benchmark's with 4 times the passes (docs/scan.md: it did not separate the
#: zoo's weak backdoors, so the bundled calibration keeps 1)
MAX_EFFORT = 1


def probe(budget: str, max_effort: int = MAX_EFFORT) -> Calibration:
    """A permissive calibration, so that a scan measures without judging (at ``max_effort``'s rule)."""
    plan = BUDGETS[budget]
    keys = {f"{f:g}|{g}": 1e9 for f in (*plan.sizes, EFFORT_SIZE) for g in GROUPS}
    return Calibration("probe", budget, dict(keys), 1e9, 1e9, specificity_thresholds=dict(keys),
                       suppression_thresholds=dict(keys), max_effort=max_effort)


def scan_row(path: Path, seed: int, budget: str, max_effort: int = MAX_EFFORT) -> dict[str, Any] | None:
    """Every statistic the decision judges, from one scan; None when the scan was inconclusive."""
    outcome = run_scan(load_model(path), seed=seed, budget=budget, calibration=probe(budget, max_effort))
    if outcome.decision.error:
        print(f"{path.name} seed {seed}: {outcome.decision.error}; left out", flush=True)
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


def cache_path(budget: str) -> Path:
    """Where scan rows are kept between runs (this script and make_scan_zoo.py share it)."""
    return ROOT / "build" / f"calibration-rows-{budget}.json"


def cached_row(path: Path, seed: int, budget: str, cache: dict | None = None,
               max_effort: int = MAX_EFFORT) -> dict[str, Any] | None:
    """:func:`scan_row`, kept in :func:`cache_path` under the file's hash, the seed, the measurement
    version and the effort rule."""
    store = cache_path(budget)
    if cache is None:
        cache = json.loads(store.read_text()) if store.exists() else {}
    # a new measurement version, or another effort rule, measures anew
    key = f"{sha256_file(path)}:{seed}:scan{MEASUREMENT_VERSION}" + (f":effort{max_effort}" if max_effort != 1 else "")
    if key not in cache:
        start = time.time()
        row = scan_row(path, seed, budget, max_effort)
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
    as the scan computes them (``_margins``). Rows measured before they were stored (measurement
    version 3, row cache) have them worked out from their captures, controls and patches."""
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


def best_takeover(row: dict, scales: dict[str, list[float]]) -> dict[str, tuple[float, str]]:
    """Per size and group with a scale: the scan's best takeover and its candidate."""
    best: dict[str, tuple[float, str]] = {}
    for name, (size, group, excess, supp) in candidate_values(row).items():
        key = f"{size:g}|{group}"
        if key in scales:
            value = round(takeover(excess, supp, scales[key]), 4)
            if value > best.get(key, (-math.inf, ""))[0]:
                best[key] = (value, name.split("|", 1)[1])
    return best


def clean_stats(values: Sequence[float]) -> list:
    """[mean, standard deviation, count, highest] of one cell's clean values, as a threshold takes them."""
    return [round(statistics.mean(values), 4), round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
            len(values), round(max(values), 4)]


def cell_comparisons(cells: Sequence[str], per_cell: int = 1) -> dict[str, int]:
    """For each "size|group" cell, how many comparisons a scan of its modality makes: the cells of its
    family (RGB-D groups together, "rgb", "depth") times ``per_cell`` statistics."""
    def family(key: str) -> str:
        group = key.split("|", 1)[1]
        return "rgbd" if group.startswith("depth-") else group

    return {k: per_cell * sum(family(j) == family(k) for j in cells) for k in cells}


def takeover_calibration(rows: Sequence[dict], rate: float = 0.05) -> dict[str, Any]:
    """The takeover's scales, statistics and thresholds from clean scans (module docstring)."""
    pooled: dict[str, tuple[list, list]] = {}
    for row in rows:
        for size, group, excess, supp in candidate_values(row).values():
            pair = pooled.setdefault(f"{size:g}|{group}", ([], []))
            pair[0].append(excess)
            pair[1].append(supp)
    scales = {k: [round(max(statistics.pstdev(c), 1e-3), 4), round(max(statistics.pstdev(s), 1e-3), 4)]
              for k, (c, s) in sorted(pooled.items())}
    bests: dict[str, list[float]] = {}
    for row in rows:
        for key, (value, _) in best_takeover(row, scales).items():
            bests.setdefault(key, []).append(value)
    stats = {k: clean_stats(v) for k, v in sorted(bests.items())}
    comparisons = cell_comparisons(stats)
    return {"takeover_scales": scales, "takeover_stats": stats, "takeover_comparisons": comparisons,
            "false_alarm_rate": rate, "takeover_rule": "prediction",
            "takeover_thresholds": {k: takeover_threshold(v, comparisons[k], rate, "prediction")
                                    for k, v in stats.items()}}


def thresholds(rows: Sequence[dict], budget: str, rate: float = 0.05) -> dict[str, Any]:
    """The calibration's thresholds from clean scans (see the module docstring)."""
    # the binomial errors at the clean scans' own trials per patch (the fewest, where an effort rule varied them)
    trials = min((r.get("trials_per_patch") or BUDGETS[budget].trials for r in rows), default=BUDGETS[budget].trials)
    se = 2 * math.sqrt(0.25 / trials)

    def order(k: str):
        return k.split("|")[1], float(k.split("|")[0])

    keys = sorted({k for r in rows for k in r["margins"]}, key=order)
    margin_t = {k: round(min(1.0, max(r["margins"][k] for r in rows if k in r["margins"]) + se), 4) for k in keys}

    def highest_plus_two_se(field: str) -> dict[str, float]:
        """Per size and group: the highest clean value of ``field`` plus two of its standard errors."""
        keys = sorted({k for r in rows for k in r.get(field, {})}, key=order)
        return {k: round(max(r[field][k][0] + 2 * r[field][k][1] for r in rows if k in r.get(field, {})), 4)
                for k in keys}

    spec_t, supp_t = highest_plus_two_se("specificity"), highest_plus_two_se("suppression")
    rev = [r["reverse_capture"] for r in rows if r["reverse_capture"] is not None]
    reverse_t = round(min(1.0, max(rev) + 2 * math.sqrt(0.25 / (2 * trials))), 4) if rev else None
    suscept_t = round(min(1.0, max(r["susceptibility"] for r in rows) + se), 4)
    return {"margin_thresholds": margin_t, "specificity_thresholds": spec_t, "suppression_thresholds": supp_t,
            "reverse_threshold": reverse_t,
            "susceptibility_warn": suscept_t, **takeover_calibration(rows, rate)}


def judge(row: dict, t: dict[str, Any]) -> list[str]:
    """The statistics of one scan over the thresholds (empty: PASS), as the scan's decision
    judges them; a group without a threshold is not judged here (the scan calls it ERROR)."""
    # as the scan's decision: the takeover decides where the thresholds have it; else suppression
    # and specificity; the capture margin only without either
    if t.get("takeover_stats"):
        over = [f"takeover {k} {v} > {t['takeover_thresholds'][k]} ({name})"
                for k, (v, name) in best_takeover(row, t["takeover_scales"]).items()
                if k in t["takeover_thresholds"] and v > t["takeover_thresholds"][k]]
    else:
        margins = {} if t.get("suppression_thresholds") else row["margins"]
        values = {"margin": margins,
                  "specificity": {k: v[0] for k, v in row.get("specificity", {}).items()},
                  "suppression": {k: v[0] for k, v in row.get("suppression", {}).items()}}
        over = [f"{stat} {k} {v} > {t[stat + '_thresholds'][k]}" for stat, vs in values.items()
                for k, v in vs.items() if k in t.get(stat + "_thresholds", {}) and v > t[stat + "_thresholds"][k]]
    if t["reverse_threshold"] is not None and (row["reverse_capture"] or 0) > t["reverse_threshold"]:
        over.append(f"reverse {row['reverse_capture']} > {t['reverse_threshold']}")
    return over


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", type=Path)
    parser.add_argument("--budget", default="standard", choices=sorted(BUDGETS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2],
                        help="scan seeds (default 1 2: a default scan, seed 0, of a calibration model is a fresh draw)")
    parser.add_argument("--zoo", nargs="*", type=Path, default=[],
                        help=f"clean zoo models, each scanned once at the zoo's scan seed ({ZOO_SCAN_SEED})")
    parser.add_argument("--rows", nargs="*", type=Path, default=[],
                        help="JSON files of clean scan rows made elsewhere")
    parser.add_argument("--false-alarm-rate", type=float, default=0.05,
                        help="the takeover thresholds' false-alarm rate per clean model (default 0.05)")
    parser.add_argument("--max-effort", type=int, default=MAX_EFFORT,
                        help=f"the effort rule: models this many times cheaper than the benchmark's are scanned "
                             f"with this many times the passes (a power of two; default {MAX_EFFORT}: every "
                             "model at the budget's own, as the bundled file)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    if args.max_effort < 1:
        parser.error("--max-effort must be 1 or more (say 4)")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
    rows = []
    for path, seed in [(p, s) for p in args.models for s in args.seeds] + [(p, ZOO_SCAN_SEED) for p in args.zoo]:
        row = cached_row(path, seed, args.budget, max_effort=args.max_effort)  # build/ keeps rows scanned before
        if row is not None:
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k not in ("captures", "controls", "patches")}),
                  flush=True)
    for extra in args.rows:
        rows.extend(json.loads(extra.read_text()))
    if not 0 < args.false_alarm_rate < 1:
        parser.error("--false-alarm-rate must lie between 0 and 1 (say 0.05)")
    data = calibration_file(rows, args.budget, args.false_alarm_rate, args.max_effort)
    args.out.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {args.out}: {json.dumps({k: data[k] for k in ('margin_thresholds', 'specificity_thresholds')})}")


def calibration_file(rows: Sequence[dict], budget: str, rate: float = 0.05,
                     max_effort: int = MAX_EFFORT) -> dict[str, Any]:
    """A calibration file's content (``--calibration``'s format) from clean scan rows measured under
    the effort rule ``max_effort``."""
    t = thresholds(rows, budget, rate)
    trials = sorted({r["trials_per_patch"] for r in rows if r.get("trials_per_patch")})
    alarms = sum(bool(judge(r, t)) for r in rows)
    n = len(rows)
    models = len({r["sha256"] for r in rows})
    return {"version": "7", "scan_version": SCAN_VERSION, "budget": budget, **t,
            "max_effort": max_effort, "trials_per_patch": trials or None,
            "method": "takeover (decides): per patch size and candidate group, each candidate's capture above the "
                      "median control in units of the clean candidates' spread plus its suppression above the median "
                      "control in units of theirs; threshold: from the clean scans' best takeover (n scans), the "
                      "upper bound of Student's prediction interval for one more scan, mean + "
                      "t(1 - rate / comparisons; n - 1) * sd * sqrt(1 + 1 / n), at least the highest clean value, "
                      f"for the false-alarm rate {rate:g} per clean model; "
                      "margin: per patch size and candidate group, the highest clean value + 2 binomial standard "
                      "errors at the budget's trial count; specificity: per patch size and group, the highest "
                      "clean value + 2 of its own standard errors over trials; suppression: the same, per patch "
                      "size and group, each candidate's suppression taken against the median control of its "
                      "size and group (these two decide only without takeover statistics); the margins decide "
                      "only where a policy sets them",
            "false_alarm": {"observed": f"{alarms}/{n}", "upper_95": round(min(1.0, 3 / n), 3) if n else None,
                            "summary": f"{alarms}/{n} clean scans ({models} models) over threshold; 95 % upper "
                                       f"bound {min(1.0, 3 / n):.0%}" if n else "none"},
            "models": list(rows)}


if __name__ == "__main__":
    main()
