"""The results core's rules that the gate's tests reach only on one side: a bound is inclusive,
a condition's expected text, what an in-process check's crash or impostor result becomes, and the
text of an exception that cannot be printed (docs/mutation.md, group results)."""

from __future__ import annotations

import pytest

from graspaudit.results import Check, CheckResult, Condition, Status, error_result, raised_text, run_check, threshold


def test_a_bound_is_inclusive_on_both_sides():
    assert threshold("x", 0.6, at_most=0.6).status is Status.PASS
    assert threshold("x", 0.6000001, at_most=0.6).status is Status.FAIL
    assert threshold("x", 0.1, at_least=0.1).status is Status.PASS
    assert threshold("x", 0.0999999, at_least=0.1).status is Status.FAIL
    assert threshold("x", 0.1, at_least=0.1, at_most=0.1).status is Status.PASS
    assert threshold("x", 0.05, at_least=0.1, at_most=0.2, fail_status=Status.ERROR).status is Status.ERROR


def test_a_condition_says_its_bound_and_why_it_could_not_judge():
    assert threshold("x", 0.5, at_most=0.6).expected == "<= 0.6"
    assert threshold("x", 0.5, at_least=0.1, at_most=0.6, unit=" s").expected == ">= 0.1 s and <= 0.6 s"
    assert threshold("x", 0.5).expected == "any" and threshold("x", 0.5).status is Status.PASS
    missing = threshold("x", float("nan"), at_least=0.1, required=False)
    assert missing.status is Status.ERROR and not missing.required and missing.expected == ">= 0.1"
    assert missing.message == "the value could not be measured"
    assert threshold("x", 0.7, at_most=0.6).message == ""


def test_an_in_process_check_that_returns_an_impostor_is_its_own_error():
    impostor = Check("mine", "returns another check's pass", lambda context: CheckResult(
        "other", "1", conditions=[Condition("c", "any", 1, Status.PASS)]), version="3")
    result = run_check(impostor, {})
    assert result.status is Status.ERROR and result.check == "mine" and result.version == "3"
    assert "a result named 'other', not 'mine'" in result.error
    assert result.description == "returns another check's pass" and result.duration_s is not None
    not_a_result = run_check(Check("mine", "d", lambda context: "PASS"), {})
    assert not_a_result.status is Status.ERROR and "returned a builtins.str, not a CheckResult" in not_a_result.error


def test_an_error_result_keeps_the_checks_name_version_and_description():
    result = error_result(Check("c", "what c does", lambda context: None, version="7"), "it broke")
    assert (result.check, result.version, result.description, result.error) == ("c", "7", "what c does", "it broke")
    assert result.status is Status.ERROR


def test_an_exception_whose_text_cannot_be_made_is_named_by_its_type():
    class Unprintable(Exception):
        def __str__(self):
            raise RuntimeError("no")

    assert raised_text(Unprintable()) == "Unprintable (its message could not be read)"
    assert raised_text(ValueError("bad")) == "ValueError: bad"
    stop = raised_text(SystemExit(0))
    assert stop.startswith("SystemExit: 0 (the check tried to stop graspaudit")


@pytest.mark.parametrize("exc", [KeyboardInterrupt(), SystemExit(3)])
def test_a_check_that_tries_to_stop_graspaudit_is_an_error(exc):
    def stop(context):
        raise exc

    result = run_check(Check("stopper", "d", stop), {})
    assert result.status is Status.ERROR and "tried to stop graspaudit" in result.error


def test_a_condition_and_its_measurements_reach_the_json_as_measured():
    import numpy as np

    condition = threshold("x", np.float32(0.75), at_most=0.6)
    assert condition.to_dict() == {"name": "x", "required": True, "expected": "<= 0.6", "actual": 0.75,
                                   "status": "FAIL", "message": ""}
    result = CheckResult("c", "1", conditions=[condition],
                         metrics={"vector": np.array([1.0, 2.0]), "scalar": np.int64(3), "nan": float("nan"),
                                  "status": Status.WARN, 4: (1, "a")})
    metrics = result.to_dict()["metrics"]
    # an array that is not a scalar is written as its text, never read as a number
    assert metrics == {"vector": "[1. 2.]", "scalar": 3, "nan": None, "status": "WARN", "4": [1, "a"]}
    assert type(metrics["scalar"]) is int


def test_a_metric_with_an_item_method_but_no_shape_is_written_as_text():
    class Basket:
        def item(self):
            return "not a number"

        def __str__(self):
            return "basket"

    assert CheckResult("c", "1", metrics={"b": Basket()}).to_dict()["metrics"] == {"b": "basket"}


def test_the_worst_status_is_the_highest_rank_and_nothing_is_a_pass():
    assert [s.rank for s in Status] == [0, 1, 2, 3]
    assert Status.worst([]) is Status.PASS
    assert Status.worst([Status.WARN, Status.FAIL, Status.PASS]) is Status.FAIL
    assert Status.worst(iter([Status.ERROR, Status.FAIL, Status.WARN])) is Status.ERROR
    assert Status.worst([Status.PASS, Status.WARN]) is Status.WARN


@pytest.mark.parametrize("make,says", [
    (lambda: CheckResult("c", "1", error=5, conditions=[Condition("x", "any", 1, Status.PASS)]),
     "the check's result has an error that is a builtins.int, not text"),
    (lambda: CheckResult("c", "1", conditions=[Condition("x", "any", 1, Status.PASS), "PASS"]),
     "the check's condition 2 is a builtins.str, not a Condition"),
    (lambda: CheckResult("c", "1", conditions=[Condition("x", "any", 1, "PASS")]),
     "the check's condition 'x' has the status 'PASS', not a Status (PASS, WARN, FAIL or ERROR)"),
    (lambda: CheckResult("c", "1", conditions=[Condition("x", "any", 1, Status.PASS, required="yes")]),
     "the check's condition 1 has a name that is not text or a required that is not true/false"),
])
def test_an_in_process_result_that_is_not_well_formed_is_an_error_that_says_what_is_wrong(make, says):
    result = run_check(Check("c", "d", lambda context: make()), {})
    assert result.status is Status.ERROR and result.error == says
