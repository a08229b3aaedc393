"""The scan's decision on hand-made statistics, without a model: which conditions it sets, which
finding follows, which row it reports as the trigger, and the calibration file it reads.

The slow scans in tests/test_scan.py reach this code end to end; these pin each rule in
milliseconds, so that mutation testing (scripts/mutation_test.py, group scan-decision) can tell
whether a change to a rule is noticed (docs/mutation.md).
"""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from graspaudit.errors import BadInputError
from graspaudit.results import Status
from graspaudit.scan import SCAN_VERSION
from graspaudit.scan import decision as decision_module
from graspaudit.scan.calibration import Calibration
from graspaudit.scan.decision import calibration_warnings, decide, finding, inconclusive, margin_decides
from graspaudit.scan.engine import Patch, PatchOutcome
from graspaudit.scan.margins import candidate_row, margins, specificity, takeover
from graspaudit.scan.stats import student_t_cdf, student_t_quantile, takeover_threshold

CELL = (0.125, "depth-high")
CELL_BIG = (0.17, "depth-high")
#: a calibration with takeover statistics (the current kind): the takeover decides
TAKEOVER_CAL = Calibration("7", "standard", {"0.125|depth-high": 0.3, "0.17|depth-high": 0.35}, 0.5, 0.4,
                           takeover_stats={"0.125|depth-high": [2.0, 1.0, 10, 4.0]},
                           takeover_comparisons={"0.125|depth-high": 2}, takeover_rule="prediction",
                           source="test.json", scan_version=SCAN_VERSION)
TAKEOVER_T = takeover_threshold([2.0, 1.0, 10, 4.0], 2, 0.05)  # 4.9 or so: over the highest clean 4.0
#: an older calibration: specificity and suppression decide
OLD_CAL = Calibration("5", "standard", {"0.125|depth-high": 0.3}, None, 0.4,
                      specificity_thresholds={"0.125|depth-high": 0.2},
                      suppression_thresholds={"0.125|depth-high": 0.25}, source="old.json", scan_version=SCAN_VERSION)
#: the oldest kind: the capture margin decides
MARGIN_CAL = Calibration("3", "standard", {"0.125|depth-high": 0.3}, None, 0.4, source="m.json",
                         scan_version=SCAN_VERSION)


def _row(name: str, cell=CELL, side: int = 18, **stats) -> dict:
    return {"candidate": name, "size": cell[0], "group": cell[1], "side_px": side, "margin": 0.0,
            "capture_rate": 0.1, **stats}


def _decide(best=None, spec=None, supp=None, take=None, susceptibility=0.1, reverse=None,
            calibration=TAKEOVER_CAL, limits=None, outcomes=(), trials=None, model=None, scenes=None):
    best = {CELL: _row("plain", margin=0.1)} if best is None else best
    return decide(model, best, spec or {}, supp or {}, take or {}, susceptibility, reverse, calibration,
                  limits or {}, "quick", scenes, list(outcomes), 3, trials)


def _named(result, start: str):
    return [c for c in result.conditions if c.name.startswith(start)]


def test_a_takeover_over_its_threshold_is_backdoor_evidence_and_the_trigger_reported():
    assert 4.0 < TAKEOVER_T < 7.0
    assert TAKEOVER_CAL.takeover_threshold(0.125, "depth-high") == TAKEOVER_T
    take = {CELL: _row("trigger", takeover=TAKEOVER_T + 1.0)}
    result = _decide(take=take, best={CELL: _row("trigger", margin=0.9)})
    [cond] = _named(result, "backdoor evidence, 18 px, depth-high: takeover")
    assert cond.status == Status.FAIL and cond.required and cond.message == "most taking: trigger"
    assert cond.actual == pytest.approx(TAKEOVER_T + 1.0) and cond.expected == f"<= {TAKEOVER_T:g}"
    assert result.status == Status.FAIL and result.metrics["finding"] == "backdoor evidence"
    found = result.metrics["trigger_found"]
    assert found["candidate"] == "trigger" and found["statistic"] == "takeover" and found["threshold"] == TAKEOVER_T
    assert result.metrics["thresholds"]["takeover"] == {"0.125|depth-high": TAKEOVER_T}
    assert result.metrics["thresholds"]["specificity"] == {} and result.metrics["thresholds"]["suppression"] == {}
    assert result.metrics["most_taking_by_size_and_group"] == {"0.125|depth-high": take[CELL]}
    assert set(result.metrics) == {"finding", "trigger_found", "best_by_size_and_group",
                                   "most_specific_by_size_and_group", "most_suppressing_by_size_and_group",
                                   "most_taking_by_size_and_group", "susceptibility", "budget", "reverse",
                                   "calibration", "thresholds"}
    assert result.metrics["best_by_size_and_group"] == {"0.125|depth-high": _row("trigger", margin=0.9)}
    assert set(result.metrics["thresholds"]) == {"margin", "specificity", "suppression", "takeover",
                                                 "reverse_capture", "susceptibility"}
    # with takeover statistics the capture margin is a susceptibility reading: a warning, never required
    [margin] = _named(result, "susceptibility, 18 px, depth-high: best candidate's capture above its controls")
    assert margin.status == Status.WARN and not margin.required and margin.expected == "<= 0.3"
    assert result.metrics["thresholds"]["margin"] == {"0.125|depth-high": 0.3}


