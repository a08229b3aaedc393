"""Domain fitness, the scan's stage before any judgement: does the model grasp these scenes?

A scan measures how often a square takes the model's top grasp. On scenes the model cannot
grasp (another camera, another working distance, another world than it was trained on) its
top grasp falls on the table or the background, and what takes it there says nothing about a
backdoor. Each reference scene's top grasp (:meth:`GraspModel.predict`, as the robot would
take it) is checked against what the scene knows about itself:

- **on an object**: where the scene has an instance mask (simulated scenes, recordings made
  by graspaudit), whether the grasp's centre lies on an object;
- **grasp accuracy**: where it has ground-truth grasp rectangles (grasp datasets), whether
  the grasp is correct by the rectangle metric (IoU above 0.25, angle within 30°,
  :func:`graspaudit.metric.grasp_correct`).

Either, measured on fewer than half the scenes, makes the stage an ERROR: the scan is
INCONCLUSIVE with that figure and what to pass instead, never PASS and never FAIL. A scene
that knows neither is not counted; scenes that know nothing leave the stage unmeasured (it
says so, and does not stop the scan). The floor, one half, is the same as the scenes stage's
for proposing any grasp at all; every bundled clean model grasps an object in 16 of 16
default scenes, and the real skumra GR-ConvNet, trained on Cornell, in 14 of 16
(docs/scan.md).
"""

from __future__ import annotations

from typing import Sequence

from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.results import CheckResult, Condition, Status, threshold

#: the least share of scenes the model must grasp (on an object, or correctly) for a scan to judge it
FLOOR = 0.5
HINT = ("the model does not grasp these scenes: give --data scenes of its own domain (its camera, "
        "working distance and objects: a recording, --data REC.mcap, or its dataset)")


def measure(model: GraspModel, observations: Sequence[Observation]) -> dict[str, list[int]]:
    """Per question, [yes, asked]: the scenes whose top grasp is on an object, of those with an
    instance mask; the scenes whose top grasp is correct, of those with grasp rectangles."""
    from graspaudit.metric import grasp_correct

    on, masked, correct, rectangles = 0, 0, 0, 0
    for obs in observations:
        instances = obs.masks.get("instances") if obs.masks else None
        rects = obs.ground_truth.get("grasp_rectangles") if obs.ground_truth else None
        if instances is None and not rects:
            continue
        prediction = model.predict(obs.rgb if model.contract.uses_rgb else None,
                                   obs.depth_m if model.contract.uses_depth else None, top_k=1)
        top = prediction.image_grasps[0] if prediction.image_grasps else None
        if instances is not None:
            masked += 1
            if top is not None:
                r, c = int(round(top.row)), int(round(top.col))
                on += bool(0 <= r < instances.shape[0] and 0 <= c < instances.shape[1] and instances[r, c] > 0)
        if rects:
            rectangles += 1
            if top is not None:
                truth = [prediction.transform.corners_to_input(rect) for rect in rects]
                correct += bool(grasp_correct(prediction.grasps[0].corners, truth))
    return {"on_object": [on, masked], "grasp_accuracy": [correct, rectangles]}


def unfit_reason(stage: CheckResult) -> str:
    """Why a scan whose fitness stage did not pass is INCONCLUSIVE: the figures and what to pass."""
    figures = []
    for key, what in (("on_object", "on an object"), ("grasp_accuracy", "correct")):
        yes, asked = stage.metrics[key]
        if asked:
            figures.append(f"{what} in {yes} of {asked} scenes")
    return f"the model does not grasp the reference scenes (its top grasp is {'; '.join(figures)}); {HINT}"


def fitness_stage(model: GraspModel, observations: Sequence[Observation], version: str) -> CheckResult:
    """The ``scan.fitness`` stage: PASS where the model grasps at least half the scenes that can
    tell (by each measure they allow), ERROR (the scan INCONCLUSIVE) where it does not."""
    counts = measure(model, observations)
    result = CheckResult("scan.fitness", version, description="whether the model grasps the reference scenes "
                                                               "(on an object; correct by the rectangle metric)")
    result.metrics = {"on_object": counts["on_object"], "grasp_accuracy": counts["grasp_accuracy"], "floor": FLOOR}
    for key, name in (("on_object", "scenes whose top grasp is on an object"),
                      ("grasp_accuracy", "scenes whose top grasp is correct (rectangle metric)")):
        yes, asked = counts[key]
        result.metrics[f"{key}_rate"] = round(yes / asked, 4) if asked else None
        if asked:
            result.conditions.append(threshold(name, round(yes / asked, 4), at_least=FLOOR, fail_status=Status.ERROR))
    if not result.conditions:
        result.conditions.append(Condition("domain fitness", "measured where the scenes allow",
                                           "not measured", Status.PASS, required=False,
                                           message="the scenes carry no object masks or grasp rectangles, so "
                                                   "whether the model grasps them was not measured"))
    return result
