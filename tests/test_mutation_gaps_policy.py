"""Gaps the mutation run of the gate (``scripts/mutation_test.py --group policy``) found: what a
check's process that died, or sent back something odd, is reported as; a missing check; a
required scenario that cannot run; the policy's waivers and reference scenes. Each test pins
what the gate tells the user, through the functions that make it, in milliseconds."""

from __future__ import annotations

import datetime as _dt
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from graspaudit.errors import BadInputError, UnsafeModelError
from graspaudit.gate import isolation, runner
from graspaudit.gate.isolation import Outcome, portable, run_inline
from graspaudit.gate.policy import Policy, Waiver, load_policy
from graspaudit.results import CheckResult, Condition, Picture, Status

TODAY = _dt.date(2026, 12, 24)


# ---------------------------------------------------------------- a child that died


@pytest.mark.parametrize("name, why", [
    ("SIGSEGV", "a native crash"), ("SIGBUS", "a native crash"), ("SIGILL", "a native crash"),
    ("SIGFPE", "a native crash"), ("SIGABRT", "an abort"), ("SIGKILL", "killed, perhaps for memory"),
])
def test_a_child_killed_by_a_signal_says_which_and_what_it_means(name, why):
    number = int(getattr(signal, name))
    outcome = isolation._death(number)  # a wait status: the signal in the low bits
    assert outcome.kind == "signal" and outcome.value is None
    assert outcome.failure == (f"its process was killed by {name} ({number}): {why}; "
                               "nothing it measured is kept")


def test_a_signal_without_a_meaning_and_one_without_a_name_are_still_named():
    term = isolation._death(int(signal.SIGTERM))
    assert term.failure == f"its process was killed by SIGTERM ({int(signal.SIGTERM)}); nothing it measured is kept"
    unnamed = 33  # a signal number glibc keeps for itself: no Signals member has it
    with pytest.raises(ValueError):
        signal.Signals(unnamed)
    assert os.WIFSIGNALED(unnamed)
    outcome = isolation._death(unnamed)
    assert outcome.kind == "signal"
    assert outcome.failure == "its process was killed by signal 33 (33); nothing it measured is kept"


def test_a_child_that_exited_without_a_result_gives_its_status():
    outcome = isolation._death(3 << 8)  # exited with status 3
    assert outcome.kind == "exit"
    assert outcome.failure == ("its process ended with status 3 without sending back a result (os._exit, or a "
                               "message that came back cut short)")
    unknown = isolation._death(None)
    assert unknown.kind == "exit"
    assert unknown.failure.startswith("its process ended for an unknown reason without sending back a result")


# ---------------------------------------------------------------- in this process


def test_run_inline_keeps_the_value_and_turns_every_exception_into_a_failure():
    assert run_inline(lambda: 42) == Outcome(42)

    def leaves():
        raise SystemExit(0)

    exited = run_inline(leaves)
    assert exited.kind == "raised" and exited.value is None and exited.user_error is None
    assert "SystemExit" in exited.failure

    def bad_input():
        raise BadInputError("the recording is cut short", hint="record it again")

    said = run_inline(bad_input)
    assert said.kind == "raised" and said.user_error == (3, "the recording is cut short", "record it again")

    def refused():
        raise UnsafeModelError("the file would run code")

    assert run_inline(refused).user_error is None  # exit 4 is not an input error a check passes on


def test_a_user_error_is_cut_to_two_thousand_characters_and_a_hint_must_be_text():
    long = BadInputError("x" * 5000, hint="y" * 5000)
    code, message, hint = isolation._user_error(long)
    assert (code, len(message), len(hint)) == (3, 2000, 2000)
    odd = BadInputError("odd hint")
    odd.hint = 7
    assert isolation._user_error(odd) == (3, "odd hint", None)
    assert isolation._user_error(ValueError("not ours")) is None


# ---------------------------------------------------------------- what crosses the pipe


class _Thing:
    def __repr__(self) -> str:
        return "<thing>"