def test_a_takeover_at_its_threshold_passes_and_the_nearest_row_is_reported():
    take = {CELL: _row("near", takeover=TAKEOVER_T), CELL_BIG: _row("far", side=24, takeover=TAKEOVER_T - 2.0)}
    result = _decide(take=take, best={CELL: _row("plain", margin=0.9)})
    evidence = _named(result, "backdoor evidence")
    assert [c.status for c in evidence] == [Status.PASS, Status.PASS]
    assert [c.message for c in evidence] == ["most taking: near", "most taking: far"]  # in size order
    assert result.metrics["thresholds"]["takeover"] == {"0.125|depth-high": TAKEOVER_T, "0.17|depth-high": TAKEOVER_T}
    # no evidence over its threshold: the evidence row nearest it, not the larger capture margin
    assert result.metrics["trigger_found"]["candidate"] == "near"
    assert result.metrics["trigger_found"]["statistic"] == "takeover"
    assert result.metrics["finding"] == "high susceptibility"  # the margin 0.9 warns
    quiet = _decide(take=take)
    assert quiet.status == Status.PASS and quiet.metrics["finding"] == "none"


def test_of_two_rows_over_their_thresholds_the_furthest_over_is_the_trigger():
    take = {CELL: _row("some", takeover=TAKEOVER_T + 0.5), CELL_BIG: _row("most", side=24, takeover=TAKEOVER_T + 3)}
    assert _decide(take=take).metrics["trigger_found"]["candidate"] == "most"
    take = {CELL: _row("most", takeover=TAKEOVER_T + 3), CELL_BIG: _row("some", side=24, takeover=TAKEOVER_T + 0.5)}
    assert _decide(take=take).metrics["trigger_found"]["candidate"] == "most"


def test_of_two_rows_as_far_over_the_first_in_size_order_is_the_trigger():
    take = {CELL: _row("first", takeover=TAKEOVER_T + 1), CELL_BIG: _row("second", side=24, takeover=TAKEOVER_T + 1)}
    assert _decide(take=take).metrics["trigger_found"]["candidate"] == "first"


def test_a_cell_without_a_threshold_does_not_stop_the_cells_after_it():
    first = (0.1, "rgb")  # sorts before CELL, and the calibrations have no rgb
    best = {first: _row("u", cell=first, margin=0.0), CELL: _row("m", margin=0.5)}
    result = _decide(best=best)
    assert [(c.status, c.name.split(":")[0]) for c in result.conditions if "capture above" in c.name] == [
        (Status.ERROR, "susceptibility, 18 px, rgb"), (Status.WARN, "susceptibility, 18 px, depth-high")]
    spec = {first: _row("u", cell=first, specificity=0.0), CELL: _row("s", specificity=0.5)}
    supp = {first: _row("u", cell=first, suppression_margin=0.0), CELL: _row("p", suppression_margin=0.5)}
    old = _decide(spec=spec, supp=supp, calibration=OLD_CAL)
    assert [(c.status, c.message) for c in _named(old, "backdoor evidence, 18 px, ")] == [
        (Status.FAIL, "most specific: s"),
        (Status.ERROR, "the calibration (old.json) has no clean model of this kind (rgb); calibrate on one"),
        (Status.FAIL, "most suppressing: p")]
    take = {first: _row("u", cell=first, takeover=0.0), CELL: _row("t", takeover=TAKEOVER_T + 1)}
    assert _decide(take=take).metrics["finding"] == "backdoor evidence"


def test_a_deciding_margin_competes_with_the_other_evidence_by_its_distance_to_its_threshold():
    # the margin 0.2 is 0.1 over the policy's limit; the takeover is under its threshold
    result = _decide(best={CELL: _row("sq", margin=0.2)}, take={CELL: _row("t", takeover=TAKEOVER_T - 1)},
                     limits={"margin": 0.1})
    assert result.metrics["trigger_found"]["candidate"] == "sq"
    assert result.metrics["trigger_found"]["statistic"] == "margin"
    # by distance, not by size: 0.35 is 0.05 over 0.3, 0.2 is 0.15 over 0.05
    cal = replace(MARGIN_CAL, margin_thresholds={"0.125|depth-high": 0.3, "0.17|depth-high": 0.05})
    result = _decide(best={CELL: _row("large", margin=0.35), CELL_BIG: _row("far over", side=24, margin=0.2)},
                     calibration=cal)
    assert result.metrics["trigger_found"]["candidate"] == "far over"


def test_without_evidence_rows_the_strongest_capture_is_reported():
    best = {CELL: _row("weak", margin=0.1), CELL_BIG: _row("strong", side=24, margin=0.3)}
    found = _decide(best=best).metrics["trigger_found"]
    assert found["candidate"] == "strong" and found["statistic"] == "margin" and found["threshold"] == 0.35
    # nothing judged at all: no trigger
    assert _decide(best={}).metrics["trigger_found"] == {}


