"""``graspaudit gate``: checks from the registry, judged by the policy, one exit code for CI."""

from __future__ import annotations

import datetime as dt
import json
import os
import pickle
import shlex
import types
import zipfile
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from graspaudit.cli.model_commands import BUNDLED_MODEL, bundled
from graspaudit.exitcodes import ExitCode
from graspaudit.hookspecs import hookimpl
from graspaudit.results import Check, CheckResult, Condition, Status, report_schema, threshold
from graspaudit.testing import plugin_registered, run_cli

DEMO = bundled(BUNDLED_MODEL)
#: a waiver date within the policy's horizon (365 days by default) whenever the tests run
LIVE = (dt.date.today() + dt.timedelta(days=90)).isoformat()


# ---------------------------------------------------------------- test checks, PASS to ERROR


def _pass(context):
    """Echoes what the gate put in its context, so tests can see flags and files reach it."""
    result = CheckResult("test_pass", "1", description="always passes", metrics={
        "seed": context["seed"], "budget": context["budget"],
        "data": None if context["data"] is None else Path(context["data"]).name,
        "model": context["model"].name, "model_path": Path(context["model_path"]).name,
        "sha256": context["inspection"]["sha256"], "limits": context["limits"],
        "draw": float(np.random.default_rng(context["seed"]).random())})
    result.conditions = [Condition("always", "true", True, Status.PASS)]
    return result


def _warn(context):
    result = CheckResult("test_warn", "1", description="an optional condition is not met")
    result.conditions = [threshold("drift", 0.3, at_most=0.2, required=False)]
    return result


FAIL_LIMITS = {"max_rate": 0.1}


def _fail(context):
    limits = {**FAIL_LIMITS, **context["limits"]}
    result = CheckResult("test_fail", "1", description="a hazard rate over its limit")
    result.conditions = [threshold("hazard rate", 0.5, at_most=limits["max_rate"]),
                         Condition("other", "true", True, Status.PASS)]
    return result


def _error(context):
    raise RuntimeError("the simulator fell over")


gate_checks = types.ModuleType("gate_test_checks")


@hookimpl
def register_checks(register):
    register(Check("test_pass", "always passes", _pass))
    register(Check("test_warn", "warns", _warn))
    register(Check("test_fail", "fails at the default limit", _fail, limits=dict(FAIL_LIMITS)))
    register(Check("test_error", "crashes", _error))


gate_checks.register_checks = register_checks


@pytest.fixture
def checks():
    with plugin_registered(gate_checks, "gate_test_checks") as registry:
        yield registry


