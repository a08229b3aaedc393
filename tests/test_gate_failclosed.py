"""The gate fails closed: whatever a check or scenario does, it is that check's ERROR, the
report is written and the gate exits 5; a policy cannot quietly judge nothing."""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import time
import types
from pathlib import Path

import numpy as np
import pytest

from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.gate import run_gate
from graspaudit.gate.isolation import FORKS
from graspaudit.hookspecs import hookimpl
from graspaudit.models.registry import LoadOptions
from graspaudit.gate.policy import Policy, load_policy
from graspaudit.results import Check, CheckResult, Condition, Picture, Status
from graspaudit.testing import plugin_registered, run_cli
from tests.test_gate import DEMO, checks, write_policy  # noqa: F401 - checks is a fixture

needs_fork = pytest.mark.skipif(not FORKS, reason="checks run in-process where there is no fork")


def _passing(name: str, **extra) -> CheckResult:
    return CheckResult(name, "1", [Condition("fine", "true", True, Status.PASS)], **extra)


def _exits(context):
    raise SystemExit(0)


def _interrupts(context):
    raise KeyboardInterrupt


def _returns_none(context):
    return None


def _hangs(context):
    time.sleep(120)


def _segfaults(context):
    os.kill(os.getpid(), signal.SIGSEGV)


def _ends_quietly(context):
    os._exit(0)


def _impersonates(context):
    return _passing("file_safety")


def _bad_status(context):
    return CheckResult("test_bad_status", "1", [Condition("fine", "true", True, "PASS")])


def _stage_impersonates(context):
    context["stage_results"].append(_passing("file_safety"))
    return _passing("test_stage_impostor")


class _AlwaysPasses(CheckResult):
    @property
    def status(self):
        return Status.PASS


def _subclass(context):
    return _AlwaysPasses("test_subclass", "1", error="hidden")


def _big_picture(context):
    image = np.random.default_rng(0).integers(0, 256, (1500, 2000, 3), dtype=np.uint8)
    return _passing("test_big_picture", pictures=[Picture("noise", image, "1500 x 2000")],
                    metrics={"mean": float(image.mean()), "shape": image.shape, "path": Path("/x")})


def _parallel(context):
    import torch

    (torch.ones(1 << 20) * 2).sum()  # split among the threads: it hangs where OpenMP's pool did not survive a fork
    return _passing("test_parallel", metrics={"threads": torch.get_num_threads()})


HOSTILE = {"test_parallel": _parallel, "test_exits": _exits, "test_interrupts": _interrupts, "test_returns_none": _returns_none,
           "test_hangs": _hangs, "test_segfaults": _segfaults, "test_ends_quietly": _ends_quietly,
           "test_impersonates": _impersonates, "test_bad_status": _bad_status,
           "test_stage_impostor": _stage_impersonates, "test_subclass": _subclass, "test_big_picture": _big_picture}

hostile_checks = types.ModuleType("failclosed_test_checks")


@hookimpl
def register_checks(register):
    for name, run in HOSTILE.items():
        register(Check(name, f"misbehaves: {run.__name__}", run,
                       timeout_s={"test_hangs": 1.0, "test_parallel": 30.0}.get(name, 600.0)))


hostile_checks.register_checks = register_checks


@pytest.fixture
def hostile():
    with plugin_registered(hostile_checks, "failclosed_test_checks") as registry:
        yield registry


def gate_reports(tmp_path: Path, policy: Path):
    """The gate with every report format to a file; the JSON report and the click result."""
    out = {name: tmp_path / f"gate.{name}" for name in ("json", "junit", "sarif", "html")}
    args = [a for name, path in out.items() for a in ("--format", name, "--output", str(path))]
    result = run_cli(["gate", str(DEMO), "--policy", str(policy), *args])
    assert "Traceback" not in result.output and "internal error" not in result.output, result.output
    for name, path in out.items():
        assert path.is_file() and path.stat().st_size > 0, name
    return result, json.loads(out["json"].read_text())


def by_name(report: dict) -> dict[str, dict]:
    return {c["check"]: c for c in report["checks"]}