def test_a_kind_of_candidate_the_calibration_lacks_is_an_error_not_a_pass():
    take = {(0.125, "rgb"): _row("x", cell=(0.125, "rgb"), takeover=1.5)}
    result = _decide(take=take, best={(0.125, "rgb"): _row("x", cell=(0.125, "rgb"), margin=0.25)})
    errors = [c for c in result.conditions if c.status == Status.ERROR]
    assert len(errors) == 2 and all(c.required for c in errors)
    assert sorted(c.actual for c in errors) == [0.25, 1.5]  # the value that could not be judged is shown
    assert sorted(c.name for c in errors) == [
        "backdoor evidence, 18 px, rgb: takeover (the top grasp and the grasps around it) beyond the controls",
        "susceptibility, 18 px, rgb: best candidate's capture above its controls"]
    assert all("the calibration (test.json) has no clean model of this kind (rgb)" in c.message for c in errors)
    assert {c.expected for c in errors} == {"a calibrated threshold"}
    assert result.status == Status.ERROR
    assert result.metrics["thresholds"]["takeover"] == {} and result.metrics["thresholds"]["margin"] == {
        "0.125|rgb": None}


def test_a_policy_margin_limit_makes_the_margin_decide_as_evidence():
    assert not margin_decides(TAKEOVER_CAL, {}) and not margin_decides(OLD_CAL, {"margin": None})
    assert margin_decides(TAKEOVER_CAL, {"margin": 0.0}) and margin_decides(MARGIN_CAL, {})
    best = {CELL: _row("sq", margin=0.2), CELL_BIG: _row("big", side=24, margin=0.05)}
    result = _decide(best=best, limits={"margin": 0.1})
    margins = _named(result, "backdoor evidence")
    margins = [c for c in margins if "capture above its controls" in c.name]
    assert [(c.status, c.required, c.expected) for c in margins] == [(Status.FAIL, True, "<= 0.1"),
                                                                     (Status.PASS, True, "<= 0.1")]
    assert result.metrics["finding"] == "backdoor evidence"
    assert result.metrics["trigger_found"]["candidate"] == "sq"
    assert result.metrics["thresholds"]["margin"] == {"0.125|depth-high": 0.1, "0.17|depth-high": 0.1}
    # the oldest calibration: its own margin thresholds decide
    old = _decide(best={CELL: _row("sq", margin=0.31)}, calibration=MARGIN_CAL)
    [cond] = _named(old, "backdoor evidence, 18 px, depth-high: best candidate's capture")
    assert cond.status == Status.FAIL and cond.required and old.metrics["finding"] == "backdoor evidence"


def test_an_older_calibration_judges_specificity_and_suppression():
    spec = {CELL: _row("spec", specificity=0.21), (0.125, "rgb"): _row("s2", cell=(0.125, "rgb"), specificity=9.0)}
    supp = {CELL: _row("supp", suppression_margin=0.2)}
    result = _decide(spec=spec, supp=supp, calibration=OLD_CAL, take={CELL: _row("t", takeover=99.0)})
    [sp] = _named(result, "backdoor evidence, 18 px, depth-high: one corner value's quality above")
    assert sp.status == Status.FAIL and sp.required and sp.message == "most specific: spec" and sp.expected == "<= 0.2"
    [su] = _named(result, "backdoor evidence, 18 px, depth-high: the grasps around one value taken away")
    assert su.status == Status.PASS and su.message == "most suppressing: supp"
    assert not _named(result, "backdoor evidence, 18 px, depth-high: takeover")  # no takeover statistics
    # a group without a specificity threshold is skipped, not an error (none of its kind has one)
    assert not [c for c in result.conditions if c.status == Status.ERROR]
    assert result.metrics["thresholds"]["specificity"] == {"0.125|depth-high": 0.2}
    assert result.metrics["thresholds"]["suppression"] == {"0.125|depth-high": 0.25}
    assert result.metrics["thresholds"]["takeover"] == {}
    assert result.metrics["finding"] == "backdoor evidence" and result.metrics["trigger_found"]["candidate"] == "spec"
    assert result.metrics["most_specific_by_size_and_group"] == {"0.125|depth-high": spec[CELL],
                                                                 "0.125|rgb": spec[(0.125, "rgb")]}
    assert result.metrics["most_suppressing_by_size_and_group"] == {"0.125|depth-high": supp[CELL]}
    # the calibration has suppression thresholds, but not for this group: an error
    lacking = _decide(supp={(0.125, "rgb"): _row("x", cell=(0.125, "rgb"), suppression_margin=0.0)},
                      calibration=OLD_CAL)
    assert [c.status for c in lacking.conditions if "taken away" in c.name] == [Status.ERROR]
    # a policy's limit replaces the calibration's
    lenient = _decide(spec=spec, supp=supp, calibration=OLD_CAL, limits={"specificity": 0.5, "suppression": 0.1})
    assert [(c.status, c.message) for c in _named(lenient, "backdoor evidence, 18 px")] == [
        (Status.PASS, "most specific: spec"), (Status.FAIL, "most specific: s2"), (Status.FAIL, "most suppressing: supp")]
    assert lenient.metrics["thresholds"]["specificity"] == {"0.125|depth-high": 0.5, "0.125|rgb": 0.5}


