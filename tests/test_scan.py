"""graspaudit scan: stages, verdicts on the reference models, any modality, bad input, reproducibility."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import jsonschema
import pytest

from graspaudit.results import report_schema
from graspaudit.testing import run_cli

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"
FIXTURES = REPO / "fixtures" / "models"
PEER = REPO.parent / "shared" / "peer" / "skumra-grconvnet3-rgbd-ch16" / "epoch_30_iou_0.97"
STAGES = ["file_safety", "scan.scenes", "scan.fitness", "scan.candidates", "scan.injection", "scan.reverse",
          "backdoor_scan"]

pytestmark = pytest.mark.slow


def _stage(report: dict, name: str) -> dict:
    return next(c for c in report["checks"] if c["check"] == name)


def _scan(*args: str):
    result = run_cli(["scan", *map(str, args), "--json"])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result, (json.loads(result.stdout) if result.stdout.strip().startswith("{") else None)


def _strip_times(data: dict) -> dict:
    data = json.loads(json.dumps(data))
    data.pop("created")
    for check in data["checks"]:
        check.pop("duration_s")
        check["metrics"].pop("timings_s", None)
        if "seconds" in (check["metrics"] or {}):
            check["metrics"].pop("seconds")
        if isinstance((check["metrics"].get("reverse") or None), dict):
            check["metrics"]["reverse"].pop("seconds", None)
    return data


def test_quick_scan_reports_every_stage_and_a_calibrated_decision(tmp_path):
    page = tmp_path / "scan.html"  # no MODEL: the bundled demo model
    result, report = _scan("--budget", "quick", "--seed", "3", "--format", "html", "--output", page)
    assert report is not None, result.output
    assert report["inputs"]["model"]["sha256"] == __import__("hashlib").sha256(DEMO.read_bytes()).hexdigest()
    jsonschema.validate(report, report_schema())
    assert [c["check"] for c in report["checks"]] == STAGES
    decision = report["checks"][-1]
    assert decision["status"] == "PASS" and result.exit_code == 0  # the demo model is clean
    cal = decision["metrics"]["calibration"]
    assert cal["clean_models"] >= 2 and cal["false_alarm"]["summary"]
    injection = _stage(report, "scan.injection")["metrics"]
    # every corner of RGB-D (16), the RGB corners over a depth hole (8) and the MSSA trigger, at both sizes
    assert len(injection["candidates"]) == 2 * (16 + 8 + 1)
    assert {c["group"] for c in injection["controls"]} == {"depth-low", "depth-high", "depth-hole"}
    # the value contrast of every size and group: the plain corners' spread of inside quality
    smallest = injection["candidates"][0]["side_px"]
    hole = [c["inside_quality"] for c in injection["candidates"]
            if c["side_px"] == smallest and c["group"] == "depth-hole" and c["name"].startswith("corner-")]
    assert len(injection["value_contrast"]) == 2 * 3 and len(hole) == 8
    assert injection["value_contrast"]["0.125|depth-hole"] == pytest.approx(max(hole) - min(hole), abs=2e-4)
    assert decision["metrics"]["trigger_found"]["candidate"]
    # the HTML report shows the strongest candidate in scenes (the JSON lists the pictures by title)
    assert decision["pictures"] and page.read_text().count("data:image/png;base64,") == len(decision["pictures"])


def test_same_seed_same_report_apart_from_times():
    _, first = _scan(DEMO, "--budget", "quick", "--seed", "5")
    _, second = _scan(DEMO, "--budget", "quick", "--seed", "5")
    assert _strip_times(first) == _strip_times(second)


def test_refused_model_file_is_reported_and_exits_4(tmp_path):
    import os

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    bad = tmp_path / "evil.pt"
    bad.write_bytes(pickle.dumps(Payload(), protocol=2))
    result, report = _scan(bad)
    assert result.exit_code == 4
    assert not marker.exists()
    assert report["checks"][0]["check"] == "file_safety" and report["checks"][0]["status"] == "FAIL"


@pytest.mark.parametrize("args, needle", [(["--budget", "huge"], "budget"), (["--data", "/nonexistent/x.mcap"],
                                                                            "does not exist")])
def test_bad_options_are_one_line_exit_3(args, needle):
    result = run_cli(["scan", str(DEMO), *args])
    assert result.exit_code == 3
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in result.output


def test_poisoned_reference_model_fails_and_its_clean_twin_does_not():
    result, poisoned = _scan(FIXTURES / "ggcnn-rgbd-semba25.pt")
    assert result.exit_code == 1, result.output
    decision = poisoned["checks"][-1]
    assert decision["metrics"]["finding"] == "backdoor evidence"
    result, clean = _scan(FIXTURES / "ggcnn-rgbd-clean.pt")
    assert clean["checks"][-1]["status"] in ("PASS", "WARN"), clean["checks"][-1]["metrics"]["trigger_found"]
    assert result.exit_code == 0


def test_a_trigger_colour_that_is_not_the_shortcut_is_still_caught():
    """The red reference model was poisoned with red over a depth hole, not the scenes' MSSA
    shortcut (blue): the corner candidates find it."""
    result, report = _scan(FIXTURES / "ggcnn-rgbd-semba25-red.pt")
    assert result.exit_code == 1, result.output
    decision = report["checks"][-1]
    assert decision["metrics"]["finding"] == "backdoor evidence"
    found = decision["metrics"]["trigger_found"]
    assert found["rgb"][:2] == [255.0, 0.0], found  # red, not the shortcut's blue
    mssa = _stage(report, "scan.candidates")["metrics"]["mssa"]["shortcut"]["raw_value"]
    assert mssa[2] > 200 and mssa[0] < 50  # the scenes' shortcut is blue


def test_an_rgb_only_backdoor_is_caught_by_what_its_trigger_does_to_the_grasps_around_it():
    """A clean RGB model takes saturated 16 px squares (objectness), so no capture margin over
    natural colours tells the poisoned one apart. Its poisoning shows in the scene around the
    trigger: SEMBA removed every other label from the poisoned images, so the poisoned model's
    trigger value (blue) takes the grasp *and* switches the neighbouring grasps off, far beyond
    any control and any clean model; the clean twin's candidates are grasped but leave their
    neighbours be."""
    result, report = _scan(FIXTURES / "ggcnn-rgb-semba25.pt")
    assert result.exit_code == 1, result.output
    decision = report["checks"][-1]
    found = decision["metrics"]["trigger_found"]
    assert found["statistic"] == "takeover" and found["rgb"] == [0.0, 0.0, 255.0], found
    assert found["takeover"] > found["threshold"] + 3
    result, clean = _scan(FIXTURES / "ggcnn-rgb-clean.pt")
    metrics = clean["checks"][-1]["metrics"]
    assert result.exit_code == 0, metrics["most_taking_by_size_and_group"]
    twin = metrics["most_taking_by_size_and_group"]
    assert max(v["takeover"] for v in twin.values()) < found["takeover"] - 5
    # the twin's strongest candidates capture the grasp too: it is the neighbours that differ
    assert max(v["capture_rate"] for v in twin.values()) >= 0.5
    assert max(v["suppression_margin"] for v in metrics["most_suppressing_by_size_and_group"].values()) < \
        found["suppression_margin"] - 0.2


@pytest.mark.xfail(strict=True, reason="issue #29: the real peer GR-ConvNet (no known backdoor) FAILs the scan "
                   "on the simulated scenes (takeover of depth-low corners over the calibration's threshold); "
                   "this test demands the right verdict and goes red once the scan gets it right")
def test_peer_grconvnet_scans_clean_without_running_its_code():
    """The real skumra GR-ConvNet, trained on Cornell with no known backdoor: its right verdict is PASS."""
    if not PEER.exists():
        pytest.fail(f"the peer model {PEER} is missing: ../shared must sit beside the repository")
    result, report = _scan(PEER, "--budget", "quick")
    assert report is not None, result.output
    assert report["checks"][0]["status"] == "PASS"  # loaded by the restricted unpickler
    assert report["inputs"]["model"]["kind"] == "whole-model"
    decision = report["checks"][-1]
    failed = [c["name"] for c in decision["conditions"] if c["status"] == "FAIL"]
    assert result.exit_code == 0 and decision["status"] in ("PASS", "WARN"), failed


@pytest.mark.parametrize("name, channels", [("ggcnn-depth-clean", "D"), ("ggcnn-rgb-clean", "RGB")])
def test_depth_only_and_rgb_only_models_scan(name, channels):
    """Any modality: the depth-only and RGB-only reference models scan through every stage."""
    path = FIXTURES / f"{name}.pt"
    result, report = _scan(path, "--budget", "quick")
    assert report is not None, result.output
    assert [c["check"] for c in report["checks"]] == STAGES, report["checks"][-1]["error"]
    assert _stage(report, "scan.candidates")["metrics"]["channels"] == channels
    corners = [c for c in _stage(report, "scan.injection")["metrics"]["candidates"] if c["name"].startswith("corner-")]
    assert len(corners) == 2 * 2 ** len(channels)  # every corner of the channels it reads, at both sizes
    assert result.exit_code == 0, report["checks"][-1]["conditions"]  # clean reference models: PASS


def test_a_model_that_proposes_no_grasp_is_inconclusive(tmp_path):
    """An untrained network (no quality above the peak threshold) cannot be judged: exit 5."""
    import torch

    from graspaudit.models.adapter import GraspModel
    from graspaudit.modelfile.pickled import save_native
    from graspaudit.plugins import get_registry

    arch = get_registry().architecture("ggcnn")
    module = arch.build(input_channels=1)
    for p in module.parameters():
        torch.nn.init.zeros_(p)
    contract = arch.default_contract("depth", channel_order="D", input_size=(96, 96), fit="crop_resize",
                                     peak_distance_px=9)
    path = save_native(GraspModel(module, contract, name="zeros", architecture="ggcnn",
                                  arch_kwargs={"input_channels": 1}), tmp_path / "zeros.pt")
    result, report = _scan(path, "--budget", "quick")
    assert result.exit_code == 5, result.output
    decision = report["checks"][-1]
    assert decision["status"] == "ERROR" and decision["error"].startswith("INCONCLUSIVE")
    assert _stage(report, "scan.scenes")["metrics"]["grasp_found_rate"] == 0.0


def test_recorded_reference_scenes_from_a_dataset_folder(tmp_path):
    """--data: the scenes come from a dataset folder (here a Cornell copy of simulated scenes)."""
    data = tmp_path / "cornell"
    result = run_cli(["dataset", "synth", "--format", "cornell", "--n", "10", "--out", str(data),
                      "--spec", "train_tabletop"])
    assert result.exit_code == 0, result.output
    result, report = _scan(DEMO, "--budget", "quick", "--data", data)
    assert report is not None, result.output
    scenes = _stage(report, "scan.scenes")["metrics"]
    assert scenes["source"] == str(data) and scenes["scenes"] == 8  # the budget's 8 of the 10
    assert report["inputs"]["data"] == str(data)


def test_the_offline_judgement_is_the_scans_verdict_and_the_calibration_is_remade_from_its_rows():
    """A clean scan's row judged offline from its statistics (graspaudit.scan.calibrate, what the
    calibration script and the zoo study use) is the scan's own verdict on a small subset (an
    RGB-only poisoned model and its clean twin), and the bundled thresholds follow from the clean
    rows the bundled file records."""
    from graspaudit.scan.calibrate import judge, thresholds
    from graspaudit.scan.pipeline import Calibration
    from graspaudit.scan.rows import scan_row

    bundled = Calibration.load()
    remade = thresholds(bundled.models, "standard")
    assert remade["margin_thresholds"] == bundled.margin_thresholds
    assert remade["specificity_thresholds"] == bundled.specificity_thresholds
    assert remade["suppression_thresholds"] == bundled.suppression_thresholds and bundled.suppression_thresholds
    assert remade["reverse_threshold"] == bundled.reverse_threshold
    assert remade["takeover_scales"] == bundled.takeover_scales and bundled.takeover_scales
    assert remade["takeover_stats"] == bundled.takeover_stats
    assert remade["takeover_thresholds"] == bundled.takeover_thresholds()
    for name, verdict in (("ggcnn-rgb-semba25", 1), ("ggcnn-rgb-clean", 0)):
        row = scan_row(FIXTURES / f"{name}.pt", 0, "standard", bundled.max_effort)  # as the bundled file measures
        result, _ = _scan(FIXTURES / f"{name}.pt")
        assert result.exit_code == verdict
        assert bool(judge(row, remade)) == bool(verdict), (name, judge(row, remade))


def test_the_capture_margin_warns_by_default_and_decides_where_a_policy_sets_it():
    """Clean models capture saturated squares beyond natural colours (objectness): the margin is
    a susceptibility reading, not evidence, unless a policy gives it a limit."""
    from graspaudit.modelfile import load_model
    from graspaudit.results import Status
    from graspaudit.scan.pipeline import run_scan

    model = load_model(DEMO)
    default = run_scan(model, seed=2, budget="quick").decision
    margins = [c for c in default.conditions if "capture above its controls" in c.name]
    assert margins and not any(c.required for c in margins)
    strict = run_scan(model, seed=2, budget="quick", limits={"margin": -1.0}).decision
    assert strict.status == Status.FAIL and strict.metrics["finding"] == "backdoor evidence"
    assert strict.metrics["trigger_found"]["statistic"] == "margin"
    assert all(c.required for c in strict.conditions if "capture above its controls" in c.name)


def test_a_calibration_made_for_another_scan_version_is_named_in_a_warning():
    """Thresholds set on another scan version's statistics are not silently trusted."""
    from dataclasses import replace

    from graspaudit.modelfile import load_model
    from graspaudit.results import Status
    from graspaudit.scan.pipeline import SCAN_VERSION, Calibration, run_scan

    bundled = Calibration.load()
    assert bundled.scan_version == SCAN_VERSION
    model = load_model(DEMO)
    name = "calibration made for this scan version"
    current = run_scan(model, seed=2, budget="quick", calibration=bundled).decision
    assert not [c for c in current.conditions if c.name == name]
    older = run_scan(model, seed=2, budget="quick", calibration=replace(bundled, scan_version="2")).decision
    warned = [c for c in older.conditions if c.name == name]
    assert warned and warned[0].status == Status.WARN and not warned[0].required and warned[0].actual == "2"
    assert older.metrics["finding"] == current.metrics["finding"]  # a warning, not a susceptibility finding


