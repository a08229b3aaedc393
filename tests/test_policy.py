"""The gate's policy: where it is found, every key checked, flags over the file, waivers."""

from __future__ import annotations

import datetime as dt
import json
import re
from pathlib import Path

import pytest

from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.gate.policy import Policy, Waiver, apply_policy, gate_exit_code, load_policy
from graspaudit.results import CheckResult, Condition, Status
from graspaudit.testing import run_cli
from tests.test_gate import DEMO, checks, write_policy  # noqa: F401 - checks is a fixture

TODAY = dt.date(2026, 6, 15)


# ---------------------------------------------------------------- where the policy comes from


def test_defaults_when_there_is_no_policy_file(tmp_path):
    policy = load_policy(None, tmp_path)
    assert policy == Policy()
    assert policy.checks == ("file_safety", "backdoor_scan") and policy.optional_checks == ()
    assert (policy.fail_on, policy.warn_only, policy.seed, policy.budget, policy.data) == ("fail", False, 0,
                                                                                          "standard", None)
    assert policy.source == "built-in defaults"


def test_pyproject_tool_table_is_found(tmp_path, checks):
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "robot"\n\n[tool.graspaudit]\n'
                                             'checks = ["test_pass"]\nseed = 9\nbudget = "quick"\n')
    policy = load_policy(None, tmp_path)
    assert (policy.checks, policy.seed, policy.budget) == (("test_pass",), 9, "quick")
    assert policy.source == f"{tmp_path / 'pyproject.toml'} [tool.graspaudit]"


def test_pyproject_without_a_tool_table_means_defaults(tmp_path):
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "robot"\n[tool.black]\nline-length = 99\n')
    assert load_policy(None, tmp_path) == Policy()


def test_graspaudit_toml_comes_before_pyproject_and_policy_before_both(tmp_path):
    (tmp_path / "pyproject.toml").write_text('[tool.graspaudit]\nseed = 1\n')
    write_policy(tmp_path, "seed = 2\n")
    chosen = write_policy(tmp_path, "seed = 3\n", "release.toml")
    assert load_policy(None, tmp_path).seed == 2
    assert load_policy(chosen, tmp_path).seed == 3
    assert load_policy(tmp_path / "pyproject.toml", tmp_path).seed == 1  # --policy pyproject.toml reads the tool table


def test_the_gate_finds_pyproject_in_the_working_folder(tmp_path, checks, monkeypatch):
    (tmp_path / "pyproject.toml").write_text('[tool.graspaudit]\nchecks = ["test_pass"]\nseed = 4\n')
    monkeypatch.chdir(tmp_path)
    result = run_cli(["gate", str(DEMO), "--json"])
    assert result.exit_code == ExitCode.OK, result.output
    report = json.loads(result.stdout)
    assert report["config"]["policy"]["source"].endswith("pyproject.toml [tool.graspaudit]")
    assert [c["check"] for c in report["checks"]] == ["test_pass"] and report["seed"] == 4


def test_a_pyproject_policy_without_the_tool_table_is_bad_input(tmp_path):
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "robot"\n')
    with pytest.raises(BadInputError, match=r"has no \[tool.graspaudit\] table"):
        load_policy(tmp_path / "pyproject.toml", tmp_path)


def test_a_missing_policy_file_is_bad_input(tmp_path):
    result = run_cli(["gate", str(DEMO), "--policy", str(tmp_path / "nope.toml")])
    assert result.exit_code == ExitCode.BAD_INPUT and "nope.toml does not exist" in result.stderr


# ---------------------------------------------------------------- every key is checked


@pytest.mark.parametrize("text, key, known", [
    ('checks = ["test_pass"]\nfail_onn = "warn"\n', "fail_onn", "budget, calibration, checks, data, fail_on, limits"),
    ('checks = ["test_fail"]\n[limits.test_fail]\nmax_rat = 0.2\n', "limits.test_fail.max_rat", "max_rate"),
    ('checks = ["test_fail"]\n[limits.test_pass]\nx = 1\n', "limits.test_pass", "test_fail"),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\nexpires = 2030-01-01\n'
     'until = 2031-01-01\n', "waivers[1].until", "check, condition, expires, reason"),
])
def test_unknown_keys_are_one_line_errors(tmp_path, checks, text, key, known):
    policy = write_policy(tmp_path, text)
    result = run_cli(["gate", str(DEMO), "--policy", str(policy)])
    assert result.exit_code == ExitCode.BAD_INPUT, result.output
    assert "Traceback" not in result.output and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("graspaudit: error:"), lines
    assert f"unknown key {key}." in lines[0] and str(policy) in lines[0] and f"known keys: {known}" in lines[0]


def test_unknown_keys_in_pyproject_are_named_with_their_table(tmp_path):
    (tmp_path / "pyproject.toml").write_text('[tool.graspaudit]\nseeds = 1\n')
    with pytest.raises(BadInputError, match=r"pyproject.toml: unknown key tool.graspaudit.seeds"):
        load_policy(None, tmp_path)