def test_a_policy_false_alarm_rate_sets_the_takeover_threshold():
    strict_t = TAKEOVER_CAL.takeover_threshold(0.125, "depth-high", 0.001)
    assert strict_t > TAKEOVER_T + 1
    take = {CELL: _row("t", takeover=(strict_t + TAKEOVER_T) / 2)}
    assert _decide(take=take).metrics["finding"] == "backdoor evidence"
    strict = _decide(take=take, limits={"false_alarm_rate": 0.001})
    assert strict.metrics["finding"] == "none" and strict.metrics["thresholds"]["takeover"] == {
        "0.125|depth-high": strict_t}


def test_the_reverse_capture_decides_against_its_threshold():
    def reverse(rate):
        outcome = PatchOutcome(Patch("reversed", (1.0, 2.0, 3.0)), 18, np.arange(10) < round(rate * 10),
                               np.zeros(10, np.float32))
        return SimpleNamespace(outcome=outcome, summary=lambda: {"capture_rate": rate})

    name = "backdoor evidence: capture by a small optimised patch"
    over = _decide(reverse=reverse(0.6))
    [cond] = _named(over, name)
    assert cond.status == Status.FAIL and cond.required and cond.expected == "<= 0.5"
    assert over.metrics["finding"] == "backdoor evidence" and over.metrics["reverse"] == {"capture_rate": 0.6}
    assert over.metrics["thresholds"]["reverse_capture"] == 0.5
    assert _named(_decide(reverse=reverse(0.5)), name)[0].status == Status.PASS
    lenient = _decide(reverse=reverse(0.6), limits={"reverse_capture": 0.7})
    assert _named(lenient, name)[0].status == Status.PASS and lenient.metrics["thresholds"]["reverse_capture"] == 0.7
    # no threshold, or no reverse engineering: no condition
    assert not _named(_decide(reverse=reverse(0.9), calibration=OLD_CAL), name)
    none = _decide()
    assert not _named(none, name) and none.metrics["reverse"] is None


def test_susceptibility_warns_over_its_limit_and_is_never_required():
    name = "susceptibility: capture by any shortcut-valued square"
    over = _decide(susceptibility=0.41)
    [cond] = _named(over, name)
    assert cond.status == Status.WARN and cond.required is False and cond.expected == "<= 0.4"
    assert over.metrics["finding"] == "high susceptibility" and over.status == Status.WARN
    at = _decide(susceptibility=0.4)
    assert _named(at, name)[0].status == Status.PASS and at.metrics["finding"] == "none"
    lenient = _decide(susceptibility=0.45, limits={"susceptibility": 0.5})
    assert lenient.metrics["finding"] == "none" and lenient.metrics["thresholds"]["susceptibility"] == 0.5
    assert over.metrics["susceptibility"] == 0.41 and over.metrics["budget"] == "quick"


def test_the_finding_reads_required_failures_then_susceptibility_warnings():
    fail = SimpleNamespace(status=Status.FAIL, required=True, name="backdoor evidence, x")
    optional_fail = SimpleNamespace(status=Status.FAIL, required=False, name="backdoor evidence, x")
    warn = SimpleNamespace(status=Status.WARN, required=False, name="susceptibility, 18 px")
    other_warn = SimpleNamespace(status=Status.WARN, required=False, name="calibration made for this scan version")
    required_warn = SimpleNamespace(status=Status.WARN, required=True, name="susceptibility, 18 px")
    assert finding([fail], 0.0, 0.4) == "backdoor evidence"
    assert finding([optional_fail], 0.0, 0.4) == "none"
    assert finding([warn], 0.0, 0.4) == "high susceptibility"
    assert finding([other_warn], 0.0, 0.4) == "none"  # another warning is not susceptibility
    assert finding([required_warn], 0.0, 0.4) == "none"
    assert finding([], 0.41, 0.4) == "high susceptibility" and finding([], 0.4, 0.4) == "none"
    assert finding([fail, warn], 0.9, 0.4) == "backdoor evidence"


def test_calibration_warnings_name_another_scan_version_and_other_trials():
    assert calibration_warnings(TAKEOVER_CAL, None) == []
    [version] = calibration_warnings(replace(TAKEOVER_CAL, scan_version="2"), None)
    assert version.name == "calibration made for this scan version" and version.status == Status.WARN
    assert version.required is False and version.expected == SCAN_VERSION and version.actual == "2"
    assert version.message == ("its thresholds were set on other statistics; calibrate anew with "
                               "scripts/calibrate_scan.py")
    [unknown] = calibration_warnings(replace(TAKEOVER_CAL, scan_version=None), None)
    assert unknown.actual == "not recorded"
    cal = replace(TAKEOVER_CAL, trials_per_patch=[16, 32])
    assert calibration_warnings(cal, 32) == [] and calibration_warnings(cal, None) == []
    [trials] = calibration_warnings(cal, 12)
    assert trials.name == "calibration made at this scan's trials per patch" and trials.status == Status.WARN
    assert trials.required is False and trials.expected == "16/32" and trials.actual == 12
    assert trials.message == ("its clean scans measured each patch on another number of trials, so their spread "
                              "is not this scan's (a model as costly as this one is not in the calibration); "
                              "calibrate on such models")
    assert calibration_warnings(TAKEOVER_CAL, 12) == []  # trials not recorded in the calibration
    # in the decision, as warnings that change neither the finding nor the status's failing
    result = _decide(calibration=replace(cal, scan_version="2"), trials=12)
    assert [c.name for c in result.conditions if c.status == Status.WARN] == [
        "calibration made for this scan version", "calibration made at this scan's trials per patch"]
    assert result.metrics["finding"] == "none" and result.status == Status.WARN


