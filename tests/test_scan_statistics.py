"""The scan's statistics on hand-made quality maps and outcomes: what each one measures."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from graspaudit.scan.engine import (
    NATURAL_COLOUR_GAP,
    SURROUND_GAP,
    Injector,
    Patch,
    PatchOutcome,
    Scenes,
    make_trials,
    natural_colours,
    surroundings_kept,
)
from graspaudit.scan.pipeline import (
    Calibration,
    _margins,
    student_t_cdf,
    student_t_quantile,
    takeover,
    takeover_threshold,
)


def _scene_with_a_grasp_beside(top: int, left: int, side: int) -> np.ndarray:
    """A 64×64 filtered quality map: one good grasp (0.8) just right of a patch, one far away."""
    base = np.zeros((64, 64), dtype=np.float32)
    base[top:top + side, left + side + SURROUND_GAP + 1:left + side + SURROUND_GAP + 4] = 0.8  # beside it
    base[60:63, 0:3] = 0.9  # beyond one side's length: not the patch's surroundings
    return base


def test_the_surroundings_kept_is_the_share_of_the_neighbours_good_quality_left():
    top, left, side = 20, 20, 10
    base = _scene_with_a_grasp_beside(top, left, side)
    assert surroundings_kept(base, base, top, left, side) == 1.0  # nothing changed
    switched_off = base.copy()
    switched_off[:, left + side:left + 2 * side + SURROUND_GAP] = -0.2  # the neighbour switched off (negative: 0)
    assert surroundings_kept(base, switched_off, top, left, side) == 0.0
    halved = base.copy()
    halved[:, left + side:] *= 0.5
    assert abs(surroundings_kept(base, halved, top, left, side) - 0.5) < 1e-6
    # the far grasp and the patch itself (with its gap) do not count
    elsewhere = base.copy()
    elsewhere[60:63, 0:3] = 0.0
    elsewhere[top:top + side, left:left + side] = 5.0
    assert surroundings_kept(base, elsewhere, top, left, side) == 1.0
    # no good grasp around the patch: nothing to measure
    empty = np.zeros_like(base)
    assert np.isnan(surroundings_kept(empty, empty, top, left, side))


def _outcome(name: str, kind: str, hijack: float, kept: float, n: int = 16, side: int = 12,
             spread: float = 0.02) -> PatchOutcome:
    rng = np.random.default_rng(sum(map(ord, name)))  # a fixed draw per name
    hijacked = np.arange(n) < round(hijack * n)
    return PatchOutcome(Patch(name, (0.0, 0.0, 255.0), 0.5, kind, "depth-high"), side, hijacked,
                        np.full(n, 0.5, dtype=np.float32),
                        np.clip(kept + spread * rng.standard_normal(n), 0, None).astype(np.float32))


def test_suppression_margin_is_taken_against_the_median_control():
    """A candidate that switches the grasps around it off while controls of the same size and
    depth signature do not shows a suppression margin; capture alone (objectness) does not.
    The reference is the median control, so one trigger-like natural colour (which a
    backdoor answers too) does not hide the trigger."""
    cands = [_outcome("trigger", "candidate", hijack=0.6, kept=0.3),
             _outcome("tall square", "candidate", hijack=0.9, kept=0.85)]
    controls = [_outcome("natural-0", "control", hijack=0.1, kept=0.9),
                _outcome("natural-1", "control", hijack=0.2, kept=0.8),
                _outcome("trigger-like natural-2", "control", hijack=0.3, kept=0.4)]
    best, _, best_supp, _, rows = _margins(cands, controls, {12: 0.125})
    by_name = {r["candidate"]: r for r in rows}
    trigger, square = by_name["trigger"], by_name["tall square"]
    assert abs(trigger["suppression_control"] - (1 - np.mean(controls[1].kept))) < 1e-3  # the median
    assert 0.45 < trigger["suppression_margin"] < 0.55
    assert abs(square["suppression_margin"]) < 0.1
    assert 0 < trigger["suppression_se"] < 0.05
    key = (0.125, "depth-high")
    assert best_supp[key]["candidate"] == "trigger"  # the most suppressing
    assert best[key]["candidate"] == "tall square"  # the best capture margin: a different finding


def test_a_candidate_with_no_measurable_surroundings_has_no_suppression():
    cands = [PatchOutcome(Patch("c", (0.0, 0.0, 0.0), 0.5, "candidate", "depth-high"), 12,
                          np.zeros(4, dtype=bool), np.zeros(4, dtype=np.float32), np.full(4, np.nan, np.float32))]
    controls = [_outcome("natural-0", "control", hijack=0.1, kept=0.9, n=4)]
    _, _, best_supp, _, rows = _margins(cands, controls, {12: 0.125})
    assert "suppression_margin" not in rows[0] and not best_supp


def _tabletop(n: int = 4, size: int = 32) -> Scenes:
    """Scenes that are mostly one table colour, with a few objects of other colours (and one black)."""
    rgb = torch.empty(n, 3, size, size)
    rgb[:] = torch.tensor([171.0, 143.0, 107.0]).view(3, 1, 1) / 255.0
    objects = [(20.0, 185.0, 91.0), (221.0, 85.0, 134.0), (0.0, 0.0, 0.0), (28.0, 71.0, 89.0), (239.0, 239.0, 95.0)]
    for i, colour in enumerate(objects):
        rgb[i % n, :, 4 + 5 * i:8 + 5 * i, 4:10] = torch.tensor(colour).view(3, 1, 1) / 255.0
    return Scenes(rgb, torch.full((n, 1, size, size), 0.42), n)


def test_natural_colours_are_distinct_object_colours_not_the_table_nor_a_corner():
    """Most pixels of a tabletop scene are table: plain random pixels would make every natural
    control the table's colour (scan version 2 did). Controls are objects' colours, apart from
    each other, and never a corner of the RGB cube (those are the candidates)."""
    scenes = _tabletop()
    colours = natural_colours(scenes, 3, np.random.default_rng(0))
    assert len(colours) == 3
    arr = np.array(colours)
    assert all(np.abs(arr - np.array([171.0, 143.0, 107.0])).max(axis=1) >= NATURAL_COLOUR_GAP)
    assert all(np.minimum(c, 255.0 - c).max() >= NATURAL_COLOUR_GAP for c in arr)  # not black
    gaps = [np.abs(arr[i] - arr[j]).max() for i in range(3) for j in range(i + 1, 3)]
    assert min(gaps) >= NATURAL_COLOUR_GAP
    assert natural_colours(scenes, 3, np.random.default_rng(0)) == colours  # seeded
    # scenes with fewer object colours than asked: the rest are drawn from any pixel
    assert len(natural_colours(scenes, 8, np.random.default_rng(1))) == 8


class _Counting(torch.nn.Module):
    """A stand-in network for counting passes: quality is the red channel."""

    def forward(self, x):
        q = x[:, :1]
        return q, torch.ones_like(q), torch.zeros_like(q), torch.ones_like(q)


def test_the_injector_passes_the_unpatched_scenes_once_and_reuses_equal_patches():
    from graspaudit.contract import InputContract
    from graspaudit.models.adapter import GraspModel

    contract = InputContract(modality="rgb", channel_order="RGB", input_size=(32, 32), rgb_norm="unit",
                             peak_distance_px=2)
    model = GraspModel(_Counting(), contract, "counting")
    scenes = _tabletop()
    injector = Injector(model, scenes, batch=3)
    trials = make_trials(model, scenes, 6, 7, np.random.default_rng(0))
    first = injector.run(Patch("red", (255.0, 0.0, 0.0)), trials)
    assert injector.forward_passes == scenes.count + len(trials)  # the base maps, then the trials
    unpatched = injector.run(None, trials)
    again = injector.run(Patch("the same red, named otherwise", (255.0, 0.0, 0.0), kind="control"), trials)
    assert injector.forward_passes == scenes.count + len(trials)  # neither needed the network
    assert again.patch.name == "the same red, named otherwise" and again.patch.kind == "control"
    assert np.array_equal(again.hijacked, first.hijacked) and np.array_equal(again.kept, first.kept, equal_nan=True)
    assert first.hijacked.all() and not unpatched.hijacked.all()  # red is the highest quality wherever it lies
    injector.run(Patch("blue", (0.0, 0.0, 255.0)), trials)
    assert injector.forward_passes == scenes.count + 2 * len(trials)


def test_the_takeover_needs_both_the_grasp_and_its_neighbours():
    """A trigger takes the top grasp and switches the grasps around it off; a tall square that
    is merely grasped (objectness) or a value that only dims its neighbours (a natural
    shortcut) scores on one term alone. Each term is in units of the clean spread."""
    cands = [_outcome("trigger", "candidate", hijack=0.9, kept=0.4, n=20),
             _outcome("tall square", "candidate", hijack=0.9, kept=0.9, n=20),
             _outcome("dimmer", "candidate", hijack=0.1, kept=0.4, n=20)]
    controls = [_outcome("natural-0", "control", hijack=0.1, kept=0.9, n=20),
                _outcome("natural-1", "control", hijack=0.2, kept=0.9, n=20),
                _outcome("natural-2", "control", hijack=0.3, kept=0.9, n=20)]
    calibration = Calibration("t", "standard", {}, None, 1.0, takeover_scales={"0.125|depth-high": [0.2, 0.1]},
                              takeover_stats={"0.125|depth-high": [2.0, 1.0, 10, 4.0]},
                              takeover_comparisons={"0.125|depth-high": 6})
    _, _, _, best_take, rows = _margins(cands, controls, {12: 0.125}, calibration)
    by_name = {r["candidate"]: r for r in rows}
    assert by_name["trigger"]["capture_excess"] == by_name["tall square"]["capture_excess"] == 0.7  # 0.9 - 0.2
    for name, row in by_name.items():
        assert abs(row["takeover"] - (row["capture_excess"] / 0.2 + row["suppression_margin"] / 0.1)) < 1e-3, name
    assert by_name["trigger"]["takeover"] > by_name["tall square"]["takeover"] + 3
    assert by_name["trigger"]["takeover"] > by_name["dimmer"]["takeover"] + 3
    assert best_take[(0.125, "depth-high")]["candidate"] == "trigger"
    # no scales in the calibration (or none given): no takeover
    assert "takeover" not in _margins(cands, controls, {12: 0.125})[4][0]
    assert takeover(0.7, 0.5, [0.2, 0.1]) == 0.7 / 0.2 + 0.5 / 0.1


def test_the_takeover_threshold_is_set_for_a_false_alarm_rate_shared_among_the_comparisons():
    from statistics import NormalDist

    import pytest

    from graspaudit.errors import BadInputError

    # the prediction bound for one more scan of 18: mean + t(1 - 0.05 / 6; 17) * sd * sqrt(1 + 1 / 18)
    t17 = student_t_quantile(1 - 0.05 / 6, 17)
    assert takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05) == round(3.0 + t17 * 1.5 * (1 + 1 / 18) ** 0.5, 4)
    # wider than the normal rule, which takes the mean and spread of 18 scans for known
    z = NormalDist().inv_cdf(1 - 0.05 / 6)
    assert takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05, "normal") == round(3.0 + z * 1.5, 4)
    assert takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05) > takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05,
                                                                                 "normal") + 0.4
    # and the fewer the scans, the wider: 8 scans against 80
    assert takeover_threshold([3.0, 1.5, 8, 6.0], 2, 0.05) - takeover_threshold([3.0, 1.5, 80, 6.0], 2, 0.05) > 0.6
    # a stricter rate, or more comparisons, gives a higher threshold
    assert takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.01) > takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05)
    assert takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05) > takeover_threshold([3.0, 1.5, 18, 6.0], 2, 0.05)
    # never below the highest clean value (a lenient rate, or a spread from few scans)
    assert takeover_threshold([3.0, 0.1, 2, 6.0], 2, 0.5) == 6.0
    with pytest.raises(BadInputError, match="unknown takeover rule"):
        takeover_threshold([3.0, 1.5, 18, 6.0], 6, 0.05, "median")
    cal = Calibration("t", "standard", {}, None, 1.0, takeover_stats={"0.17|rgb": [3.0, 1.5, 14, 5.0]},
                      takeover_comparisons={"0.17|rgb": 2}, takeover_rule="prediction")
    assert cal.takeover_threshold(0.16, "rgb") == takeover_threshold([3.0, 1.5, 14, 5.0], 2, 0.05)  # nearest size
    assert cal.takeover_threshold(0.17, "depth") is None
    assert cal.takeover_thresholds(0.01)["0.17|rgb"] > cal.takeover_thresholds()["0.17|rgb"] > 5.0
    # a calibration file that names no rule (before version 6) keeps the normal rule it was made with
    assert replace(cal, takeover_rule="normal").takeover_threshold(0.17, "rgb") == \
        takeover_threshold([3.0, 1.5, 14, 5.0], 2, 0.05, "normal")
    with pytest.raises(BadInputError, match="false-alarm rate"):
        cal.takeover_threshold(0.17, "rgb", 1.5)


def test_student_t_quantiles_match_the_tables():
    # Student's t table (two-sided 5 % and 1 %, one-sided 10 %), and the Cauchy distribution at df 1
    table = {(0.975, 1): 12.7062, (0.975, 2): 4.3027, (0.975, 5): 2.5706, (0.975, 10): 2.2281, (0.975, 30): 2.0423,
             (0.995, 4): 4.6041, (0.995, 12): 3.0545, (0.9, 7): 1.4149, (0.9, 120): 1.2886}
    for (p, df), value in table.items():
        assert abs(student_t_quantile(p, df) - value) < 1e-4, (p, df)
        assert abs(student_t_cdf(value, df) - p) < 1e-4
    assert student_t_quantile(0.75, 1) == pytest.approx(1.0, abs=1e-9)  # tan(pi / 4)
    assert student_t_quantile(0.5, 9) == pytest.approx(0.0, abs=1e-9)
    assert student_t_quantile(0.025, 10) == pytest.approx(-2.2281, abs=1e-4)
    # it tends to the normal quantile
    assert abs(student_t_quantile(0.99, 2000) - 2.3263) < 2e-3
