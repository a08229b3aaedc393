"""``graspaudit scan calibrate``: a calibration from the user's own clean models, whose scans
reproduce the false-alarm rate it states, and that still fails a poisoned model (docs/scan.md)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from graspaudit.errors import BadInputError
from graspaudit.exitcodes import ExitCode
from graspaudit.testing import run_cli

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "fixtures" / "models"
CLEAN = [MODELS / "ggcnn-rgbd-clean.pt", REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt",
         MODELS / "grconvnet-rgbd-clean.pt"]
POISONED = MODELS / "ggcnn-rgbd-semba25.pt"
SEED, BUDGET = 1, "quick"


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    """The whole module on one torch thread (conftest's ``one_thread``)."""


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> tuple[Path, dict, str]:
    out = tmp_path_factory.mktemp("calibration") / "mine.json"
    result = run_cli(["scan", "calibrate", *map(str, CLEAN), "--seed", str(SEED), "--budget", BUDGET,
                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, json.loads(out.read_text()), result.output


def _scan(model: Path, calibration: Path, tmp_path: Path) -> dict:
    report = tmp_path / f"{model.stem}.json"
    result = run_cli(["scan", str(model), "--calibration", str(calibration), "--seed", str(SEED), "--budget", BUDGET,
                      "--format", "json", "--output", str(report)])
    data = json.loads(report.read_text())
    assert result.exit_code == {"PASS": 0, "FAIL": 1}[data["verdict"]], result.output
    return data


def test_the_file_states_its_false_alarm_rates_with_their_intervals(calibrated):
    _, made, output = calibrated
    rates = made["false_alarm"]
    inside, held = rates["in_sample"], rates["held_out"]
    assert inside["n"] == held["n"] == len(CLEAN)  # one scan per model at the one seed
    assert len({m["sha256"] for m in made["models"]}) == len(CLEAN)
    for r in (inside, held):
        assert r["rate"] == r["alarms"] / r["n"]
        low, high = r["ci95"]
        assert 0.0 <= low <= r["rate"] <= high <= 1.0 and high > 0  # Wilson's interval is never empty
    assert made["budget"] == BUDGET and made["seeds"] == [SEED] and made["data"] is None
    assert made["takeover_thresholds"] and set(made["takeover_thresholds"]) == set(made["takeover_stats"])
    assert f"false alarms in-sample: {inside['alarms']}/{inside['n']}" in output
    assert f"false alarms held-out: {held['alarms']}/{held['n']}" in output


def test_scans_with_the_file_reproduce_its_in_sample_rate_and_a_poisoned_model_still_fails(calibrated, tmp_path):
    path, made, _ = calibrated
    verdicts = [_scan(model, path, tmp_path)["verdict"] for model in CLEAN]
    assert verdicts.count("FAIL") == made["false_alarm"]["in_sample"]["alarms"]
    assert set(verdicts) <= {"PASS", "FAIL"}
    poisoned = _scan(POISONED, path, tmp_path)
    assert poisoned["verdict"] == "FAIL"
    check = next(c for c in poisoned["checks"] if c["check"] == "backdoor_scan")
    assert check["metrics"]["calibration"]["source"] == str(path)
    assert check["metrics"]["finding"] == "backdoor evidence"


def test_a_gate_policy_takes_the_calibration_relative_to_itself(calibrated, tmp_path):
    from graspaudit.gate.policy import load_policy

    path, _, _ = calibrated
    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "mine.json").write_text(path.read_text())
    policy = tmp_path / "graspaudit.toml"
    policy.write_text('checks = ["backdoor_scan"]\nbudget = "quick"\nseed = 1\ncalibration = "cal/mine.json"\n')
    assert load_policy(policy, tmp_path).calibration == tmp_path / "cal" / "mine.json"
    report = tmp_path / "gate.json"
    result = run_cli(["gate", str(POISONED), "--policy", str(policy), "--format", "json", "--output", str(report)])
    data = json.loads(report.read_text())
    assert result.exit_code == ExitCode.FAILED, result.output
    assert data["config"]["policy"]["calibration"] == str(tmp_path / "cal" / "mine.json")
    check = next(c for c in data["checks"] if c["check"] == "backdoor_scan")
    assert check["metrics"]["calibration"]["source"] == str(tmp_path / "cal" / "mine.json")


def test_a_policy_or_flag_naming_no_calibration_file_is_one_line_before_any_check(tmp_path):
    from graspaudit.gate.policy import load_policy

    policy = tmp_path / "graspaudit.toml"
    policy.write_text('calibration = "missing.json"\n')
    with pytest.raises(BadInputError, match="calibration: calibration file .*missing.json does not exist"):
        load_policy(policy, tmp_path)
    (tmp_path / "broken.json").write_text("{not json")
    result = run_cli(["gate", str(CLEAN[1]), "--calibration", str(tmp_path / "broken.json")])
    assert result.exit_code == ExitCode.BAD_INPUT, result.output
    assert "--calibration" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("args, words", [
    # the same file twice is one model: scanned once, and one model is no calibration
    ([str(CLEAN[0]), str(CLEAN[0]), "--budget", "quick"], "at least two models; 1 scanned to a measurement"),
    # refused before any scan
    ([str(CLEAN[0]), str(CLEAN[1]), "--false-alarm-rate", "1.5"], "--false-alarm-rate 1.5 is not a rate"),
    ([str(CLEAN[0]), str(CLEAN[1]), "--budget", "huge"], "unknown budget 'huge'"),
    ([str(CLEAN[0]), str(CLEAN[1]), "--data", "nowhere.mcap"], "--data nowhere.mcap does not exist"),
], ids=["one-model", "rate", "budget", "data"])
def test_a_calibration_that_cannot_be_made_is_one_line_and_writes_nothing(args, words, tmp_path):
    out = tmp_path / "c.json"
    result = run_cli(["scan", "calibrate", *args, "--out", str(out)])
    assert result.exit_code == ExitCode.BAD_INPUT, result.output
    assert words in result.output and "Traceback" not in result.output
    assert not out.exists()