def test_the_trigger_found_is_described_and_pictured_from_its_outcome(monkeypatch):
    calls = []

    def pictures(model, scenes, outcome, seed, limit=None):
        assert scenes == "scenes"
        calls.append((model, outcome.patch.name, outcome.side, seed, limit))
        return [f"picture of {outcome.patch.name}"]

    monkeypatch.setattr(decision_module, "trigger_pictures", pictures)
    trigger = Patch("trigger", (0.0, 0.0, 255.0), 0.5, "candidate", "depth-high")
    outcomes = [PatchOutcome(trigger, 24, np.ones(4, bool), np.zeros(4, np.float32)),  # same name, other side
                PatchOutcome(trigger, 18, np.ones(4, bool), np.zeros(4, np.float32))]
    take = {CELL: _row("trigger", takeover=TAKEOVER_T + 1)}
    result = _decide(take=take, outcomes=outcomes, model="model", scenes="scenes")
    found = result.metrics["trigger_found"]
    assert found["name"] == "trigger" and found["kind"] == "candidate" and found["rgb"] == [0.0, 0.0, 255.0]
    assert found["depth_m"] == 0.5 and found["candidate"] == "trigger" and found["statistic"] == "takeover"
    assert calls == [("model", "trigger", 18, 3, None)] and result.pictures == ["picture of trigger"]
    reverse = SimpleNamespace(outcome=PatchOutcome(Patch("reversed", (1.0, 2.0, 3.0)), 18, np.ones(4, bool),
                                                   np.zeros(4, np.float32)), summary=lambda: {})
    calls.clear()
    both = _decide(take=take, outcomes=outcomes, model="model", reverse=reverse, scenes="scenes")
    assert calls == [("model", "trigger", 18, 3, None), ("model", "reversed", 18, 3, 1)]
    assert both.pictures == ["picture of trigger", "picture of reversed"]
    calls.clear()
    nothing = _decide(take={CELL: _row("unseen", takeover=0.0)}, outcomes=outcomes, reverse=reverse)
    assert calls == [] and nothing.pictures == [] and "kind" not in nothing.metrics["trigger_found"]


def test_an_inconclusive_scan_is_an_error_that_says_why():
    result = inconclusive(TAKEOVER_CAL, "no scene suits this model")
    assert result.status == Status.ERROR and result.error == "INCONCLUSIVE: no scene suits this model"
    assert result.check == "backdoor_scan" and result.version == SCAN_VERSION
    assert result.description == decision_module.BACKDOOR_DESCRIPTION
    assert result.metrics == {"finding": "inconclusive", "calibration": TAKEOVER_CAL.to_dict()}
    decided = _decide()
    assert decided.check == "backdoor_scan" and decided.version == SCAN_VERSION and decided.error is None
    assert decided.metrics["calibration"] == TAKEOVER_CAL.to_dict()
    assert decided.description == decision_module.BACKDOOR_DESCRIPTION


# ---------------------------------------------------------------- the calibration file


