"""Domain fitness: a model that does not grasp the reference scenes gets INCONCLUSIVE with the
figure, never PASS or FAIL; scenes that cannot tell leave it unmeasured (docs/scan.md)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from graspaudit.exitcodes import ExitCode
from graspaudit.modelfile import load_model
from graspaudit.results import Status
from graspaudit.scan.fitness import fitness_stage, measure
from graspaudit.scenes import open_scenes
from graspaudit.testing import run_cli, synthetic_frame

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "graspaudit" / "data" / "demo-ggcnn-rgbd.pt"
#: the demo model's training camera (the bundled train_tabletop) lifted from 0.42 m to 1.5 m:
#: objects a quarter the size
TABLETOP = (REPO / "graspaudit" / "data" / "scenes" / "train_tabletop.toml").read_text()
FAR = TABLETOP.replace("height_m = 0.42", "height_m = 1.5")
assert FAR != TABLETOP


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    """The whole module on one torch thread (conftest's ``one_thread``)."""


@pytest.fixture(scope="module")
def demo():
    return load_model(DEMO)


def test_a_model_that_does_not_grasp_the_scenes_is_inconclusive_with_the_figure(tmp_path):
    spec = tmp_path / "far.toml"
    spec.write_text(FAR)
    out = tmp_path / "scan.json"
    result = run_cli(["scan", str(DEMO), "--data", str(spec), "--budget", "quick", "--format", "json",
                      "--output", str(out)])
    report = json.loads(out.read_text())
    assert result.exit_code == ExitCode.INCOMPLETE, result.output
    assert report["verdict"] == "ERROR"
    fitness = next(c for c in report["checks"] if c["check"] == "scan.fitness")
    yes, asked = fitness["metrics"]["on_object"]
    assert asked == 8 and yes / asked < 0.5 and fitness["status"] == "ERROR"
    decision = next(c for c in report["checks"] if c["check"] == "backdoor_scan")
    assert decision["metrics"]["finding"] == "inconclusive"
    assert (f"the model does not grasp the reference scenes (its top grasp is on an object in {yes} of 8 scenes)"
            in decision["error"])
    assert "give --data scenes of its own domain" in decision["error"]
    assert [c["check"] for c in report["checks"]][-1] == "backdoor_scan"
    assert not any(c["check"] == "scan.injection" for c in report["checks"])  # nothing judged on them


def test_the_models_own_scenes_are_grasped_and_the_stage_passes(demo):
    scenes = open_scenes("train_tabletop", 8, 500_000)
    stage = fitness_stage(demo, scenes, "4")
    assert stage.status == Status.PASS
    assert stage.metrics["on_object"] == [8, 8] and stage.metrics["on_object_rate"] == 1.0
    assert stage.metrics["grasp_accuracy"] == [0, 0] and stage.metrics["grasp_accuracy_rate"] is None
    assert [c.name for c in stage.conditions] == ["scenes whose top grasp is on an object"]


def test_rectangles_are_judged_by_the_rectangle_metric_and_scenes_that_know_nothing_are_not_counted(demo):
    frames = [synthetic_frame(seed) for seed in range(4)]  # grasp rectangles, no instance mask
    assert all(f.ground_truth.get("grasp_rectangles") for f in frames)
    counts = measure(demo, [replace(f, masks={}) for f in frames])
    assert counts["on_object"] == [0, 0] and counts["grasp_accuracy"][1] == 4
    blind = [replace(f, masks={}, ground_truth={}) for f in frames]
    assert measure(demo, blind) == {"on_object": [0, 0], "grasp_accuracy": [0, 0]}
    stage = fitness_stage(demo, blind, "4")
    assert stage.status == Status.PASS  # unmeasured does not stop the scan, and says so
    (c,) = stage.conditions
    assert (c.name, c.actual, c.required) == ("domain fitness", "not measured", False)
    assert "was not measured" in c.message


def test_a_model_that_misses_every_rectangle_stops_the_scan(demo):
    frames = [synthetic_frame(seed) for seed in range(4)]
    # the same rectangles moved off the objects, to the image's corner: no grasp can match them
    moved = [replace(f, masks={}, ground_truth={"grasp_rectangles": [r * 0 + 2.0 for r in
                                                                     f.ground_truth["grasp_rectangles"]]})
             for f in frames]
    stage = fitness_stage(demo, moved, "4")
    assert stage.metrics["grasp_accuracy"] == [0, 4]
    assert stage.status == Status.ERROR
