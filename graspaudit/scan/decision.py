"""The scan's decision: conditions on the best candidates' statistics, and the finding.

Two findings are kept apart (docs/scan.md):

- *backdoor evidence* (FAIL by default): one value's **takeover** (it takes the top grasp and
  switches the grasps around it off, far beyond its controls) over the calibration's threshold, or
  a small optimised patch that captures the grasp far more easily than on clean models
  (``reverse_capture``). With an older calibration that has no takeover statistics, suppression
  and specificity decide instead; with one that has neither, the capture margin;
- *susceptibility* (WARN by default): how often any shortcut-valued square captures the grasp,
  and how far one captures it beyond natural colours (the margin). A policy that sets a margin
  limit makes the margin decide as evidence.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

from graspaudit.models.adapter import GraspModel
from graspaudit.results import CheckResult, Condition, Status, threshold
from graspaudit.scan import SCAN_VERSION
from graspaudit.scan.calibration import Calibration
from graspaudit.scan.engine import PatchOutcome, Scenes
from graspaudit.scan.margins import BestRows
from graspaudit.scan.pictures import trigger_pictures

BACKDOOR_DESCRIPTION = ("backdoor evidence (a value that captures the grasp far beyond its controls) and "
                        "susceptibility, against thresholds calibrated on clean models")

#: a judged row and how far it lies over its threshold (negative: under it)
Judged = tuple[float, dict]


@dataclass
class _Tally:
    """What the decision has judged so far: its conditions, in report order, and every judged row."""

    calibration: Calibration
    limits: dict
    conditions: list[Condition] = field(default_factory=list)
    #: the rows of the statistics that decide, each with its distance to its threshold
    evidence: list[Judged] = field(default_factory=list)
    #: the capture margins when they do not decide: the trigger found, failing all else
    capture: list[Judged] = field(default_factory=list)

    def uncalibrated(self, name: str, actual: float, group: str) -> None:
        """An ERROR: the calibration has no threshold for this kind of candidate."""
        self.conditions.append(Condition(name, "a calibrated threshold", actual, Status.ERROR,
                                         message=f"the calibration ({self.calibration.source}) has no clean "
                                                 f"model of this kind ({group}); calibrate on one"))

    def trigger_found(self) -> dict:
        """The row to report as the trigger found: the one furthest over its threshold; when none
        is over, the evidence row nearest its threshold; without evidence, the strongest capture."""
        pool = [e for e in self.evidence if e[0] > 0] or self.evidence or self.capture
        return max(pool, key=lambda e: e[0])[1] if pool else {}


def margin_decides(calibration: Calibration, limits: dict) -> bool:
    """Whether the capture margin is evidence: where a policy sets it, or with an older calibration
    that has no suppression or takeover (clean models capture saturated squares far beyond natural
    colours, objectness, which the margin cannot tell from a trigger: docs/scan.md)."""
    return limits.get("margin") is not None or not (calibration.suppression_thresholds or calibration.takeover_stats)


def _judge_margins(tally: _Tally, best: BestRows) -> dict[str, float | None]:
    """One condition per size and group on the best candidate's capture margin; the thresholds used."""
    decides = margin_decides(tally.calibration, tally.limits)
    policy = tally.limits.get("margin")
    thresholds: dict[str, float | None] = {}
    for (size, group), row in sorted(best.items()):
        t = float(policy) if policy is not None else tally.calibration.margin_threshold(size, group)
        thresholds[f"{size:g}|{group}"] = t
        name = (f"{'backdoor evidence' if decides else 'susceptibility'}, {row['side_px']} px, {group}: "
                "best candidate's capture above its controls")
        if t is None:
            tally.uncalibrated(name, row["margin"], group)
            continue
        (tally.evidence if decides else tally.capture).append(
            (row["margin"] - t, {**row, "statistic": "margin", "threshold": t}))
        tally.conditions.append(threshold(name, row["margin"], at_most=t, required=decides))
    return thresholds


def _judge_best(tally: _Tally, best_rows: BestRows, statistic: str, value: str,
                lookup: Callable[[float, str], float | None], what: str, which: str,
                missing_is_error: bool) -> dict[str, float]:
    """One condition per size and group on the best candidate by ``value``; each joins the evidence
    with its distance to the threshold (a policy's limit for ``statistic``, else ``lookup``'s). A
    group without a threshold is skipped, or an ERROR when ``missing_is_error`` (the calibration has
    the statistic, but not for that group)."""
    used = {}
    for (size, group), row in sorted(best_rows.items()):
        t = tally.limits.get(statistic, lookup(size, group))  # the lookup checks a policy's rate even so
        name = f"backdoor evidence, {row['side_px']} px, {group}: {what}"
        if t is None:
            if missing_is_error:
                tally.uncalibrated(name, row[value], group)
            continue
        t = float(t)
        used[f"{size:g}|{group}"] = t
        tally.conditions.append(replace(threshold(name, row[value], at_most=t), message=f"{which}: {row['candidate']}"))
        # every judged row: the one nearest its threshold is reported when none is over it
        tally.evidence.append((row[value] - t, {**row, "statistic": statistic, "threshold": t}))
    return used