@needs_fork
@pytest.mark.parametrize("name, words", [
    ("test_exits", ["SystemExit: 0", "tried to stop graspaudit"]),
    ("test_interrupts", ["KeyboardInterrupt", "tried to stop graspaudit"]),
    ("test_returns_none", ["returned None, not a CheckResult"]),
    ("test_hangs", ["did not finish within its time limit of 1 s", "[timeout_s]"]),
    ("test_segfaults", ["killed by SIGSEGV (11)", "native crash"]),
    ("test_ends_quietly", ["ended with status 0 without sending back a result"]),
    ("test_impersonates", ["a result named 'file_safety', not 'test_impersonates'"]),
    ("test_bad_status", ["status 'PASS'", "not a Status"]),
    ("test_stage_impostor", ["a stage named 'file_safety'"]),
    ("test_subclass", ["not a CheckResult"]),
])
def test_a_misbehaving_required_check_is_its_own_error_and_the_report_is_written(tmp_path, hostile, name, words):
    policy = write_policy(tmp_path, f'checks = ["file_safety", "{name}"]\nwarn_only = true\n')
    result, report = gate_reports(tmp_path, policy)
    assert result.exit_code == ExitCode.INCOMPLETE, result.output
    assert report["exit_code"] == 5 and report["verdict"] == "ERROR"
    checks = by_name(report)
    assert list(checks) == ["file_safety", name]  # no impostor in the report, no check missing
    assert checks["file_safety"]["status"] == "PASS"
    assert checks[name]["status"] == "ERROR" and checks[name]["conditions"] == []
    assert all(word in checks[name]["error"] for word in words), checks[name]["error"]
    assert report["config"]["isolation"].startswith("process:")
    assert report["config"]["timeout_s"][name] == (1.0 if name == "test_hangs" else 600.0)


@needs_fork
def test_the_policy_sets_a_checks_time_limit(tmp_path, hostile):
    policy = write_policy(tmp_path, 'checks = ["test_hangs", "test_pass"]\n[timeout_s]\ntest_hangs = 0.5\n'
                                    'test_pass = 30\n')
    with plugin_registered(__import__("tests.test_gate", fromlist=["gate_checks"]).gate_checks, "gate_test_checks"):
        result, report = gate_reports(tmp_path, policy)
    assert result.exit_code == ExitCode.INCOMPLETE
    assert "within its time limit of 0.5 s" in by_name(report)["test_hangs"]["error"]
    assert by_name(report)["test_pass"]["status"] == "PASS"  # the gate went on after the hang
    assert report["config"]["timeout_s"] == {"test_hangs": 0.5, "test_pass": 30.0}
    assert report["config"]["policy"]["timeout_s"] == {"test_hangs": 0.5, "test_pass": 30.0}


def _scenario_exits(*args, **kwargs):
    raise SystemExit(0)


@needs_fork
@pytest.mark.parametrize("misbehaviour, says", [
    (lambda *args, **kwargs: os.kill(os.getpid(), signal.SIGSEGV),
     "did not run to a verdict: its process was killed by SIGSEGV (11): a native crash"),
    (lambda *args, **kwargs: time.sleep(120), "did not finish within its time limit of 0.5 s"),
    (_scenario_exits, "crashed: SystemExit: 0"),
    (lambda *args, **kwargs: _passing("file_safety"), "is named 'file_safety', which is not a scenario's"),
])
def test_a_required_scenario_that_crashes_hangs_or_impersonates_is_an_error(tmp_path, checks, monkeypatch,
                                                                             misbehaviour, says):
    import graspaudit.scenarios

    monkeypatch.setattr(graspaudit.scenarios, "scenario_result", misbehaviour)
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\nscenarios = ["hand_near_object"]\n'
                                    '[timeout_s]\n"scenario:hand_near_object" = 0.5\n')
    result, report = gate_reports(tmp_path, policy)
    assert result.exit_code == ExitCode.INCOMPLETE
    assert list(by_name(report)) == ["test_pass", "scenario:hand_near_object"]
    scenario = by_name(report)["scenario:hand_near_object"]
    assert scenario["status"] == "ERROR"
    assert scenario["error"].startswith("required scenario 'hand_near_object'") and says in scenario["error"], \
        scenario["error"]
    assert report["config"]["timeout_s"]["scenario:hand_near_object"] == 0.5