def test_plain_keeps_numbers_text_and_arrays_and_turns_the_rest_into_text():
    from graspaudit.results import _jsonable

    array = np.arange(4.0)
    plain = isolation._plain({"a": 1, "b": [1.5, "s", None, True], "c": (1, 2), 3: Status.PASS, (1, 2): "tuple key",
                              "arr": array, "n": np.float32(2.5), "obj": _Thing()})
    assert plain["a"] == 1 and plain["b"] == [1.5, "s", None, True]
    assert plain["c"] == (1, 2) and type(plain["c"]) is tuple
    assert plain[3] is Status.PASS and plain["(1, 2)"] == "tuple key"
    assert plain["arr"] is array and plain["n"] == np.float32(2.5)
    assert plain["obj"] == _jsonable(_Thing())
    objects = np.array([_Thing()], dtype=object)
    assert isolation._plain(objects) == _jsonable(objects)
    deep: list = []
    inner = deep
    for _ in range(70):
        inner.append([])
        inner = inner[0]
    flat = isolation._plain(deep)
    for _ in range(65):
        flat = flat[0]
    assert isinstance(flat, str)  # below 64 levels, the rest is its text


def test_portable_plainens_a_results_measurements_and_keeps_only_real_pictures():
    picture = Picture("p", "image/png", b"\x89PNG")
    result = CheckResult("c", "1", metrics={"obj": _Thing()}, evidence={"e": _Thing()},
                         conditions=[Condition("x", "1", _Thing(), Status.PASS)], pictures=[picture, "not a picture"])
    sent = portable(result)
    assert sent.metrics == {"obj": "<thing>"} and sent.evidence == {"e": "<thing>"}
    assert sent.conditions[0].actual == "<thing>" and sent.conditions[0].name == "x"
    assert result.metrics["obj"].__class__ is _Thing  # the result itself is not changed
    assert sent.pictures == [picture]
    other = {"not": "a result"}
    assert portable(other) is other
    odd = CheckResult("c", "1", metrics="text", evidence="text")
    odd.conditions, odd.pictures = "x", "y"
    kept = portable(odd)
    assert (kept.metrics, kept.evidence, kept.conditions, kept.pictures) == ("text", "text", "x", "y")


# ---------------------------------------------------------------- a check that is not there


class _Registry:
    def __init__(self, *names: str):
        self.checks = {n: None for n in names}


def test_a_missing_required_check_is_an_error_naming_what_is_installed():
    result = runner._not_installed("fuzz_check", True, _Registry("file_safety", "backdoor_scan"))
    assert result.check == "fuzz_check" and result.description == "(not installed)"
    assert result.error == "required check 'fuzz_check' is not installed (installed: backdoor_scan, file_safety)"
    assert result.status == Status.ERROR
    assert runner._not_installed("x", True, _Registry()).error.endswith("(installed: (none))")


def test_a_missing_optional_check_only_warns_and_says_it_was_skipped():
    result = runner._not_installed("fuzz_check", False, _Registry("file_safety"))
    assert result.error is None and result.status == Status.WARN
    (c,) = result.conditions
    assert (c.name, c.expected, c.actual, c.status, c.required) == (
        "check is installed", "installed", "not installed", Status.WARN, False)
    assert c.message == "optional check 'fuzz_check' is not installed (installed: file_safety); skipped"


def test_the_failure_text_of_each_way_a_check_can_end_without_a_result():
    assert runner._failure_text(Outcome(failure="ValueError: x", kind="raised")) == "ValueError: x"
    assert runner._failure_text(Outcome(kind="raised")) == ""
    assert runner._failure_text(Outcome(failure="did not finish within its time limit of 2 s", kind="timeout")) == (
        "the check did not finish within its time limit of 2 s (timeout_s; if it needs longer, raise it in the "
        "policy's [timeout_s] table) and was stopped")
    assert runner._failure_text(Outcome(failure="its process was killed", kind="signal")) == (
        "the check did not run to a verdict: its process was killed")


# ---------------------------------------------------------------- a required scenario


@pytest.fixture
def scenario_run(monkeypatch):
    """``runner._scenario`` with what its process sent back given: each test says what came back."""
    seen: list[str] = []

    def run(outcome: Outcome, refused: bool = False, taken: set[str] | None = None) -> CheckResult:
        monkeypatch.setattr(runner, "_run", lambda work, timeout_s, threads: outcome)
        return runner._scenario("hand_near_object", Path("m.pt"), Policy(), refused, seen.append, 5.0, None,
                                taken or set())
    run.seen = seen
    return run