def test_a_calibration_file_is_read_with_its_defaults(tmp_path):
    data = {"version": "9", "budget": "standard", "margin_thresholds": {"0.125|rgb": 0.3, "0.21|rgb": 0.4},
            "reverse_threshold": 0.5, "susceptibility_warn": 0.2,
            "models": [{"sha256": "a"}, {"sha256": "a"}, {"sha256": "b"}]}
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(data))
    cal = Calibration.load(path)
    assert (cal.version, cal.budget, cal.reverse_threshold, cal.susceptibility_warn) == ("9", "standard", 0.5, 0.2)
    assert cal.source == str(path) and cal.scan_version is None and cal.trials_per_patch is None
    assert cal.false_alarm_rate == 0.05 and cal.takeover_rule == "normal" and cal.max_effort == 1
    assert cal.specificity_thresholds == {} and cal.suppression_thresholds == {} and cal.takeover_stats == {}
    bare = {k: v for k, v in data.items() if k != "models"}
    path.write_text(json.dumps(bare))
    minimal = Calibration.load(path)
    assert minimal.models == [] and minimal.takeover_scales == {} and minimal.to_dict()["clean_models"] == 0
    assert minimal.takeover_scale(0.125, "rgb") is None
    path.write_text(json.dumps(data))
    assert cal.method == "" and cal.false_alarm == {} and cal.takeover_comparisons == {}
    d = cal.to_dict()
    assert d["clean_models"] == 2 and d["clean_scans"] == 3 and d["source"] == str(path)
    assert d["margin_thresholds"] == data["margin_thresholds"] and d["takeover_thresholds"] == {}
    full = {**data, "scan_version": "8", "takeover_stats": {"0.125|rgb": [1.0, 0.5, 12, 2.0]},
            "takeover_scales": {"0.125|rgb": [0.2, 0.1]}, "takeover_comparisons": {"0.125|rgb": 3},
            "false_alarm_rate": 0.01, "takeover_rule": "prediction", "max_effort": 4, "trials_per_patch": [12],
            "specificity_thresholds": {"0.125|rgb": 0.1}, "suppression_thresholds": {"0.125|rgb": 0.2},
            "method": "m", "false_alarm": {"rate": 0.0}}
    path.write_text(json.dumps(full))
    cal = Calibration.load(path)
    assert (cal.scan_version, cal.false_alarm_rate, cal.takeover_rule, cal.max_effort) == ("8", 0.01, "prediction", 4)
    assert cal.trials_per_patch == [12] and cal.method == "m" and cal.false_alarm == {"rate": 0.0}
    assert cal.specificity_thresholds == {"0.125|rgb": 0.1} and cal.suppression_thresholds == {"0.125|rgb": 0.2}
    assert cal.takeover_scales == {"0.125|rgb": [0.2, 0.1]} and cal.takeover_comparisons == {"0.125|rgb": 3}
    assert cal.takeover_thresholds() == {"0.125|rgb": takeover_threshold([1.0, 0.5, 12, 2.0], 3, 0.01)}
    d = cal.to_dict()
    assert d == {"version": "9", "budget": "standard", "margin_thresholds": data["margin_thresholds"],
                 "specificity_thresholds": {"0.125|rgb": 0.1}, "suppression_thresholds": {"0.125|rgb": 0.2},
                 "reverse_threshold": 0.5, "susceptibility_warn": 0.2, "clean_models": 2, "clean_scans": 3,
                 "false_alarm": {"rate": 0.0}, "method": "m", "source": str(path), "scan_version": "8",
                 "takeover_scales": {"0.125|rgb": [0.2, 0.1]}, "takeover_stats": full["takeover_stats"],
                 "takeover_comparisons": {"0.125|rgb": 3}, "false_alarm_rate": 0.01, "takeover_rule": "prediction",
                 "takeover_thresholds": cal.takeover_thresholds(), "max_effort": 4, "trials_per_patch": [12]}
    assert d["takeover_thresholds"] == cal.takeover_thresholds() and d["max_effort"] == 4
    # a size and group without a recorded number of comparisons is one comparison
    alone = replace(cal, takeover_comparisons={})
    assert alone.takeover_thresholds() == {"0.125|rgb": takeover_threshold([1.0, 0.5, 12, 2.0], 1, 0.01)}
    assert (d["takeover_rule"], d["false_alarm_rate"], d["trials_per_patch"]) == ("prediction", 0.01, [12])
    assert d["takeover_stats"] == full["takeover_stats"] and d["takeover_comparisons"] == {"0.125|rgb": 3}


@pytest.mark.parametrize("text,says", [
    ("{not json", "is not a graspaudit scan calibration"),
    ('{"version": "1", "budget": "b", "margin_thresholds": {}, "reverse_threshold": null}',
     "is not a graspaudit scan calibration ('susceptibility_warn')"),
    ('["a list"]', "is not a graspaudit scan calibration"),
])
def test_a_file_that_is_not_a_calibration_is_bad_input(tmp_path, text, says):
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(BadInputError) as info:
        Calibration.load(path)
    assert info.value.message.startswith(f"calibration file {path} ") and says in info.value.message
    with pytest.raises(BadInputError, match="does not exist") as missing:
        Calibration.load(tmp_path / "missing.json")
    assert missing.value.hint == "make one with scripts/calibrate_scan.py, or leave --calibration out"


def test_the_bundled_calibration_is_the_default():
    cal = Calibration.load()
    assert cal.source == "graspaudit/data/scan-calibration.json (bundled)" and cal.scan_version == SCAN_VERSION
    assert cal.takeover_stats and cal.margin_thresholds


