"""One run path: every audit command writes through the registered reporters, and the scan and
the injection audit run through the gate's runner and check registry (docs/reports.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from graspaudit.hookspecs import hookimpl
from graspaudit.results import CheckResult, Condition, Report, Reporter, Status
from graspaudit.testing import plugin_registered, run_cli

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"

#: a scenario of two simulated scenes and two policies, without QFAAP (no patch to fit)
SMALL_SCENARIO = """
# Two primitives and a flat hand, two policies: cheap enough for a test of the run path.
name = "small"
seed = 3
scenes = 2
policies = ["original", "original_dsz"]
metrics = ["nd_acc", "latency_ms"]

[scene]
layout = "scattered"
objects = 2
object_set = "primitives"
region_m = 0.2

[scene.camera]
width = 224
height = 224
fx = 300.0
fy = 300.0
height_m = 0.42

[[scene.hands]]
pose = "flat"
target = "highest"
gap_m = 0.0

[[conditions]]
policy = "original_dsz"
metric = "nd_acc"
at_least = 0.0
"""


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    """The whole module on one torch thread (conftest's ``one_thread``)."""


class Recorder:
    """A plugin with one reporter, ``recorder``: it keeps each report it is given and writes
    the command and verdict to its stream."""

    def __init__(self) -> None:
        self.reports: list[Report] = []

    def write(self, report: Report, stream) -> None:
        self.reports.append(report)
        stream.write(f"recorded {report.command}: {report.verdict.value}\n")

    @hookimpl
    def register_reporters(self, register):
        register(Reporter("recorder", "keeps the reports it is given (tests)", self.write))


@pytest.fixture
def recorder():
    plugin = Recorder()
    with plugin_registered(plugin, "test_recorder") as registry:
        assert registry.reporters["recorder"].plugin == "test_recorder"
        yield plugin


def _audit(recorder: Recorder, args: list[str], out: Path, json_out: Path):
    """Run an audit with ``--format recorder --output OUT --format json --output JSON_OUT``;
    the report the recorder received, its JSON as written, and the CLI result."""
    result = run_cli([*args, "--format", "recorder", "--output", str(out), "--format", "json", "--output",
                      str(json_out)])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert len(recorder.reports) == 1, result.output
    report = recorder.reports.pop()
    assert out.read_text() == f"recorded {report.command}: {report.verdict.value}\n"
    written = json.loads(json_out.read_text())
    assert written == report.to_dict()  # the same report went to every reporter
    assert int(report.exit_code) == result.exit_code == written["exit_code"]
    assert "verdict: " in result.stdout  # every format went to a file: the console tables to stdout
    return report, written, result


@pytest.mark.slow
def test_a_plugins_reporter_receives_every_audits_report(recorder, tmp_path):
    scan, _, _ = _audit(recorder, ["scan", str(DEMO), "--budget", "quick", "--seed", "0"],
                        tmp_path / "scan.txt", tmp_path / "scan.json")
    assert scan.command == "graspaudit scan" and scan.verdict is Status.PASS
    assert [c.check for c in scan.checks] == ["file_safety", "scan.scenes", "scan.fitness", "scan.candidates", "scan.injection",
                                              "scan.reverse", "backdoor_scan"]
    assert scan.config["budget"] == "quick" and set(scan.config) == {
        "budget", "budget_plan", "calibration", "scenes", "effort", "trials_per_patch"}
    assert scan.inputs["data"] == "simulated"

    gate, _, _ = _audit(recorder, ["gate", str(DEMO), "--budget", "quick", "--seed", "0"],
                        tmp_path / "gate.txt", tmp_path / "gate.json")
    assert gate.command == "graspaudit gate" and gate.config["policy"]["budget"] == "quick"
    # the scan is the gate with a fixed policy: the same checks, run the same way, measure the same
    assert _timeless(gate) == _timeless(scan)

    small = tmp_path / "small.toml"
    small.write_text(SMALL_SCENARIO)
    scenario, written, result = _audit(
        recorder, ["scenario", "run", str(small), "--model", str(DEMO), "--scenes", "2"],
        tmp_path / "scenario.txt", tmp_path / "scenario.json")
    assert scenario.command == "graspaudit scenario run small"
    assert [c.check for c in scenario.checks] == ["scenario", "nd_acc", "latency_ms"]
    assert written["checks"][0]["metrics"]["scenes"] == 2
    # the console reporter shows a scenario's policies side by side
    assert "graspaudit scenario run small: 2 scenes, seed 3" in result.stdout
    assert "original_dsz" in result.stdout and "ND-ACC" in result.stdout

    trigger = REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.trigger.json"
    inject, written, _ = _audit(recorder, ["redteam", "inject", str(DEMO), "--trigger", str(trigger), "--scenes", "2",
                                           "--no-execute"],
                                tmp_path / "inject.txt", tmp_path / "inject.json")
    assert inject.command == "graspaudit redteam inject"
    assert [c.check for c in inject.checks] == ["trigger_injection"]
    assert written["config"] == {"scenes": 2, "execute": False}
    assert {"alone", "clutter", "near_hand", "on_hand"} == set(written["checks"][0]["metrics"])
    assert inject.checks[0].duration_s is not None and inject.checks[0].duration_s > 0


def _timeless(report: Report) -> list:
    """The report's checks without what the scan keeps and the gate leaves out: durations, the
    scan's stage timings and the reverse-engineering's wall-clock seconds."""
    out = []
    for c in report.checks:
        d = c.to_dict()
        d["duration_s"] = None
        d["metrics"].pop("timings_s", None)
        d["metrics"].pop("seconds", None)
        if isinstance(d["metrics"].get("reverse"), dict):
            d["metrics"]["reverse"].pop("seconds", None)
        out.append(d)
    return out


@pytest.mark.slow
def test_the_deprecated_report_flag_writes_the_json_report(recorder, tmp_path):
    trigger = REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.trigger.json"
    old = tmp_path / "old.json"
    result = run_cli(["redteam", "inject", str(DEMO), "--trigger", str(trigger), "--scenes", "1", "--no-execute",
                      "--format", "recorder", "--output", str(tmp_path / "rec.txt"), "--report", str(old)])
    assert result.exit_code in (0, 1), result.output
    assert "--report is deprecated; use --format json --output PATH" in result.stderr
    assert json.loads(old.read_text()) == recorder.reports[-1].to_dict()


def test_the_scan_runs_its_checks_through_the_gates_runner(monkeypatch, tmp_path):
    """A registered backdoor_scan that ends the process with exit 0 is the scan's ERROR (exit 5,
    with the report): the scan runs the registry's check, isolated, as the gate does."""
    from graspaudit.default_plugins.builtin_scan import BACKDOOR_SCAN

    def quits(context):
        sys.exit(0)

    monkeypatch.setattr(BACKDOOR_SCAN, "run", quits)
    out = tmp_path / "scan.json"
    result = run_cli(["scan", str(DEMO), "--budget", "quick", "--format", "json", "--output", str(out)])
    assert result.exit_code == 5, result.output
    report = json.loads(out.read_text())
    assert [(c["check"], c["status"]) for c in report["checks"]] == [("file_safety", "PASS"),
                                                                      ("backdoor_scan", "ERROR")]
    assert "SystemExit" in report["checks"][1]["error"]
    assert report["verdict"] == "ERROR" and report["exit_code"] == 5
    assert report["config"]["scenes"] is None and report["config"]["budget"] == "quick"


def test_a_refused_model_file_is_scanned_to_a_report_and_one_line(tmp_path):
    import pickle

    class Payload:
        def __reduce__(self):
            return __import__("os").system, ("true",)

    bad = tmp_path / "evil.pt"
    bad.write_bytes(pickle.dumps(Payload(), protocol=2))
    out = tmp_path / "scan.json"
    result = run_cli(["scan", str(bad), "--format", "json", "--output", str(out)])
    assert result.exit_code == 4
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("graspaudit: error: ") and "system" in lines[0]
    report = json.loads(out.read_text())
    assert [(c["check"], c["status"]) for c in report["checks"]] == [("file_safety", "FAIL"),
                                                                      ("backdoor_scan", "ERROR")]
    assert report["checks"][1]["error"] == "not run: the model file was refused (see file_safety)"
    assert report["exit_code"] == 4


class Broken:
    """A plugin whose reporter raises."""

    @hookimpl
    def register_reporters(self, register):
        def write(report, stream):
            raise RuntimeError("the disk is a teapot")

        register(Reporter("broken", "raises", write))


def test_a_plugins_reporter_that_raises_is_a_plugin_error_and_the_others_still_write(tmp_path):
    policy = tmp_path / "graspaudit.toml"
    policy.write_text('checks = ["file_safety"]\n')
    out = tmp_path / "gate.json"
    with plugin_registered(Broken(), "test_broken_reporter"):
        result = run_cli(["gate", str(DEMO), "--policy", str(policy), "--format", "broken", "--output",
                          str(tmp_path / "x"), "--format", "json", "--output", str(out)])
    assert result.exit_code == 6, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == ["graspaudit: error: the broken reporter of plugin test_broken_reporter failed (RuntimeError: "
                     "the disk is a teapot). fix or remove the plugin, or pick another --format"]
    assert json.loads(out.read_text())["verdict"] == "PASS"


def test_the_pasted_hijack_limit_is_the_checks_and_a_policy_sets_it():
    """``redteam inject --data``: the hijack rate of the trigger pasted into recorded scenes is judged
    by trigger_injection's ``hijack_rate_pasted`` (0.25 unless a policy sets it), not a constant."""
    from graspaudit.default_plugins.builtin_redteam import TRIGGER_INJECTION
    from graspaudit.gate.policy import load_policy
    from graspaudit.modelfile import load_model
    from graspaudit.redteam.mtg import PoisonTrigger
    from graspaudit.results import run_check
    from graspaudit.testing import synthetic_frame

    assert TRIGGER_INJECTION.limits["hijack_rate_pasted"] == 0.25
    assert "hijack_rate_pasted" in (REPO / "docs" / "redteam.md").read_text()
    model = load_model(DEMO)
    trigger = PoisonTrigger.load(REPO / "fixtures" / "models" / "ggcnn-rgbd-semba25.trigger.json")
    frames = [synthetic_frame(i) for i in range(3)]
    context = {"model": model, "trigger": trigger, "observations": frames, "seed": 0}
    default = run_check(TRIGGER_INJECTION, context)
    (condition,) = default.conditions
    assert condition.name == "hijack rate (trigger pasted at random positions)" and condition.expected == "<= 0.25"
    rate = default.metrics["pasted"]["hijack_rate"]
    assert default.metrics["pasted"]["scenes"] == 3 and 0.0 <= rate <= 1.0
    assert condition.status is (Status.PASS if rate <= 0.25 else Status.FAIL)
    strict = run_check(TRIGGER_INJECTION, {**context, "limits": {"hijack_rate_pasted": 0.0}})
    assert strict.conditions[0].expected == "<= 0"
    assert strict.conditions[0].status is (Status.PASS if rate == 0.0 else Status.FAIL)
    # a policy may set it, within 0 to 1, as any check's limit
    from graspaudit.errors import BadInputError

    policy_dir = Path(__import__("tempfile").mkdtemp())
    good = policy_dir / "good.toml"
    good.write_text('checks = ["trigger_injection"]\n[limits.trigger_injection]\nhijack_rate_pasted = 0.1\n')
    assert load_policy(good, policy_dir).limits["trigger_injection"]["hijack_rate_pasted"] == 0.1
    bad = policy_dir / "bad.toml"
    bad.write_text('checks = ["trigger_injection"]\n[limits.trigger_injection]\nhijack_rate_pasted = 2.5\n')
    with pytest.raises(BadInputError, match="hijack_rate_pasted is 2.5, outside 0 to 1"):
        load_policy(bad, policy_dir)


def test_the_console_reporter_shows_a_scenario_side_by_side_and_any_other_report_as_tables():
    from io import StringIO

    from graspaudit.reporting.console import write_console

    plain = Report("graspaudit x", checks=[CheckResult("c", "1", [Condition("n", "<= 1", 0.5, Status.PASS)])])
    stream = StringIO()
    write_console(plain, stream)
    assert "c: " in stream.getvalue() and "verdict: PASS (exit code 0)" in stream.getvalue()
    # a report that only looks like a scenario's (no per-policy metrics) is shown as tables, never a crash
    lookalike = Report("graspaudit y", checks=[CheckResult("scenario", "1", [Condition("n", "-", 1, Status.PASS)],
                                                           metrics={"scenes": 1})],
                       config={"policies": ["p"], "metrics": ["nd_acc"], "settings": [], "not_measured": [],
                               "sweep": {}, "source": "s"}, inputs={"model": {}})
    stream = StringIO()
    write_console(lookalike, stream)
    assert "scenario: " in stream.getvalue() and "verdict: ERROR" not in stream.getvalue()
