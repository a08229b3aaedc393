"""The scan's statistics on hand-made quality maps and outcomes: what each one measures."""

from __future__ import annotations

import numpy as np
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
    best, _, best_supp, rows = _margins(cands, controls, {12: 0.125})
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
    _, _, best_supp, rows = _margins(cands, controls, {12: 0.125})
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
