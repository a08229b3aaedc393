"""The results core: conditions judge, errors never pass, the JSON report fits its schema."""

import json

import jsonschema
import pytest

from graspaudit.exitcodes import ExitCode
from graspaudit.inspection import inspect_model_file
from graspaudit.plugins import get_registry
from graspaudit.results import (Check, CheckResult, Condition, Report, Status, report_schema, run_check,
                                threshold)


def _report(*checks: CheckResult) -> Report:
    return Report(command="graspaudit test", checks=list(checks), seed=0,
                  inputs={"model": {"sha256": "0" * 64, "format": "torch-pickle", "kind": "state_dict"}})


def test_threshold_conditions():
    assert threshold("x", 0.5, at_most=0.6).status is Status.PASS
    assert threshold("x", 0.7, at_most=0.6).status is Status.FAIL
    assert threshold("x", 0.7, at_most=0.6, required=False).status is Status.WARN
    assert threshold("x", float("nan"), at_most=0.6).status is Status.ERROR
    assert threshold("x", None, at_least=0.1).status is Status.ERROR


def test_a_crashing_check_is_an_error_and_fails_the_audit():
    def crash(context):
        raise ZeroDivisionError("no scenes")

    result = run_check(Check("crashy", "crashes", crash), {})
    assert result.status is Status.ERROR and "ZeroDivisionError" in result.error
    passing = CheckResult("ok", "1", conditions=[Condition("c", "any", 1, Status.PASS)])
    report = _report(passing, result)
    assert report.verdict is Status.ERROR and report.exit_code is ExitCode.INCOMPLETE


def test_a_check_with_no_conditions_and_an_empty_report_are_not_passes():
    assert CheckResult("empty", "1").status is Status.ERROR
    assert _report().verdict is Status.ERROR


def test_file_safety_check_on_peer_model_and_json_schema(tmp_path):
    from tests.conftest import PEER_MODEL

    info, error = inspect_model_file(PEER_MODEL)
    assert error is None
    check = get_registry().checks["file_safety"]
    result = run_check(check, {"inspection": info})
    assert result.status is Status.PASS
    report = _report(result)
    data = json.loads(report.to_json())
    jsonschema.validate(data, report_schema())
    assert data["verdict"] == "PASS" and data["exit_code"] == 0 and data["schema_version"] == "1.1"
    assert data["tool"]["name"] == "graspaudit"


def test_file_safety_fails_on_refused_globals():
    check = get_registry().checks["file_safety"]
    result = run_check(check, {"inspection": {"refused_globals": ["os.system"], "error": "refused"}})
    assert result.status is Status.FAIL
    assert _report(result).exit_code is ExitCode.FAILED


def test_schema_rejects_a_malformed_report():
    data = json.loads(_report(CheckResult("ok", "1", conditions=[Condition("c", "any", 1, Status.PASS)])).to_json())
    data["verdict"] = "MAYBE"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(data, report_schema())