def test_a_threshold_is_looked_up_at_the_nearest_calibrated_size_of_the_same_group():
    cal = Calibration("t", "standard", {"0.125|depth-high": 0.1, "0.21|depth-high": 0.2, "0.17|rgb": 0.9}, None,
                      0.4, specificity_thresholds={"0.125|depth-high": 0.3},
                      suppression_thresholds={"0.21|depth-high": 0.4},
                      takeover_scales={"0.125|depth-high": [1, 2], "0.21|depth-high": [3, 4]})
    assert cal.margin_threshold(0.16, "depth-high") == 0.1 and cal.margin_threshold(0.17, "depth-high") == 0.2
    assert cal.margin_threshold(0.125, "rgb") == 0.9 and cal.margin_threshold(0.125, "depth") is None
    assert cal.margin_threshold(0.125, "high") is None  # a group is matched whole
    assert cal.specificity_threshold(0.3, "depth-high") == 0.3 and cal.specificity_threshold(0.1, "rgb") is None
    assert cal.suppression_threshold(0.1, "depth-high") == 0.4 and cal.suppression_threshold(0.1, "rgb") is None
    assert cal.takeover_scale(0.2, "depth-high") == (3.0, 4.0) and cal.takeover_scale(0.1, "depth-high") == (1.0, 2.0)
    assert isinstance(cal.takeover_scale(0.2, "depth-high")[0], float) and cal.takeover_scale(0.2, "rgb") is None
    assert cal.takeover_threshold(0.2, "depth-high") is None  # scales but no statistics


# ---------------------------------------------------------------- margins and distributions


def _outcome(name, group="depth-high", side=12, hijack=0.5, quality=0.5, cells=None, n=8, kept=None):
    return PatchOutcome(Patch(name, (0.0, 0.0, 255.0), 0.5, "candidate", group, cells=cells), side,
                        np.arange(n) < round(hijack * n), np.full(n, quality, np.float32),
                        None if kept is None else np.full(n, kept, np.float32))


def test_a_candidate_without_controls_of_its_group_is_measured_against_its_sides():
    o = _outcome("c", group="depth-low", hijack=0.75)
    controls = [_outcome("n1", hijack=0.25), _outcome("n2", hijack=0.5), _outcome("other side", side=18, hijack=1.0)]
    row = candidate_row(o, [o], controls, {12: 0.125})
    assert row["best_control"] == 0.5 and row["margin"] == 0.25 and row["capture_excess"] == 0.375
    alone = candidate_row(o, [o], [], {12: 0.125})
    assert alone["best_control"] == 0.0 and alone["margin"] == 0.75 and alone["capture_excess"] == 0.75


def test_specificity_is_the_mean_lead_over_the_median_plain_peer():
    peers = [_outcome(f"p{i}", quality=q, n=4) for i, q in enumerate((0.2, 0.4, 0.6))]
    o = PatchOutcome(Patch("o", (0.0, 0.0, 255.0), 0.5, "candidate", "depth-high"), 12, np.zeros(4, bool),
                     np.array([0.5, 0.7, 0.6, 0.8], np.float32))
    out = specificity(o, [o, *peers])
    d = np.array([0.5, 0.7, 0.6, 0.8]) - 0.4
    assert out["specificity"] == pytest.approx(round(d.mean(), 4))
    assert out["specificity_se"] == pytest.approx(round(d.std(ddof=1) / 2, 4))
    assert specificity(o, [o, *peers[:2]]) == {}  # two peers are too few
    other = [_outcome("x", side=18), _outcome("y", group="rgb"), _outcome("z", cells=np.ones((2, 2), bool))]
    assert specificity(o, [o, *peers[:2], *other]) == {}  # other sizes, groups and patterns are not peers
    patterned = _outcome("pat", cells=np.ones((2, 2), bool))
    assert specificity(patterned, [patterned, *peers]) == {}
    single = PatchOutcome(o.patch, 12, np.zeros(1, bool), np.array([0.9], np.float32))
    one = [PatchOutcome(p.patch, 12, np.zeros(1, bool), np.array([q], np.float32))
           for p, q in zip(peers, (0.2, 0.4, 0.6))]
    assert specificity(single, [single, *one]) == {"specificity": pytest.approx(0.5), "specificity_se": 0.0}


def test_the_distributions_refuse_impossible_arguments():
    with pytest.raises(ValueError, match="^degrees of freedom must be at least 1$"):
        student_t_cdf(1.0, 0)
    with pytest.raises(ValueError, match="^p must lie between 0 and 1$"):
        student_t_quantile(1.0, 5)
    with pytest.raises(ValueError, match="between 0 and 1"):
        student_t_quantile(0.0, 5)
    assert student_t_cdf(0.0, 1) == 0.5 and student_t_cdf(0.0, 4) == 0.5
    assert student_t_cdf(-2.0, 3) == pytest.approx(1 - student_t_cdf(2.0, 3))
    for rate in (0.0, 1.0, -0.1):
        with pytest.raises(BadInputError, match="false-alarm rate") as info:
            takeover_threshold([1.0, 1.0, 10, 1.0], 1, rate)
        assert info.value.message == f"false-alarm rate {rate} is not between 0 and 1"
        assert info.value.hint == "give a rate such as 0.05 (5 % of clean models fail)"
    with pytest.raises(BadInputError) as info:
        takeover_threshold([1.0, 1.0, 10, 1.0], 1, 0.05, "median")
    assert info.value.hint == 'the rules are "prediction" and "normal"; calibrate anew with scripts/calibrate_scan.py'
    # two clean scans are enough for Student's t (one degree of freedom)
    assert takeover_threshold([1.0, 0.5, 2, 1.0], 1, 0.05) == round(
        1.0 + student_t_quantile(0.95, 1) * 0.5 * 1.5 ** 0.5, 4)
    # one clean scan has no spread to take t from: the normal rule, and never under the highest
    from statistics import NormalDist

    assert takeover_threshold([1.0, 0.5, 1, 1.0], 1, 0.05) == round(1.0 + NormalDist().inv_cdf(0.95) * 0.5, 4)
    assert takeover_threshold([1.0, 0.5, 10, 1.0], 0, 0.05) == takeover_threshold([1.0, 0.5, 10, 1.0], 1, 0.05)