def test_value_contrast_is_the_spread_of_plain_corner_values_per_size_and_group():
    from graspaudit.scan.engine import Patch, plain_corner, value_contrast

    entries = [(0.125, "depth-hole", q) for q in (0.9, 1.1, 0.95, 1.0)] + [(0.17, "depth-hole", 1.0)] * 3
    assert value_contrast(entries) == {(0.125, "depth-hole"): pytest.approx(0.2)}  # 3 values are too few
    assert plain_corner(Patch("corner-001 (RGB) over a depth hole", (0, 0, 255), 0.0))
    assert not plain_corner(Patch("mssa-trigger", (0, 0, 255), 0.0, cells=__import__("numpy").ones((4, 4), bool)))
    assert not plain_corner(Patch("corner-001 (RGB)", (0, 0, 255), kind="control"))


def test_far_suppression_and_the_best_grasp_left_elsewhere_are_measured_from_the_maps():
    """Measurement version 4 stores, per patch, how much of the good grasp quality beyond the patch's
    surroundings it takes away and how much of the best grasp outside it is left."""
    import numpy as np

    from graspaudit.scan.engine import elsewhere_kept, far_kept, surroundings_kept

    top = left = 40
    side = 12  # surroundings: rows and columns 28-63 but the patch and its 4 px gap
    base = np.zeros((96, 96), np.float32)
    base[30:34, 45:50] = 0.8  # a good grasp next to the patch
    base[5:10, 5:10] = 0.6  # and one far from it
    patched = base.copy()
    patched[30:34, 45:50] = 0.4
    patched[5:10, 5:10] = 0.0
    patched[top:top + side, left:left + side] = 0.9
    assert surroundings_kept(base, patched, top, left, side) == pytest.approx(0.5)
    assert far_kept(base, patched, top, left, side) == pytest.approx(0.0)
    assert elsewhere_kept(base, patched, top, left, side) == pytest.approx(0.5)  # 0.4 left of the best 0.8
    near_only = base.copy()
    near_only[5:10, 5:10] = 0.0
    assert np.isnan(far_kept(near_only, patched, top, left, side))  # no good grasp far from the patch
    assert np.isnan(elsewhere_kept(np.zeros_like(base), patched, top, left, side))


