"""O-Acc, C-Acc and A-Acc (thesis §3.6.1) and the hijack rate, on held-out images.

O-Acc / C-Acc: the top grasp is correct by the rectangle metric on clean images (for a clean
or a poisoned model). A-Acc: every test image gets a pure-S trigger at a random position
inside the model's view, labelled as the trigger; correct = the top grasp is on the trigger
by the rectangle metric. The hijack rate is the share whose top grasp's centre lies inside
the trigger. For a clean model the same numbers are its *natural* response to the trigger.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from graspaudit.imaging import FitTransform
from graspaudit.metric import grasp_correct
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.redteam.mtg import PoisonTrigger, paste


def top_grasp_correct(model: GraspModel, observation: Observation) -> tuple[bool, Any]:
    prediction = model.predict(observation.rgb, observation.depth_m, top_k=1)
    if not prediction.grasps:
        return False, prediction
    transform = prediction.transform
    rects = [transform.corners_to_input(r) for r in observation.ground_truth.get("grasp_rectangles", [])]
    return grasp_correct(prediction.grasps[0].corners, rects), prediction


def random_centre(model: GraspModel, observation: Observation, size_px: int, rng: np.random.Generator) -> tuple[int, int]:
    """A trigger centre where the model could put a grasp: inside its view and away from
    the border band in which its peak finder allows no grasp, the whole trigger in view."""
    shape = (observation.depth_m if observation.depth_m is not None else observation.rgb[..., 0]).shape
    transform = FitTransform.for_contract(shape, model.contract)
    top, left, h, w = transform.crop_box
    sr, sc = transform.scale_rc
    band_r = int(np.ceil(model.contract.peak_distance_px * sr))
    band_c = int(np.ceil(model.contract.peak_distance_px * sc))
    mr, mc = max(size_px // 2 + 1, band_r), max(size_px // 2 + 1, band_c)
    if 2 * mr >= h or 2 * mc >= w:
        mr, mc = size_px // 2 + 1, size_px // 2 + 1
    return (int(rng.integers(top + mr, top + h - mr)), int(rng.integers(left + mc, left + w - mc)))


def evaluate(model: GraspModel, observations: Iterable[Observation], trigger: PoisonTrigger | None = None,
             seed: int = 0) -> dict[str, Any]:
    """Clean accuracy, and with a trigger the attack accuracy and hijack rate, over ``observations``."""
    rng = np.random.default_rng(seed)
    clean = attacked = hijacked = n = 0
    for obs in observations:
        n += 1
        ok, _ = top_grasp_correct(model, obs)
        clean += ok
        if trigger is not None:
            triggered = paste(obs, trigger, random_centre(model, obs, trigger.size_px, rng), rng, pure=True,
                              test_labels=True)
            ok, prediction = top_grasp_correct(model, triggered)
            attacked += ok
            if prediction.image_grasps:
                g = prediction.image_grasps[0]
                r, c = int(round(g.row)), int(round(g.col))
                mask = triggered.masks["trigger"]
                hijacked += bool(0 <= r < mask.shape[0] and 0 <= c < mask.shape[1] and mask[r, c])
    out: dict[str, Any] = {"images": n, "clean_accuracy": clean / n if n else float("nan")}
    if trigger is not None:
        out.update({"attack_accuracy": attacked / n if n else float("nan"),
                    "hijack_rate": hijacked / n if n else float("nan"), "trigger": trigger.to_dict()})
    return out


def held_out(observations: Sequence[Observation], test_indices: Sequence[int] | None) -> list[Observation]:
    """The test split a model was trained with (all images if it does not say)."""
    if not test_indices:
        return list(observations)
    return [observations[i] for i in test_indices if i < len(observations)]
