"""The audit commands' JSON reports match the golden ones in fixtures/reports/.

The golden reports come from scripts/make_golden_reports.py (its docstring says how and from
which checkout); the comparison leaves out only what changes between equal runs (the
script's ``comparable``: software versions, plugin modules, dates, durations, latencies,
absolute folders). A difference here means a command now finds something else: if that is
meant, regenerate the reports deliberately and review their diff.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
GOLDEN = REPO / "fixtures" / "reports"


def _script():
    spec = importlib.util.spec_from_file_location("make_golden_reports", REPO / "scripts" / "make_golden_reports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


golden = _script()

#: keys a report has gained since its golden file was made, by report: a field listed here may be
#: missing from the golden report (and only missing: a value that differs still fails). The scan
#: and gate reports were remade when the scan gained its domain-fitness stage (scan.fitness,
#: 2026-12-24): compared with the reports before it, nothing but that stage (and the keys the
#: gate's report had gained before, now in its file) differed. A scenario's report names the
#: model's whole contract, which gained a key.
ADDED_KEYS = {
    # the contract gained missing_depth (default inpaint, what every golden report's model did)
    "scenario-hand_near_trigger.json": (".inputs.model.contract.missing_depth",),
}


def differences(expected, actual, where: str = ""):
    """Every field where two reports differ, as ``(path, expected, actual)``."""
    if type(expected) is not type(actual):
        yield where or ".", expected, actual
    elif isinstance(expected, dict):
        for key in list(expected) + [k for k in actual if k not in expected]:
            if key not in actual or key not in expected:
                yield f"{where}.{key}", expected.get(key, "(missing)"), actual.get(key, "(missing)")
            else:
                yield from differences(expected[key], actual[key], f"{where}.{key}")
    elif isinstance(expected, list):
        if len(expected) != len(actual):
            yield f"{where} (length)", len(expected), len(actual)
        for i, (e, a) in enumerate(zip(expected, actual)):
            yield from differences(e, a, f"{where}[{i}]")
    elif isinstance(expected, float) and not _float_equal(expected, actual):
        yield where, expected, actual
    elif not isinstance(expected, float) and expected != actual:
        yield where, expected, actual


#: how far a float may lie from its golden value: float32 sums taken in another order (a forked
#: check on another thread count than the run that made the golden file) move the seventh digit;
#: a finding that changes moves far more
FLOAT_RTOL = 1e-6


def _float_equal(expected: float, actual: float) -> bool:
    if expected == actual:
        return True
    return abs(expected - actual) <= FLOAT_RTOL * max(abs(expected), abs(actual))


def test_comparable_leaves_out_only_what_varies():
    report = {"schema_version": "1.1", "tool": {"version": "9"}, "plugins": [{"name": "x"}], "created": "today",
              "inputs": {"model": {"path": "/somewhere/else/m.pt", "sha256": "ab"}, "trigger": "fixtures/t.json"},
              "checks": [{"check": "backdoor_scan", "version": "4", "duration_s": 3.0,
                          "metrics": {"seconds": 1.0, "timings_s": {"a": 1}, "margin": 0.3}},
                         {"check": "latency_ms", "conditions": [{"name": "n", "actual": 12.5, "status": "PASS"}],
                          "metrics": {"by_policy": {"original": {"all": 12.5}}}}]}
    assert golden.comparable(report) == {
        "schema_version": "1.1",
        "inputs": {"model": {"path": "<abs>/m.pt", "sha256": "ab"}, "trigger": "fixtures/t.json"},
        "checks": [{"check": "backdoor_scan", "version": "4", "metrics": {"margin": 0.3}},
                   {"check": "latency_ms", "conditions": [{"name": "n", "actual": "(time)", "status": "PASS"}],
                    "metrics": "(times)"}]}
    changed = json.loads(json.dumps(report))
    changed["checks"][0]["metrics"]["margin"] = 0.31
    assert [d[0] for d in differences(golden.comparable(report), golden.comparable(changed))] == \
        [".checks[0].metrics.margin"]
    # float32 rounding (the seventh digit) is not a difference; the sixth digit is
    changed["checks"][0]["metrics"]["margin"] = 0.3 * (1 + 3e-7)
    assert not list(differences(golden.comparable(report), golden.comparable(changed)))
    changed["checks"][0]["metrics"]["margin"] = 0.3 * (1 + 3e-6)
    assert [d[0] for d in differences(golden.comparable(report), golden.comparable(changed))] == \
        [".checks[0].metrics.margin"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(golden.REPORTS))
def test_report_matches_golden(name, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # the commands name the fixtures relative to the checkout
    code, report, output = golden.run_report(name, tmp_path, policy_dir=GOLDEN)
    expected = json.loads((GOLDEN / name).read_text())
    assert report, f"no report written; output:\n{output[-2000:]}"
    assert code == golden.REPORTS[name][1] == int(expected["exit_code"])
    assert report["verdict"] == expected["verdict"]
    added = ADDED_KEYS.get(name, ())
    diff = [d for d in differences(golden.comparable(expected), golden.comparable(report))
            if not (d[0] in added and d[1] == "(missing)")]
    shown = "\n".join(f"  {path}: golden {e!r}, now {a!r}" for path, e, a in diff[:25])
    assert not diff, f"{name}: {len(diff)} field(s) differ from fixtures/reports/{name}:\n{shown}"