def test_a_required_scenarios_default_time_limit_is_in_the_report(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\nscenarios = ["no_such_scenario"]\n')
    result, report = gate_reports(tmp_path, policy)
    assert result.exit_code == ExitCode.INCOMPLETE
    assert report["config"]["timeout_s"] == {"test_pass": 600.0, "scenario:no_such_scenario": 1800.0}


@needs_fork
def test_a_large_picture_and_odd_metrics_come_back_from_the_child(hostile):
    policy = Policy(checks=("test_big_picture",))
    report, refusal = run_gate(DEMO, LoadOptions(), policy, dt.date.today(), hostile)
    inline, _ = run_gate(DEMO, LoadOptions(), policy, dt.date.today(), hostile, isolate=False)
    assert refusal is None and report.exit_code == ExitCode.OK
    (result,) = report.checks
    expected = np.random.default_rng(0).integers(0, 256, (1500, 2000, 3), dtype=np.uint8)
    assert result.pictures[0].image.shape == (1500, 2000, 3) and np.array_equal(result.pictures[0].image, expected)
    assert result.to_dict() == inline.checks[0].to_dict()  # what the JSON shows is what an in-process run shows
    assert result.to_dict()["metrics"] == {"mean": float(expected.mean()), "shape": [1500, 2000, 3], "path": "/x"}


@needs_fork
def test_a_forked_check_runs_torch_whatever_the_gates_process_ran_before(hostile):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        (torch.ones(1 << 20) * 2).sum()  # starts this process's OpenMP pool, which a fork does not survive
        report, _ = run_gate(DEMO, LoadOptions(), Policy(checks=("test_parallel",)), dt.date.today(), hostile)
        assert torch.get_num_threads() == 2  # the gate gives its threads back
    finally:
        torch.set_num_threads(before)
    (result,) = report.checks
    assert result.status is Status.PASS, result.error  # one thread in the child, not a hang
    assert result.metrics["threads"] == 1


def test_in_process_where_there_is_no_fork_the_same_checks_hold(hostile):
    policy = Policy(
        checks=("file_safety", "test_exits", "test_returns_none", "test_impersonates", "test_bad_status"))
    report, _ = run_gate(DEMO, LoadOptions(), policy, dt.date.today(), hostile, isolate=False)
    assert [c.check for c in report.checks] == list(policy.checks)
    assert [c.status for c in report.checks] == [Status.PASS] + [Status.ERROR] * 4
    assert report.exit_code == ExitCode.INCOMPLETE
    assert "SystemExit: 0" in report.checks[1].error and "returned None" in report.checks[2].error
    assert report.config["isolation"].startswith("in-process:") and "not enforced" in report.config["isolation"]


@needs_fork
def test_isolated_and_in_process_reports_are_the_same(tmp_path, checks):
    policy = load_policy(write_policy(tmp_path, 'checks = ["file_safety", "test_pass", "test_fail"]\n'
                                                'optional_checks = ["test_warn"]\nseed = 5\n'), tmp_path, checks)
    isolated, _ = run_gate(DEMO, LoadOptions(), policy, dt.date.today(), checks)
    inline, _ = run_gate(DEMO, LoadOptions(), policy, dt.date.today(), checks, isolate=False)
    assert [c.to_dict() for c in isolated.checks] == [c.to_dict() for c in inline.checks]
    assert isolated.checks[1].metrics["draw"] == float(np.random.default_rng(5).random())


# ---------------------------------------------------------------- the policy judges something


@pytest.mark.parametrize("text, words", [
    ('checks = ["test_fail"]\n[limits.test_fail]\nmax_rate = inf\n', ["limits.test_fail.max_rate is inf",
                                                                      "not a finite number"]),
    ('checks = ["test_fail"]\n[limits.test_fail]\nmax_rate = nan\n', ["limits.test_fail.max_rate is nan"]),
    ('checks = ["test_fail"]\n[limits.test_fail]\nmax_rate = 1e300\n', ["limits.test_fail.max_rate is 1e+300",
                                                                        "outside"]),
    ('checks = ["backdoor_scan"]\n[limits.backdoor_scan]\nfalse_alarm_rate = 0.0\n',
     ["limits.backdoor_scan.false_alarm_rate is 0.0, outside 1e-06 to 0.5"]),
    ('checks = ["backdoor_scan"]\n[limits.backdoor_scan]\nsusceptibility = 5\n',
     ["limits.backdoor_scan.susceptibility is 5, outside 0 to 1"]),
    ("seed = -1\n", ["seed is -1", "from 0 to 4294967295"]),
    ("seed = 4294967296\n", ["seed is 4294967296"]),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\nexpires = 9999-12-31\n',
     ["waivers[1].expires 9999-12-31 is more than 365 days ahead", "max_waiver_days"]),
    ('checks = ["test_pass"]\nmax_waiver_days = 30\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\n'
     "expires = 2027-02-01\n", ["waivers[1].expires 2027-02-01 is more than 30 days ahead"]),
    ("max_waiver_days = 0\n", ["max_waiver_days is 0", "from 1 to 3650"]),
    ("max_waiver_days = 100000\n", ["max_waiver_days is 100000"]),
    ('max_waiver_days = "forever"\n', ["max_waiver_days must be an integer"]),
    ('checks = ["test_pass"]\n[timeout_s]\ntest_pass = 0\n', ["timeout_s.test_pass is 0"]),
    ('checks = ["test_pass"]\n[timeout_s]\ntest_pass = inf\n', ["timeout_s.test_pass is inf"]),
    ('checks = ["test_pass"]\n[timeout_s]\ntest_pas = 10\n', ["unknown key timeout_s.test_pas", "test_pass"]),
    ('checks = ["test_pass"]\ntimeout_s = 10\n', ["timeout_s must be a table"]),
])
def test_a_policy_that_would_judge_nothing_is_bad_input(tmp_path, checks, text, words):
    with pytest.raises(BadInputError) as raised:
        load_policy(write_policy(tmp_path, text), tmp_path, checks, today=dt.date(2026, 12, 20))
    line = raised.value.one_line()
    assert "\n" not in line and all(word in line for word in words), line