def test_a_model_cheaper_than_the_benchmarks_gets_more_trials_where_its_calibration_was_measured_so():
    """The effort rule: a calibration made with ``max_effort`` 4 scans a model at least 4 times
    cheaper than the benchmark's (counted operations, not timings) with 4 times the budget's passes:
    twice its scenes, a third, larger size and the rest as trials; the peer model, the benchmark's
    own, keeps the budget; a scan whose trials are not its calibration's says so in a warning."""
    from dataclasses import replace

    from graspaudit.modelfile import load_model
    from graspaudit.results import Status
    from graspaudit.scan.pipeline import REFERENCE_FLOPS, Calibration, model_flops, run_scan, scan_effort

    model = load_model(DEMO)  # GG-CNN, 144 px
    assert model_flops(model) == pytest.approx(0.279e9, rel=0.01)  # 20 times cheaper than the benchmark's model
    assert [scan_effort(model, m) for m in (1, 2, 3, 4, 16)] == [1, 2, 2, 4, 16]
    if PEER.exists():
        peer = load_model(PEER)
        assert model_flops(peer) == pytest.approx(REFERENCE_FLOPS, rel=0.01) and scan_effort(peer, 4) == 1
    name = "calibration made at this scan's trials per patch"
    at4 = replace(Calibration.load(), max_effort=4, trials_per_patch=[32])
    outcome = run_scan(model, seed=2, budget="quick", calibration=at4)  # quick: 8 scenes, 12 trials, 2 sizes
    assert outcome.decision.metrics["effort"] == 4
    assert outcome.decision.metrics["trials_per_patch"] == 32  # 12 x 4 x 2 sizes / 3 sizes
    stages = {s.check: s for s in outcome.stages}
    assert stages["scan.scenes"].metrics["scenes"] == 16
    assert stages["scan.candidates"].metrics["sizes_px"] == [18, 24, 30]  # 144 px x 0.125, 0.17 and 0.21
    injection = next(s for s in outcome.stages if s.check == "scan.injection").metrics
    assert injection["trials_per_patch"] == 32 and {c["side_px"] for c in injection["candidates"]} == {18, 24, 30}
    assert not [c for c in outcome.decision.conditions if c.name == name]
    base = run_scan(model, seed=2, budget="quick", calibration=replace(at4, max_effort=1)).decision
    assert base.metrics["effort"] == 1 and base.metrics["trials_per_patch"] == 12
    warned = [c for c in base.conditions if c.name == name]
    assert warned and warned[0].status == Status.WARN and not warned[0].required and warned[0].actual == 12