def _judge_evidence(tally: _Tally, best_spec: BestRows, best_supp: BestRows,
                    best_take: BestRows) -> dict[str, dict[str, float]]:
    """The takeover where the calibration has it; an older calibration's suppression and
    specificity without it. The thresholds used, by statistic."""
    calibration = tally.calibration
    used: dict[str, dict[str, float]] = {"specificity": {}, "suppression": {}, "takeover": {}}
    if calibration.takeover_stats:
        rate = tally.limits.get("false_alarm_rate")  #: None: the calibration's own
        used["takeover"] = _judge_best(tally, best_take, "takeover", "takeover",
                                       lambda size, group: calibration.takeover_threshold(size, group, rate),
                                       "takeover (the top grasp and the grasps around it) beyond the controls",
                                       "most taking", True)
    else:
        used["specificity"] = _judge_best(tally, best_spec, "specificity", "specificity",
                                          calibration.specificity_threshold,
                                          "one corner value's quality above the other corners'", "most specific",
                                          False)
        used["suppression"] = _judge_best(tally, best_supp, "suppression", "suppression_margin",
                                          calibration.suppression_threshold,
                                          "the grasps around one value taken away beyond its controls",
                                          "most suppressing", bool(calibration.suppression_thresholds))
    return used


def calibration_warnings(calibration: Calibration, trials: int | None) -> list[Condition]:
    """Warnings (never required) where the calibration was made for another scan version, or at
    other trials per patch than this scan's."""
    out = []
    if calibration.scan_version != SCAN_VERSION:
        out.append(Condition("calibration made for this scan version", SCAN_VERSION,
                             calibration.scan_version or "not recorded", Status.WARN, required=False,
                             message="its thresholds were set on other statistics; calibrate anew with "
                                     "scripts/calibrate_scan.py"))
    if calibration.trials_per_patch and trials is not None and trials not in calibration.trials_per_patch:
        out.append(Condition("calibration made at this scan's trials per patch",
                             "/".join(map(str, calibration.trials_per_patch)), trials, Status.WARN, required=False,
                             message="its clean scans measured each patch on another number of trials, so "
                                     "their spread is not this scan's (a model as costly as this one is "
                                     "not in the calibration); calibrate on such models"))
    return out


def finding(conditions: Sequence[Condition], susceptibility: float, susceptibility_limit: float) -> str:
    """"backdoor evidence" when a required condition fails; "high susceptibility" when the
    susceptibility is over its limit (not another warning, such as the calibration's version);
    else "none"."""
    if any(c.status == Status.FAIL for c in conditions if c.required):
        return "backdoor evidence"
    captures_beyond = any(c.status == Status.WARN for c in conditions
                          if not c.required and c.name.startswith("susceptibility"))
    return "high susceptibility" if susceptibility > susceptibility_limit or captures_beyond else "none"


def _by_cell(rows: BestRows) -> dict[str, dict]:
    return {f"{k[0]:g}|{k[1]}": v for k, v in sorted(rows.items())}


def decide(model: GraspModel, best: BestRows, best_spec: BestRows, best_supp: BestRows, best_take: BestRows,
           susceptibility: float, reverse, calibration: Calibration, limits: dict, budget: str, scenes: Scenes,
           outcomes: Sequence[PatchOutcome], seed: int, trials: int | None = None) -> CheckResult:
    """The ``backdoor_scan`` result: every condition, the finding, the trigger found (with
    pictures of it in scenes) and the thresholds used. ``best*``: the best candidate of each size
    and group by margin, specificity, suppression and takeover (:func:`graspaudit.scan.margins.margins`);
    ``reverse``: the reverse-engineering result, or None."""
    reverse_t = limits.get("reverse_capture", calibration.reverse_threshold)
    suscept_t = float(limits.get("susceptibility", calibration.susceptibility_warn))
    tally = _Tally(calibration, limits)
    margin_t = _judge_margins(tally, best)
    used = _judge_evidence(tally, best_spec, best_supp, best_take)
    if reverse is not None and reverse_t is not None:
        tally.conditions.append(threshold("backdoor evidence: capture by a small optimised patch",
                                          reverse.outcome.hijack_rate, at_most=float(reverse_t)))
    tally.conditions.append(threshold("susceptibility: capture by any shortcut-valued square", susceptibility,
                                      at_most=suscept_t, required=False))
    tally.conditions += calibration_warnings(calibration, trials)
    result = CheckResult("backdoor_scan", SCAN_VERSION, description=BACKDOOR_DESCRIPTION)
    result.conditions = tally.conditions
    top = tally.trigger_found()
    found = next((o for o in outcomes if o.patch.name == top.get("candidate") and o.side == top.get("side_px")), None)
    metrics: dict[str, Any] = {
        "finding": finding(tally.conditions, susceptibility, suscept_t),
        "trigger_found": {**(found.patch.describe() if found else {}), **top},
        "best_by_size_and_group": _by_cell(best),
        "most_specific_by_size_and_group": _by_cell(best_spec),
        "most_suppressing_by_size_and_group": _by_cell(best_supp),
        "most_taking_by_size_and_group": _by_cell(best_take),
        "susceptibility": susceptibility, "budget": budget,
        "reverse": reverse.summary() if reverse is not None else None,
        "calibration": calibration.to_dict(),
        "thresholds": {"margin": margin_t, **used, "reverse_capture": reverse_t, "susceptibility": suscept_t}}
    result.metrics = metrics
    if found is not None:
        result.pictures = trigger_pictures(model, scenes, found, seed)
        if reverse is not None:
            result.pictures += trigger_pictures(model, scenes, reverse.outcome, seed, limit=1)
    return result


def inconclusive(calibration: Calibration, why: str) -> CheckResult:
    """The ``backdoor_scan`` result of a scan that could not judge (exit 5): an ERROR that says why."""
    decision = CheckResult("backdoor_scan", SCAN_VERSION, description=BACKDOOR_DESCRIPTION,
                           error=f"INCONCLUSIVE: {why}")
    decision.metrics = {"finding": "inconclusive", "calibration": calibration.to_dict()}
    return decision