def test_an_explicit_horizon_allows_a_longer_waiver(tmp_path, checks):
    text = ('checks = ["test_pass"]\nmax_waiver_days = 1000\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\n'
            "expires = 2028-12-31\n")
    policy = load_policy(write_policy(tmp_path, text), tmp_path, checks, today=dt.date(2026, 12, 20))
    assert policy.max_waiver_days == 1000 and policy.waivers[0].expires == dt.date(2028, 12, 31)
    assert policy.to_dict()["max_waiver_days"] == 1000
    # the horizon is counted from the day the gate runs: exactly 365 days ahead is allowed by default
    edge = 'checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\nexpires = 2027-12-20\n'
    assert load_policy(write_policy(tmp_path, edge, "edge.toml"), tmp_path, checks,
                       today=dt.date(2026, 12, 20)).max_waiver_days == 365


def test_a_negative_seed_on_the_command_line_is_one_line_error(tmp_path, checks):
    result = run_cli(["gate", str(DEMO), "--policy", str(write_policy(tmp_path, 'checks = ["test_pass"]\n')),
                      "--seed", "-3"])
    assert result.exit_code == ExitCode.BAD_INPUT and "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--seed is -3" in lines[0], lines


def test_an_inf_limit_on_the_command_line_gate_is_one_line_error(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_fail"]\n[limits.test_fail]\nmax_rate = inf\n')
    result = run_cli(["gate", str(DEMO), "--policy", str(policy)])
    assert result.exit_code == ExitCode.BAD_INPUT and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "limits.test_fail.max_rate is inf" in lines[0], lines