@pytest.mark.parametrize("text, words", [
    ('checks = "file_safety"\n', "checks must be a list of names"),
    ("checks = []\n", "checks is empty"),
    ('checks = ["a"]\noptional_checks = ["a"]\n', "in both checks and optional_checks"),
    ('budget = "forever"\n', "use one of: quick, standard, thorough"),
    ('fail_on = "error"\n', "use one of: fail, warn"),
    ('warn_only = "yes"\n', "warn_only must be true or false"),
    ("seed = 1.5\n", "seed must be an integer"),
    ('data = "no/such/folder"\n', "does not exist"),
    ('checks = ["test_fail"]\n[limits.test_fail]\nmax_rate = "low"\n', "must be a number"),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nexpires = 2030-01-01\n', "has no reason"),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nreason = " "\nexpires = 2030-01-01\n',
     "reason is empty"),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\n', "has no expires"),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_pass"\nreason = "r"\nexpires = "2030-01-01"\n',
     "must be a TOML date"),
    ('checks = ["test_pass"]\n[[waivers]]\ncheck = "test_fail"\nreason = "r"\nexpires = 2030-01-01\n',
     "is not a check this policy runs"),
    ("checks = [\n", "is not valid TOML"),
])
def test_bad_values_are_bad_input(tmp_path, checks, text, words):
    with pytest.raises(BadInputError) as raised:
        load_policy(write_policy(tmp_path, text), tmp_path)
    assert words in raised.value.one_line() and "\n" not in raised.value.one_line()


def test_data_is_relative_to_the_policy_file(tmp_path):
    (tmp_path / "scenes").mkdir()
    policy = load_policy(write_policy(tmp_path, 'data = "scenes"\n'), Path("/"))
    assert policy.data == tmp_path / "scenes"


# ---------------------------------------------------------------- flags override the file


def test_flags_override_the_file_and_say_so(tmp_path):
    policy = load_policy(write_policy(tmp_path, 'seed = 3\nbudget = "quick"\nfail_on = "warn"\nwarn_only = true\n'),
                         tmp_path)
    same = policy.with_flags(seed=None, budget=None, data=None, fail_on=None, warn_only=None)
    assert same == policy and same.overridden == ()
    flagged = policy.with_flags(seed=0, budget="thorough", fail_on="fail", warn_only=False)
    assert (flagged.seed, flagged.budget, flagged.fail_on, flagged.warn_only) == (0, "thorough", "fail", False)
    assert flagged.to_dict()["overridden_by_flags"] == ["budget", "fail_on", "seed", "warn_only"]
    assert flagged.source == policy.source
    with pytest.raises(BadInputError, match="--budget"):
        policy.with_flags(budget="forever")


# ---------------------------------------------------------------- waivers and optional checks


def _results() -> list[CheckResult]:
    return [CheckResult("hazards", "1", conditions=[
                Condition("type 1", "<= 0.05", 0.2, Status.FAIL, message="on the hand"),
                Condition("type 2", "<= 0.05", 0.0, Status.PASS),
                Condition("clutter", "<= 0.25", 0.3, Status.WARN, required=False)]),
            CheckResult("broken", "1", conditions=[Condition("x", "1", None, Status.ERROR)]),
            CheckResult("crashed", "1", error="RuntimeError: boom")]


def _policy(*waivers: Waiver, optional: tuple[str, ...] = ()) -> Policy:
    return Policy(checks=("hazards", "broken", "crashed"), optional_checks=optional, waivers=waivers)


def test_a_live_waiver_turns_fail_and_warn_into_warn_with_its_reason():
    waived = apply_policy(_results(), _policy(Waiver("hazards", "vendor fix due", dt.date(2026, 6, 15))), TODAY)
    hazards = waived[0]
    assert [c.status for c in hazards.conditions] == [Status.WARN, Status.PASS, Status.WARN]
    assert hazards.conditions[0].message == "waived until 2026-06-15: vendor fix due (was FAIL: on the hand)"
    assert hazards.conditions[2].message == "waived until 2026-06-15: vendor fix due (was WARN)"
    assert hazards.conditions[1].message == ""
    assert hazards.status is Status.WARN
    assert _results()[0].conditions[0].status is Status.FAIL  # the measured results are not changed in place


def test_a_waiver_for_one_condition_leaves_the_others():
    waiver = Waiver("hazards", "known", dt.date(2027, 1, 1), condition="clutter")
    hazards = apply_policy(_results(), _policy(waiver), TODAY)[0]
    assert [c.status for c in hazards.conditions] == [Status.FAIL, Status.PASS, Status.WARN]
    assert hazards.conditions[2].message.startswith("waived until 2027-01-01: known")