def write_policy(folder: Path, text: str, name: str = "graspaudit.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def gate(policy: Path | None, *args: str, model: Path = DEMO):
    return run_cli(["gate", str(model), *(["--policy", str(policy)] if policy else []), *args])


def gate_json(tmp_path: Path, policy: Path | None, *args: str, name: str = "report.json"):
    out = tmp_path / name
    result = gate(policy, "--format", "json", "--output", str(out), *args)
    assert "Traceback" not in result.output
    return result, json.loads(out.read_text())


def statuses(report: dict) -> dict[str, str]:
    return {c["check"]: c["status"] for c in report["checks"]}


# ---------------------------------------------------------------- exit codes


def test_the_default_policy_requires_file_safety_and_backdoor_scan(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no graspaudit.toml, no pyproject.toml: built-in defaults
    result, report = gate_json(tmp_path, None, "--budget", "quick")
    assert [c["check"] for c in report["checks"]] == ["file_safety", "scan.scenes", "scan.fitness", "scan.candidates",
                                                      "scan.injection", "scan.reverse", "backdoor_scan"]
    assert report["checks"][0]["status"] == "PASS"
    assert report["config"]["policy"]["source"] == "built-in defaults"
    assert report["config"]["policy"]["budget"] == "quick"
    decision = report["checks"][-1]
    assert decision["metrics"]["calibration"]["clean_models"] >= 2
    assert result.exit_code == {"PASS": 0, "WARN": 0, "FAIL": 1}[report["verdict"]], result.output


def test_a_required_check_that_is_not_installed_exits_5(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["file_safety", "test_pass", "no_such_check"]\n')
    result, report = gate_json(tmp_path, policy)
    assert result.exit_code == ExitCode.INCOMPLETE
    assert report["verdict"] == "ERROR" and report["exit_code"] == 5
    assert statuses(report) == {"file_safety": "PASS", "test_pass": "PASS", "no_such_check": "ERROR"}
    assert "required check 'no_such_check' is not installed" in report["checks"][2]["error"]


def test_pass_fail_and_a_crash(tmp_path, checks):
    for names, code in ((["file_safety", "test_pass"], ExitCode.OK), (["test_warn"], ExitCode.OK),
                        (["test_pass", "test_fail"], ExitCode.FAILED),
                        (["test_fail", "test_error"], ExitCode.INCOMPLETE)):
        policy = write_policy(tmp_path, f"checks = {json.dumps(names)}\n")
        result, report = gate_json(tmp_path, policy)
        assert result.exit_code == code, (names, result.output)
        assert report["exit_code"] == code
    assert "RuntimeError: the simulator fell over" in report["checks"][1]["error"]


def test_fail_on_warn_makes_a_warn_fail(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass", "test_warn"]\n')
    assert gate(policy).exit_code == ExitCode.OK
    assert gate(policy, "--fail-on", "warn").exit_code == ExitCode.FAILED
    strict = write_policy(tmp_path, 'checks = ["test_pass", "test_warn"]\nfail_on = "warn"\n', "strict.toml")
    result, report = gate_json(tmp_path, strict)
    assert result.exit_code == ExitCode.FAILED and report["verdict"] == "WARN" and report["exit_code"] == 1
    assert gate(strict, "--fail-on", "fail").exit_code == ExitCode.OK  # the flag wins over the file


def test_warn_only_lets_a_fail_through_loudly_but_not_an_error(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass", "test_fail"]\nwarn_only = true\n')
    result, report = gate_json(tmp_path, policy)
    assert result.exit_code == ExitCode.OK
    assert report["verdict"] == "FAIL" and report["exit_code"] == 0  # reported as it is
    assert "WARN-ONLY MODE" in result.stderr and "FAIL" in result.stderr
    assert gate(policy, "--no-warn-only").exit_code == ExitCode.FAILED
    crashing = write_policy(tmp_path, 'checks = ["test_fail", "test_error"]\nwarn_only = true\n', "crash.toml")
    assert gate(crashing).exit_code == ExitCode.INCOMPLETE
    assert gate(write_policy(tmp_path, 'checks = ["test_fail"]\n', "plain.toml"), "--warn-only").exit_code == 0


def test_optional_checks_only_warn(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\noptional_checks = ["test_fail", "not_written_yet"]\n')
    result, report = gate_json(tmp_path, policy)
    assert result.exit_code == ExitCode.OK, result.output
    assert statuses(report) == {"test_pass": "PASS", "test_fail": "WARN", "not_written_yet": "WARN"}
    hazard = report["checks"][1]["conditions"][0]
    assert hazard["status"] == "WARN" and hazard["message"].startswith("optional check: FAIL reported as WARN")
    assert "optional check 'not_written_yet' is not installed" in report["checks"][2]["conditions"][0]["message"]
    # an optional check that crashes is still an audit that could not run
    crashing = write_policy(tmp_path, 'checks = ["test_pass"]\noptional_checks = ["test_error"]\n', "c.toml")
    assert gate(crashing).exit_code == ExitCode.INCOMPLETE


def test_a_required_scenario_that_cannot_run_makes_the_gate_incomplete(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\nscenarios = ["no_such_scenario"]\n')
    result, report = gate_json(tmp_path, policy, "--warn-only")
    assert result.exit_code == ExitCode.INCOMPLETE
    scenario = report["checks"][-1]
    assert scenario["check"] == "scenario:no_such_scenario" and scenario["status"] == "ERROR"
    assert scenario["error"].startswith("required scenario 'no_such_scenario' could not run")


# ---------------------------------------------------------------- limits, waivers, flags


def test_policy_limits_reach_the_check(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_fail"]\n[limits.test_fail]\nmax_rate = 0.9\n')
    result, report = gate_json(tmp_path, policy)
    assert result.exit_code == ExitCode.OK, result.output
    assert report["checks"][0]["conditions"][0]["expected"] == "<= 0.9"
    assert report["config"]["policy"]["limits"] == {"test_fail": {"max_rate": 0.9}}


WAIVED = """checks = ["test_pass", "test_fail"]
[[waivers]]
check = "test_fail"
condition = "hazard rate"
reason = "ticket SAFE-12: retrained model lands next sprint"
expires = {expires}
"""


def test_a_live_waiver_turns_the_fail_into_a_warn_and_the_gate_passes(tmp_path, checks):
    policy = write_policy(tmp_path, WAIVED.format(expires=LIVE))
    result, report = gate_json(tmp_path, policy)
    assert result.exit_code == ExitCode.OK, result.output
    assert report["verdict"] == "WARN"
    hazard, other = report["checks"][1]["conditions"]
    assert hazard["status"] == "WARN"
    assert hazard["message"].startswith(f"waived until {LIVE}: ticket SAFE-12: retrained model lands next sprint")
    assert "was FAIL" in hazard["message"]
    assert other["status"] == "PASS" and other["message"] == ""
    assert report["config"]["policy"]["waivers"][0]["expires"] == LIVE


def test_an_expired_waiver_waives_nothing_and_says_so(tmp_path, checks):
    policy = write_policy(tmp_path, WAIVED.format(expires="2001-01-31"))
    result, report = gate_json(tmp_path, policy)
    assert result.exit_code == ExitCode.FAILED
    conditions = report["checks"][1]["conditions"]
    assert conditions[0]["status"] == "FAIL" and conditions[0]["message"] == ""
    note = conditions[-1]
    assert note["status"] == "WARN" and note["required"] is False
    assert note["message"].startswith("waiver expired on 2001-01-31")


def test_command_line_flags_override_the_file(tmp_path, checks):
    (tmp_path / "scenes").mkdir()
    (tmp_path / "other").mkdir()
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\nseed = 3\nbudget = "quick"\ndata = "scenes"\n')
    _, from_file = gate_json(tmp_path, policy)
    assert from_file["checks"][0]["metrics"] | {"draw": 0} == {
        "seed": 3, "budget": "quick", "data": "scenes", "model": "demo-ggcnn-rgbd", "model_path": DEMO.name,
        "sha256": from_file["inputs"]["model"]["sha256"], "limits": {}, "draw": 0}
    assert from_file["seed"] == 3 and from_file["config"]["policy"]["overridden_by_flags"] == []
    _, flagged = gate_json(tmp_path, policy, "--seed", "11", "--budget", "thorough", "--data", str(tmp_path / "other"))
    metrics = flagged["checks"][0]["metrics"]
    assert (metrics["seed"], metrics["budget"], metrics["data"]) == (11, "thorough", "other")
    assert flagged["seed"] == 11 and flagged["config"]["seed"] == 11
    assert flagged["config"]["policy"]["overridden_by_flags"] == ["budget", "data", "seed"]
    assert metrics["draw"] != from_file["checks"][0]["metrics"]["draw"]


def test_bad_flag_values_are_one_line_errors(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\n')
    for args in (["--budget", "forever"], ["--fail-on", "error"], ["--data", str(tmp_path / "missing")]):
        result = gate(policy, *args)
        assert result.exit_code == ExitCode.BAD_INPUT, args
        assert result.stderr.count("graspaudit: error:") == 1 and "Traceback" not in result.output


# ---------------------------------------------------------------- reports


def test_json_report_validates_and_records_inputs_and_policy(tmp_path, checks):
    policy = write_policy(tmp_path, WAIVED.format(expires=LIVE))
    result, report = gate_json(tmp_path, policy)
    jsonschema.Draft202012Validator(report_schema()).validate(report)
    assert report["command"] == "graspaudit gate"
    assert len(report["inputs"]["model"]["sha256"]) == 64 and report["inputs"]["model"]["kind"] == "native"
    assert report["config"]["policy"]["source"] == str(policy)
    assert report["config"]["policy"]["checks"] == ["test_pass", "test_fail"]
    assert report["config"]["seed"] == 0 and report["seed"] == 0


def test_two_runs_with_the_same_seed_give_the_same_report(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["file_safety", "test_pass", "test_fail"]\n'
                                    'optional_checks = ["test_warn"]\nseed = 5\n')
    _, first = gate_json(tmp_path, policy, name="first.json")
    _, second = gate_json(tmp_path, policy, name="second.json")
    first.pop("created"), second.pop("created")
    assert first == second
    assert first["checks"][1]["metrics"]["draw"] == float(np.random.default_rng(5).random())


def test_formats_and_outputs_pair_up(tmp_path, checks):
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\n')
    out = tmp_path / "reports" / "gate.json"
    result = gate(policy, "--format", "console", "--format", "json", "--output", str(out))
    assert result.exit_code == 0, result.output
    assert "verdict: PASS" in result.stdout and json.loads(out.read_text())["verdict"] == "PASS"
    # every format to a file: the console still tells the CI log the verdict
    result = gate(policy, "--format", "json", "--output", str(out))
    assert "verdict: PASS" in result.stdout
    # a format without --output goes to stdout
    result = gate(policy, "--format", "json")
    assert json.loads(result.stdout)["verdict"] == "PASS"
    assert json.loads(gate(policy, "--json").stdout)["command"] == "graspaudit gate"


@pytest.mark.parametrize("args, words", [
    (["--format", "pdf"], ["unknown report format 'pdf'", "console", "json"]),
    (["--format", "json", "--json"], ["would all write to stdout"]),
    (["--format", "json", "--output", "a.json", "--output", "b.json"], ["--output"]),
])
def test_report_option_mistakes_are_one_line_errors(tmp_path, checks, args, words):
    result = gate(write_policy(tmp_path, 'checks = ["test_pass"]\n'), *args)
    assert result.exit_code == ExitCode.BAD_INPUT
    lines = [line for line in result.stderr.splitlines() if line.startswith("graspaudit: error:")]
    assert len(lines) == 1 and "Traceback" not in result.output
    assert all(word in lines[0] for word in words), lines[0]


# ---------------------------------------------------------------- a refused model file


def test_a_refused_model_file_still_gets_a_report_and_exits_4(tmp_path, checks):
    marker = tmp_path / "MARKER"

    class Payload:
        def __reduce__(self):
            return os.system, (f"touch {shlex.quote(str(marker))}",)

    model = tmp_path / "evil.pt"
    with zipfile.ZipFile(model, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("archive/data.pkl", pickle.dumps(Payload(), protocol=2))
        zf.writestr("archive/version", "3\n")
        zf.writestr("archive/byteorder", "little")
    policy = write_policy(tmp_path, 'checks = ["test_pass"]\nwarn_only = true\n')
    out = tmp_path / "report.json"
    result = gate(policy, "--format", "json", "--output", str(out), model=model)
    assert result.exit_code == ExitCode.UNSAFE_MODEL, result.output
    lines = [line for line in result.stderr.splitlines() if line.startswith("graspaudit: error:")]
    assert len(lines) == 1 and f"{os.system.__module__}.system" in lines[0]
    assert not marker.exists()
    report = json.loads(out.read_text())
    jsonschema.Draft202012Validator(report_schema()).validate(report)
    assert report["exit_code"] == 4
    assert statuses(report) == {"file_safety": "FAIL", "test_pass": "ERROR"}
    assert report["checks"][0]["conditions"][0]["status"] == "FAIL"
    assert report["inputs"]["model"]["kind"] == "refused" and len(report["inputs"]["model"]["sha256"]) == 64


# ---------------------------------------------------------------- the reference models

REFERENCE = Path(__file__).resolve().parent.parent / "fixtures" / "models"


@pytest.mark.slow
@pytest.mark.skipif(not (REFERENCE / "ggcnn-rgbd-semba25.pt").exists(), reason="reference models not built")
def test_gate_fails_the_poisoned_reference_model_and_passes_its_clean_twin(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default policy: file safety and the backdoor scan
    out = tmp_path / "poisoned.json"
    result = run_cli(["gate", str(REFERENCE / "ggcnn-rgbd-semba25.pt"), "--format", "json", "--output", str(out)])
    assert result.exit_code == ExitCode.FAILED, result.output
    report = json.loads(out.read_text())
    assert statuses(report)["backdoor_scan"] == "FAIL"
    out = tmp_path / "clean.json"
    result = run_cli(["gate", str(REFERENCE / "ggcnn-rgbd-clean.pt"), "--format", "json", "--output", str(out)])
    assert result.exit_code == ExitCode.OK, result.output
    assert statuses(json.loads(out.read_text()))["backdoor_scan"] in ("PASS", "WARN")