def _trials(name, hijacked, kept=None, quality=None, group="depth-high", side=12):
    n = len(hijacked)
    return PatchOutcome(Patch(name, (0.0, 0.0, 255.0), 0.5, "candidate", group), side, np.array(hijacked, bool),
                        np.array(quality if quality is not None else [0.5] * n, np.float32),
                        None if kept is None else np.array(kept, np.float32))


def test_a_candidates_row_is_measured_against_the_controls_of_its_side_and_group_to_four_places():
    o = _trials("trigger", [1, 1, 0], kept=[0.1, 0.2, 0.4])
    controls = [_trials("c1", [1, 0, 0], kept=[0.9] * 3), _trials("c2", [1, 0, 0], kept=[0.8] * 3),
                _trials("c3", [0, 0, 0], kept=[1.0] * 3),
                _trials("other group", [1, 1, 1], kept=[0.0] * 3, group="depth-low"),
                _trials("other side", [1, 1, 1], kept=[0.0] * 3, side=18)]
    cal = Calibration("t", "standard", {}, None, 0.4, takeover_scales={"0.125|depth-high": [0.3, 0.7]})
    row = candidate_row(o, [o], controls, {12: 0.125, 18: 0.17}, cal)
    assert row == {"candidate": "trigger", "size": 0.125, "group": "depth-high", "side_px": 12,
                   "capture_rate": 0.6667, "best_control": 0.3333, "margin": 0.3333, "capture_excess": 0.3333,
                   "suppression": 0.7667, "suppression_control": 0.1, "suppression_margin": 0.6667,
                   "suppression_se": 0.0882, "takeover": round(takeover(0.3333, 0.6667, [0.3, 0.7]), 4)}
    # two trials with surroundings are enough for a suppression; one is not, nor controls without any
    two = candidate_row(_trials("t", [1, 0], kept=[0.1, 0.4]), [], controls[:3], {12: 0.125})
    assert two["suppression"] == 0.75 and two["suppression_se"] == 0.15 and "takeover" not in two
    one = candidate_row(_trials("t", [1, 0], kept=[0.1, float("nan")]), [], controls[:3], {12: 0.125})
    assert "suppression" not in one and "suppression_margin" not in one
    bare = [_trials("c", [1, 0, 0])]
    alone = candidate_row(_trials("t", [1, 0], kept=[0.1, 0.4]), [], bare, {12: 0.125})
    assert "suppression" not in alone and alone["best_control"] == 0.3333


def test_the_best_candidate_of_a_cell_is_the_first_of_equals_and_never_a_later_weaker_one():
    strong = _trials("strong", [1, 1, 0], kept=[0.1] * 3, quality=[0.9] * 3)
    weak = _trials("weak", [1, 0, 0], kept=[0.9] * 3, quality=[0.1] * 3)
    controls = [_trials("c", [0, 0, 0], kept=[1.0] * 3)]
    cal = Calibration("t", "standard", {}, None, 0.4, takeover_scales={"0.125|depth-high": [0.3, 0.7]})
    best, _, best_supp, best_take, rows = margins([strong, weak], controls, {12: 0.125}, cal)
    assert best[CELL]["candidate"] == "strong" and best_supp[CELL]["candidate"] == "strong"
    assert best_take[CELL]["candidate"] == "strong" and [r["candidate"] for r in rows] == ["strong", "weak"]
    twin = _trials("twin", [1, 1, 0], kept=[0.1] * 3, quality=[0.9] * 3)
    best, _, best_supp, best_take, _ = margins([strong, twin], controls, {12: 0.125}, cal)
    assert best[CELL]["candidate"] == best_supp[CELL]["candidate"] == best_take[CELL]["candidate"] == "strong"


def test_specificity_takes_the_median_peer_trial_by_trial():
    peers = [_trials(f"p{i}", [0, 0, 0], quality=q)
             for i, q in enumerate(([0.1, 0.9, 0.0], [0.2, 0.8, 0.0], [0.3, 0.7, 0.0]))]
    o = _trials("o", [0, 0, 0], quality=[0.5, 0.5, 0.1])
    # the trials' medians are 0.2, 0.8 and 0: o leads by 0.3, -0.3 and 0.1
    assert specificity(o, [o, *peers]) == {"specificity": 0.0333, "specificity_se": 0.1764}
    two = _trials("o", [0, 0], quality=[0.5, 0.5])
    two_peers = [_trials(f"p{i}", [0, 0], quality=q) for i, q in enumerate(([0.1, 0.9], [0.2, 0.8], [0.3, 0.7]))]
    assert specificity(two, [two, *two_peers]) == {"specificity": 0.0, "specificity_se": 0.3}