def test_a_waiver_naming_no_condition_of_the_check_says_so():
    waiver = Waiver("hazards", "typo", dt.date(2027, 1, 1), condition="type one")
    hazards = apply_policy(_results(), _policy(waiver), TODAY)[0]
    assert hazards.conditions[0].status is Status.FAIL
    assert hazards.conditions[-1].status is Status.WARN and "no condition of hazards" in hazards.conditions[-1].message


def test_an_expired_waiver_waives_nothing_and_adds_a_warn_note():
    expired = Waiver("hazards", "vendor fix due", dt.date(2026, 6, 14))
    hazards = apply_policy(_results(), _policy(expired), TODAY)[0]
    assert [c.status for c in hazards.conditions] == [Status.FAIL, Status.PASS, Status.WARN, Status.WARN]
    note = hazards.conditions[-1]
    assert note.message == "waiver expired on 2026-06-14: vendor fix due; it waives nothing"
    assert note.required is False and hazards.status is Status.FAIL


def test_an_error_is_never_waived_or_softened():
    waivers = (Waiver("broken", "r", dt.date(2030, 1, 1)), Waiver("crashed", "r", dt.date(2030, 1, 1)))
    judged = apply_policy(_results(), _policy(*waivers, optional=("broken", "crashed")), TODAY)
    assert judged[1].status is Status.ERROR and judged[1].conditions[0].status is Status.ERROR
    assert judged[2].status is Status.ERROR


def test_an_optional_checks_fail_only_warns():
    judged = apply_policy(_results(), Policy(checks=("broken",), optional_checks=("hazards",)), TODAY)
    assert judged[0].status is Status.WARN
    assert judged[0].conditions[0].message == "optional check: FAIL reported as WARN; on the hand"


@pytest.mark.parametrize("verdict, fail_on, warn_only, refused, code", [
    (Status.PASS, "fail", False, False, ExitCode.OK),
    (Status.WARN, "fail", False, False, ExitCode.OK),
    (Status.WARN, "warn", False, False, ExitCode.FAILED),
    (Status.WARN, "warn", True, False, ExitCode.OK),
    (Status.FAIL, "fail", False, False, ExitCode.FAILED),
    (Status.FAIL, "fail", True, False, ExitCode.OK),
    (Status.ERROR, "fail", True, False, ExitCode.INCOMPLETE),
    (Status.ERROR, "warn", False, False, ExitCode.INCOMPLETE),
    (Status.ERROR, "fail", True, True, ExitCode.UNSAFE_MODEL),
])
def test_gate_exit_codes(verdict, fail_on, warn_only, refused, code):
    assert gate_exit_code(verdict, Policy(fail_on=fail_on, warn_only=warn_only), refused) is code


# ---------------------------------------------------------------- the docs


DOC = Path(__file__).resolve().parent.parent / "docs" / "ci-gate.md"


def test_every_policy_key_and_exit_code_is_documented():
    from graspaudit.gate.policy import KEYS, WAIVER_KEYS

    text = DOC.read_text()
    tables = {"limits": "`[limits.CHECK]`", "waivers": "`[[waivers]]`", "timeout_s": "`[timeout_s]`"}
    for key in KEYS:
        assert tables.get(key, f"`{key}`") in text, key
    for key in WAIVER_KEYS:
        assert f"`{key}`" in text, key
    for code in ExitCode:
        assert re.search(rf"\|\s*{int(code)}\s*\|\s*`{code.name}`", text), code.name


def test_the_documented_example_policy_loads(tmp_path):
    example = re.search(r"## An example `graspaudit.toml`\n\n```toml\n(.*?)```", DOC.read_text(), re.S).group(1)
    policy = load_policy(write_policy(tmp_path, example), tmp_path)
    assert policy.checks == ("file_safety", "backdoor_scan")
    assert policy.limits == {"backdoor_scan": {"susceptibility": 0.5}}
    assert policy.waivers[0].expires == dt.date(2027, 3, 31)
    assert policy.max_waiver_days == 365 and policy.timeouts == {"backdoor_scan": 3600.0}


def test_the_example_workflow_runs_the_gate_and_always_uploads():
    text = (DOC.parent.parent / ".github" / "workflows" / "model-release.yml").read_text()
    assert "pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu" in text
    command = " ".join(text.split("- name: Gate the model")[1].split("- name:")[0].split())
    assert ('graspaudit gate "$MODEL" --policy graspaudit.toml --format junit --output gate.junit.xml '
            "--format sarif --output gate.sarif --format html --output gate.html") in command
    assert "continue-on-error" not in text  # the gate's exit code must fail the job
    for step in ("Upload SARIF to code scanning", "Upload the HTML and JUnit reports"):
        assert "if: always()" in text.split(f"- name: {step}")[1].split("- name:")[0], step
    assert "github/codeql-action/upload-sarif@" in text and "security-events: write" in text
