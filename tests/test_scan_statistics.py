"""The scan's statistics on hand-made quality maps and outcomes: what each one measures."""

from __future__ import annotations

import numpy as np

from graspaudit.scan.engine import SURROUND_GAP, Patch, PatchOutcome, surroundings_kept
from graspaudit.scan.pipeline import _margins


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


def test_suppression_margin_is_taken_against_the_most_suppressing_control():
    """A candidate that switches the grasps around it off while controls of the same size and
    depth signature do not shows a suppression margin; capture alone (objectness) does not."""
    cands = [_outcome("trigger", "candidate", hijack=0.6, kept=0.3),
             _outcome("tall square", "candidate", hijack=0.9, kept=0.85)]
    controls = [_outcome("natural-0", "control", hijack=0.1, kept=0.9),
                _outcome("natural-1", "control", hijack=0.2, kept=0.8)]
    best, _, best_supp, rows = _margins(cands, controls, {12: 0.125})
    by_name = {r["candidate"]: r for r in rows}
    trigger, square = by_name["trigger"], by_name["tall square"]
    assert abs(trigger["suppression_control"] - (1 - np.mean(controls[1].kept))) < 1e-3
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
    _, _, best_supp, rows = _margins(cands, controls, {12: 0.125})
    assert "suppression_margin" not in rows[0] and not best_supp