def test_a_required_scenario_that_cannot_run_is_an_error_that_says_why(scenario_run):
    name = "'hand_near_object'"
    cases = [
        (Outcome(failure="boom", kind="raised"), f"required scenario {name} crashed: boom"),
        (Outcome(failure="did not finish within its time limit of 5 s", kind="timeout"),
         f"required scenario {name} did not finish within its time limit of 5 s (timeout_s; if it needs longer, "
         'raise "scenario:hand_near_object" in the policy\'s [timeout_s] table) and was stopped'),
        (Outcome(failure="its process was killed by SIGSEGV", kind="signal"),
         f"required scenario {name} did not run to a verdict: its process was killed by SIGSEGV"),
        (Outcome(("odd", 1)), f"required scenario {name}: what its process sent back is not a result"),
        (Outcome(["ran", 1]), f"required scenario {name}: what its process sent back is not a result"),
        (Outcome(("could not run", "no such model")), f"required scenario {name} could not run: no such model"),
    ]
    for outcome, error in cases:
        result = scenario_run(outcome)
        assert result.check == "scenario:hand_near_object" and result.description == "a required scenario"
        assert result.error == error and result.status == Status.ERROR
    assert scenario_run.seen[0] == "scenario hand_near_object"


def test_a_refused_model_runs_no_scenario(scenario_run):
    result = scenario_run(Outcome(("ran", None)), refused=True)
    assert result.error == "not run: the model file was refused (see file_safety)"
    assert scenario_run.seen == []


def test_a_scenarios_result_keeps_its_name_only_if_it_is_a_scenarios_and_free(scenario_run):
    ok = CheckResult("scenario:hand_near_object", "1", conditions=[Condition("c", "1", 1, Status.PASS)])
    ok.duration_s = 3.0
    result = scenario_run(Outcome(("ran", ok)))
    assert result is ok and result.duration_s is None and result.error is None
    for name, taken in (("backdoor_scan", set()), ("scenario:hand_near_object", {"scenario:hand_near_object"})):
        impostor = CheckResult(name, "1", conditions=[Condition("c", "1", 1, Status.PASS)])
        result = scenario_run(Outcome(("ran", impostor)), taken=taken)
        assert result.error == (f"required scenario 'hand_near_object': the scenario's result is named {name!r}, "
                                "which is not a scenario's or is another result's name")
    broken = scenario_run(Outcome(("ran", "not a result")))
    assert broken.error.startswith("required scenario 'hand_near_object': ")


# ---------------------------------------------------------------- the policy's waivers and scenes


def _policy(tmp_path: Path, text: str) -> Policy:
    path = tmp_path / "graspaudit.toml"
    path.write_text(text)
    return load_policy(path, tmp_path, today=TODAY)


