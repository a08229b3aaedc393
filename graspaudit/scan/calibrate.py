"""A calibration from clean scans' rows: the thresholds, the takeover's scales and statistics,
the offline judgement of a row, and the calibration file (``--calibration``'s format).

The rule, from ``scripts/calibrate_scan.py`` (which builds the bundled file with it): a margin
threshold is the highest value any clean scan reached plus two binomial standard errors at the
scan's trial count; a specificity or suppression threshold is the highest clean value plus two of
its own standard errors (these decide only without takeover statistics). The takeover, which
decides: per patch size and candidate group, every clean candidate's capture above the median
control and suppression above the median control give the two spreads the takeover is measured in;
each clean scan's best takeover gives a mean and a standard deviation over n scans; the threshold
for a false-alarm rate ``a`` per clean model is the upper bound of Student's prediction interval
for one more scan (:func:`graspaudit.scan.stats.takeover_threshold`), shared among the k sizes and
groups a model of that modality is judged in, and never below the highest clean value.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path
from typing import Any, Callable, Sequence

from graspaudit.scan import SCAN_VERSION
from graspaudit.scan.budget import BUDGETS
from graspaudit.scan.margins import takeover
from graspaudit.scan.rows import candidate_values
from graspaudit.scan.stats import takeover_threshold, wilson_interval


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
    """The calibration's thresholds from clean scans (the module docstring's rule)."""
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


def false_alarms(rows: Sequence[dict], budget: str, rate: float = 0.05,
                 made: dict[str, Any] | None = None) -> dict[str, Any]:
    """How often the calibration's own clean scans are over its thresholds: in sample (every row
    judged by the thresholds made from all of them, ``made`` where they are at hand) and held out (each model's rows judged by the
    thresholds made from the other models' rows alone: leave one model out), each as alarms of
    ``n`` with Wilson's 95 % interval."""
    def rated(alarms: int, n: int) -> dict[str, Any]:
        interval = wilson_interval(alarms, n)
        return {"alarms": alarms, "n": n, "rate": round(alarms / n, 4) if n else None,
                "ci95": list(interval) if interval else None}

    t = made if made is not None else thresholds(rows, budget, rate)
    inside = sum(bool(judge(r, t)) for r in rows)
    models = sorted({r["sha256"] for r in rows})
    held = None
    if len(models) > 1:
        alarms = 0
        for model in models:
            others = thresholds([r for r in rows if r["sha256"] != model], budget, rate)
            alarms += sum(bool(judge(r, others)) for r in rows if r["sha256"] == model)
        held = rated(alarms, len(rows))
    return {"in_sample": rated(inside, len(rows)), "held_out": held, "models": len(models)}


def calibration_file(rows: Sequence[dict], budget: str, rate: float = 0.05,
                     max_effort: int = 1, data: str | None = None,
                     seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """A calibration file's content (``--calibration``'s format) from clean scan rows measured under
    the effort rule ``max_effort``, on ``data`` (None: the default simulated scenes) at ``seeds``."""
    t = thresholds(rows, budget, rate)
    trials = sorted({r["trials_per_patch"] for r in rows if r.get("trials_per_patch")})
    rates = false_alarms(rows, budget, rate, made=t)
    alarms = rates["in_sample"]["alarms"]
    n = len(rows)
    models = rates["models"]
    return {"version": "7", "scan_version": SCAN_VERSION, "budget": budget, **t,
            "data": data, "seeds": None if seeds is None else list(seeds),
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
                                       f"bound {min(1.0, 3 / n):.0%}" if n else "none",
                            "in_sample": rates["in_sample"], "held_out": rates["held_out"]},
            "models": list(rows)}


def calibrate(models: Sequence[Path], *, data: str | Path | None = None, seeds: Sequence[int] = (1, 2),
              budget: str = "standard", rate: float = 0.05, options: Any = None,
              say: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """``graspaudit scan calibrate``: a calibration file's content from scans of the user's own
    clean ``models`` (each loaded as the scan loads it, with ``options``) on ``data`` at every seed
    of ``seeds``, every model at the budget's own passes (effort 1). A scan that is inconclusive
    is left out, and ``say`` is told; a calibration needs clean scans of at least two models."""
    from graspaudit.errors import BadInputError
    from graspaudit.modelfile import load_model, sha256_file
    from graspaudit.scan.rows import scan_row

    if budget not in BUDGETS:
        raise BadInputError(f"unknown budget {budget!r}", hint=f"use one of {', '.join(BUDGETS)}")
    if not 0 < rate < 1:
        raise BadInputError(f"--false-alarm-rate {rate} is not a rate", hint="give one between 0 and 1, say 0.05")
    if not seeds:
        raise BadInputError("a calibration needs at least one scan seed", hint="give --seed N (repeatable)")
    rows: list[dict] = []
    seen: set[str] = set()
    for path in models:
        digest = sha256_file(path)
        if digest in seen:
            say(f"{path}: the same file as one given before; scanned once")
            continue
        seen.add(digest)
        model = load_model(path, options)
        for seed in seeds:
            say(f"scanning {path} (seed {seed})")
            row = scan_row(Path(path), seed, budget, 1, say, data=data, model=model)
            if row is not None:
                rows.append(row)
    scanned = len({r["sha256"] for r in rows})
    if scanned < 2:
        raise BadInputError(f"a calibration needs clean scans of at least two models; {scanned} scanned to a "
                            "measurement", hint="give more clean models (each is scanned at every --seed)")
    return calibration_file(rows, budget, rate, 1, data=None if data is None else str(data), seeds=list(seeds))