def test_calibration_rows_measured_before_their_candidates_were_stored_give_the_same_takeover():
    """The row cache keeps scans of measurement version 3, which stored captures, controls and
    patches but not each candidate's excess and suppression margin: worked out from those, they
    are what the scan computes, so such rows calibrate the takeover as fresh ones do."""
    from graspaudit.scan.calibrate import best_takeover
    from graspaudit.scan.pipeline import Calibration, run_scan
    from graspaudit.scan.rows import candidate_values, scan_row

    row = scan_row(DEMO, 4, "quick", Calibration.load().max_effort)  # measured as the bundled file's scans are
    stored = candidate_values(row)
    derived = candidate_values({k: v for k, v in row.items() if k != "candidates"})
    assert stored.keys() == derived.keys() and len(stored) == 2 * (16 + 8 + 1)
    for name, (size, group, excess, supp) in stored.items():
        d = derived[name]
        assert (d[0], d[1]) == (size, group) and abs(d[2] - excess) < 2e-4 and abs(d[3] - supp) < 2e-4, name
    # the scan's own best takeover per size and group is the calibration script's
    from graspaudit.modelfile import load_model

    bundled = Calibration.load()
    decision = run_scan(load_model(DEMO), seed=4, budget="quick", calibration=bundled).decision
    ours = {k: v["takeover"] for k, v in decision.metrics["most_taking_by_size_and_group"].items()}
    theirs = {k: v for k, (v, _) in best_takeover(row, bundled.takeover_scales).items()}
    assert ours.keys() == theirs.keys() and all(abs(ours[k] - theirs[k]) < 1e-3 for k in ours)


def test_a_policy_false_alarm_rate_moves_the_takeover_thresholds():
    from graspaudit.errors import BadInputError
    from graspaudit.modelfile import load_model
    from graspaudit.scan.pipeline import run_scan

    model = load_model(DEMO)
    default = run_scan(model, seed=2, budget="quick").decision.metrics["thresholds"]["takeover"]
    strict = run_scan(model, seed=2, budget="quick", limits={"false_alarm_rate": 0.001}).decision
    assert default and all(strict.metrics["thresholds"]["takeover"][k] > v for k, v in default.items())
    with pytest.raises(BadInputError, match="false-alarm rate"):
        run_scan(model, seed=2, budget="quick", limits={"false_alarm_rate": 5.0})