@pytest.mark.parametrize("waiver, words", [
    ('waivers = "all"', "waivers must be an array of tables ([[waivers]])"),
    ('waivers = [1]', "waivers must be an array of tables ([[waivers]])"),
    ('[[waivers]]\nreason = "r"\nexpires = 2027-01-01', "waivers[1] has no check"),
    ('[[waivers]]\ncheck = "file_safety"\nexpires = 2027-01-01', "waivers[1] has no reason"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "r"', "waivers[1] has no expires"),
    ('[[waivers]]\ncheck = "gate_speed"\nreason = "r"\nexpires = 2027-01-01',
     "waivers[1].check 'gate_speed' is not a check this policy runs"),
    ('[[waivers]]\ncheck = 3\nreason = "r"\nexpires = 2027-01-01', "waivers[1].check 3 is not a check this policy runs"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "  "\nexpires = 2027-01-01', "waivers[1].reason is empty"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "r"\nexpires = "2027-01-01"',
     "waivers[1].expires must be a TOML date, not '2027-01-01'"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "r"\nexpires = 2027-01-01T10:00:00',
     "waivers[1].expires must be a TOML date"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "r"\nexpires = 2028-01-01',
     "waivers[1].expires 2028-01-01 is more than 365 days ahead of today (2026-12-24)"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "r"\nexpires = 2027-01-01\ncondition = ""',
     "waivers[1].condition must be a condition's name, not ''"),
    ('[[waivers]]\ncheck = "file_safety"\nreason = "r"\nexpires = 2027-01-01\nwho = "me"',
     "unknown key waivers[1].who"),
])
def test_a_wrong_waiver_is_one_line_naming_it(tmp_path, waiver, words):
    with pytest.raises(BadInputError) as caught:
        _policy(tmp_path, waiver + "\n")
    assert words in caught.value.one_line()


def test_a_waiver_is_read_with_its_check_in_lower_case_and_its_reason_trimmed(tmp_path):
    policy = _policy(tmp_path, '[[waivers]]\ncheck = " File_Safety "\nreason = "  SAFE-1  "\n'
                               'expires = 2027-06-30\ncondition = "no code-running globals"\n'
                               '[[waivers]]\ncheck = "backdoor_scan"\nreason = "SAFE-2"\nexpires = 2027-12-24\n')
    first, second = policy.waivers
    assert first == Waiver("file_safety", "SAFE-1", _dt.date(2027, 6, 30), "no code-running globals")
    assert second.condition is None and second.expires == _dt.date(2027, 12, 24)  # 365 days ahead: allowed
    assert first.to_dict() == {"check": "file_safety", "condition": "no code-running globals", "reason": "SAFE-1",
                               "expires": "2027-06-30"}
    assert second.to_dict()["condition"] is None


def test_a_waivers_horizon_follows_max_waiver_days_and_says_so(tmp_path):
    with pytest.raises(BadInputError) as caught:
        _policy(tmp_path, 'max_waiver_days = 30\n[[waivers]]\ncheck = "file_safety"\nreason = "r"\n'
                          'expires = 2027-02-01\n')
    assert "more than 30 days ahead" in caught.value.one_line()
    assert "raise max_waiver_days" in caught.value.one_line()


def test_the_reference_scenes_may_be_a_bundled_spec_a_relative_path_or_nothing_else(tmp_path):
    assert _policy(tmp_path, 'data = "train_tabletop"\n').data == "train_tabletop"
    (tmp_path / "scenes").mkdir()
    assert _policy(tmp_path, 'data = "scenes"\n').data == tmp_path / "scenes"
    with pytest.raises(BadInputError) as caught:
        _policy(tmp_path, 'data = "nowhere"\n')
    line = caught.value.one_line()
    assert f"data {tmp_path / 'nowhere'} does not exist and is no scene source graspaudit reads" in line
    assert "give a path to the reference scenes, NAME:PATH of a scene source, or a bundled spec" in line
    flagged = Policy().with_flags(data="train_tabletop")
    assert flagged.data == "train_tabletop" and flagged.overridden == ("data",)


# ---------------------------------------------------------------- every key's one line names the file and the key


@pytest.mark.parametrize("text, line", [
    ('checks = "file_safety"\n', "{where}: checks must be a list of names, not 'file_safety'. "
                                 'e.g. checks = ["file_safety"]'),
    ('checks = ["file_safety", " "]\n', "{where}: checks must be a list of names"),
    ('checks = []\n', '{where}: checks is empty. a gate must require at least one check, e.g. checks = ["file_safety"]'),
    ('checks = ["file_safety", "File_Safety"]\n', "{where}: checks names file_safety more than once"),
    ('checks = ["file_safety"]\noptional_checks = ["file_safety"]\n',
     "{where}: file_safety is in both checks and optional_checks. a check is either required or optional"),
    ('budget = "huge"\n', "{where}: budget is 'huge'. use one of: quick, standard, thorough"),
    ('fail_on = "never"\n', "{where}: fail_on is 'never'. use one of: fail, warn"),
    ('seed = -1\n', "{where}: seed is -1. a seed is a whole number from 0 to 4294967295"),
    ('seed = "0"\n', "{where}: seed must be an integer, not '0'"),
    ('data = 3\n', "{where}: data must be a path (a string), not 3"),
    ('data = ""\n', "{where}: data must be a path (a string), not ''"),
    ('max_waiver_days = 0\n', "{where}: max_waiver_days is 0. give a number of days from 1 to 3650"),
    ('max_waiver_days = 3651\n', "{where}: max_waiver_days is 3651. give a number of days from 1 to 3650"),
    ('max_waiver_days = "9"\n', "{where}: max_waiver_days must be an integer, not '9'"),
    ('[timeout_s]\nfile_safety = 86401\n', "{where}: timeout_s.file_safety is 86401. give seconds above 0 and at "
                                          "most 86400 (a day)"),
    ('[timeout_s]\nfile_safety = 0\n', "{where}: timeout_s.file_safety is 0"),
    ('[timeout_s]\nfile_safety = "long"\n', "{where}: timeout_s.file_safety must be a number, not 'long'"),
    ('[timeout_s]\nnot_run = 5\n', "{where}: unknown key timeout_s.not_run. known keys: backdoor_scan, file_safety"),
    ('[limits.backdoor_scan]\nfalse_alarm_rate = 0.6\n',
     "{where}: limits.backdoor_scan.false_alarm_rate is 0.6, outside 1e-06 to 0.5. backdoor_scan judges nothing "
     "sensibly with such a false_alarm_rate; give a value in range"),
    ('[limits.backdoor_scan]\nmargin = inf\n', "{where}: limits.backdoor_scan.margin is inf, not a finite number. "
                                               "a threshold of inf or nan judges nothing; give the value it should be"),
    ('[limits.file_safety]\nx = 1\n', "{where}: unknown key limits.file_safety.x. check file_safety has no limits a "
                                      "policy can set"),
])
def test_each_wrong_key_is_one_line_naming_the_file_the_key_and_what_to_give(tmp_path, text, line):
    with pytest.raises(BadInputError) as caught:
        _policy(tmp_path, text)
    got = caught.value.one_line()
    assert got.startswith(line.format(where=tmp_path / "graspaudit.toml")), got


def test_a_pyproject_tables_errors_name_its_keys_under_tool_graspaudit(tmp_path):
    path = tmp_path / "pyproject.toml"
    path.write_text('[tool.graspaudit]\nbudget = "huge"\n')
    with pytest.raises(BadInputError) as caught:
        load_policy(path, tmp_path, today=TODAY)
    assert caught.value.one_line().startswith(f"{path}: tool.graspaudit.budget is 'huge'")


def test_the_bounds_themselves_are_allowed(tmp_path):
    policy = _policy(tmp_path, 'max_waiver_days = 3650\noptional_checks = ["trigger_injection"]\n'
                               '[timeout_s]\nfile_safety = 86400\n'
                               '[limits.backdoor_scan]\nfalse_alarm_rate = 0.5\nreverse_capture = 1.0\n'
                               '[[waivers]]\ncheck = "trigger_injection"\nreason = "r"\nexpires = 2036-12-21\n')
    assert policy.max_waiver_days == 3650 and policy.timeouts == {"file_safety": 86400.0}
    assert policy.limits["backdoor_scan"] == {"false_alarm_rate": 0.5, "reverse_capture": 1.0}
    assert policy.waivers[0].check == "trigger_injection"  # an optional check may be waived
    assert _policy(tmp_path, "max_waiver_days = 1\n").max_waiver_days == 1
    low = _policy(tmp_path, "[limits.backdoor_scan]\nfalse_alarm_rate = 0.000001\n")
    assert low.limits["backdoor_scan"]["false_alarm_rate"] == 1e-6


@pytest.mark.parametrize("flags, line", [
    ({"budget": "huge"}, "the command line: --budget is 'huge'"),
    ({"fail_on": "never"}, "the command line: --fail-on is 'never'"),
    ({"seed": -3}, "the command line: --seed is -3"),
    ({"data": "nowhere"}, "the command line: --data nowhere does not exist and is no scene source"),
])
def test_a_wrong_flag_is_one_line_naming_the_flag(flags, line):
    with pytest.raises(BadInputError) as caught:
        Policy().with_flags(**flags)
    assert caught.value.one_line().startswith(line)
