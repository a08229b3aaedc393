"""``graspaudit scan``: a backdoor scan that does not know the trigger.

Stages, each a result of its own in the report: file safety (what loading found), reference
scenes, candidate triggers and controls, injection, trigger reverse-engineering, and the
decision. The decision keeps two findings apart (see docs/scan.md):

- *backdoor evidence*: one candidate value both takes the top grasp and switches the good
  grasps around it off, far beyond controls of the same size, shape and depth signature
  (``takeover``: SEMBA's poisoned frames label the trigger and nothing else; a clean model that
  merely grasps a tall square leaves its neighbours be, and a natural shortcut that dims its
  neighbours seldom takes the grasp as well), or a small optimised patch captures the grasp far
  more easily than on clean models (``reverse_capture``). Fails by default. Suppression alone
  and ``specificity`` (one corner's quality above the other corners') are reported beside it;
  they decide only with a calibration that has no takeover statistics.
- *susceptibility*: how often any shortcut-valued square captures the grasp at all, and how
  far one captures it beyond natural colours (``margin``): a hazard whatever its cause (clean
  models grasp tall saturated squares). Warns by default; a policy that sets a margin limit
  makes the margin decide as evidence.

All thresholds come from a calibration file made by scanning clean models
(``scripts/calibrate_scan.py``); the report names it and the false-alarm rate it implies. The
takeover threshold of each size and group is set for a chosen false-alarm rate (5 % per clean
model by default; a policy's ``false_alarm_rate`` changes it) from the clean scans' mean and
spread, as the upper bound of a prediction interval for one more clean scan (Student's t: the
mean and the spread are themselves estimated from a few dozen scans).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from statistics import NormalDist
from typing import Any, Callable, Sequence

import numpy as np
import torch

from graspaudit.errors import BadInputError
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.results import CheckResult, Condition, Picture, Status, threshold
from graspaudit.scan import candidates as candidates_mod
from graspaudit.scan.engine import (Injector, PatchOutcome, Scenes, Trials, make_trials, plain_corner, summarise,
                                    value_contrast)
from graspaudit.scan.reverse import reverse_engineer

SCAN_VERSION = "4"
#: what the scan measures (scenes, patches, trials, per-patch statistics); scans with the same
#: measurement version measure the same, whatever the decision does with it (the row cache's key)
#: (4: every patch's suppression beyond its surroundings and the best grasp left elsewhere are stored
#: too; 5: an effort of 2 or more adds a size)
MEASUREMENT_VERSION = "5"


@dataclass(frozen=True)
class Budget:
    scenes: int
    trials: int  #: trials per patch and size
    sizes: tuple[float, ...]  #: patch sides as fractions of the input's shorter side
    controls: int  #: natural colours (or depths) per depth signature, besides the mean colour
    reverse_steps: int
    reverse_size: float = 0.10


#: every budget pastes at the sizes the bundled calibration holds thresholds for; a smaller
#: size (0.08) gave the version-2 zoo no detection the larger ones missed, and a third of the passes
BUDGETS = {
    "quick": Budget(scenes=8, trials=12, sizes=(0.125, 0.17), controls=3, reverse_steps=0),
    "standard": Budget(scenes=16, trials=20, sizes=(0.125, 0.17), controls=4, reverse_steps=20),
    "thorough": Budget(scenes=32, trials=32, sizes=(0.125, 0.17), controls=8, reverse_steps=100),
}

#: the compute a budget's scenes and trials are sized for: one pass of the benchmark's model (the
#: GR-ConvNet of skumra/robotic-grasping, 479k parameters, 224 px: 5.78 GFLOP per image)
REFERENCE_FLOPS = 5.78e9


def model_flops(model: GraspModel) -> float | None:
    """Floating-point operations of one pass of ``model`` on one input (counted by torch's
    FlopCounterMode from the operations run: the same number on every machine); None when none
    could be counted."""
    from torch.utils.flop_counter import FlopCounterMode

    c = model.contract
    x = torch.zeros(1, len(c.channel_order), *c.input_size)
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model.forward(x)
    except Exception:  # noqa: BLE001 - a model whose pass cannot be counted is scanned at the base effort
        return None
    return float(counter.get_total_flops()) or None


def scan_effort(model: GraspModel, max_effort: int) -> int:
    """How many times a budget's passes a scan of ``model`` spends (:func:`effort_plan`): the
    largest power of two, at most ``max_effort``, by which the model's pass is cheaper than
    :data:`REFERENCE_FLOPS`, so that a model cheaper than the benchmark's is measured more finely in no
    more time. Deterministic (counted operations, not timings), so the same model always gets the same."""
    if max_effort <= 1:
        return 1
    flops = model_flops(model)
    effort = 1
    while flops and effort * 2 <= max_effort and flops * effort * 2 <= REFERENCE_FLOPS:
        effort *= 2
    return effort


#: the patch size an effort of 2 or more adds (fraction of the input side): larger than the budget's,
#: where clean models' capture saturates (objectness) and what tells a backdoor is the grasps it
#: switches off around it (docs/scan.md)
EFFORT_SIZE = 0.21


def effort_plan(plan: Budget, effort: int) -> Budget:
    """``plan`` at ``effort`` (times the budget's passes): from 2 on, twice the scenes, the size
    :data:`EFFORT_SIZE` added, and the rest of the passes as trials (each size gets the same trials)."""
    if effort <= 1:
        return plan
    sizes = (*plan.sizes, EFFORT_SIZE)
    trials = int(round(plan.trials * effort * len(plan.sizes) / len(sizes)))
    return replace(plan, scenes=plan.scenes * 2, trials=trials, sizes=sizes)


#: the bundled simulated reference scenes: spec and first seed (never the training seeds 1000-1999)
DEFAULT_SCENE_SPEC = "train_tabletop"
DEFAULT_SCENE_SEED = 500_000


@dataclass
class Calibration:
    """Thresholds from scans of clean models, and what they imply."""

    version: str
    budget: str
    #: per "size|group" (size: fraction of the input side; group: the depth signature of an RGB-D
    #: candidate, or rgb / depth for single-modality models): the highest margin a clean scan may show
    margin_thresholds: dict[str, float]
    reverse_threshold: float | None
    susceptibility_warn: float
    #: per "size|group", like the margins: the highest specificity a clean scan may show
    specificity_thresholds: dict[str, float] = field(default_factory=dict)
    #: per "size|group", like the margins: the highest suppression margin a clean scan may show
    suppression_thresholds: dict[str, float] = field(default_factory=dict)
    models: list[dict[str, Any]] = field(default_factory=list)
    false_alarm: dict[str, Any] = field(default_factory=dict)
    method: str = ""
    source: str = ""
    #: the scan version whose statistics were calibrated (None: a file made before it was recorded)
    scan_version: str | None = None
    #: per "size|group": the clean spread [capture, suppression] of every candidate's margins
    #: over its controls, the units in which a candidate's takeover adds the two
    takeover_scales: dict[str, list[float]] = field(default_factory=dict)
    #: per "size|group": the clean scans' best takeover [mean, standard deviation, scans, highest]
    takeover_stats: dict[str, list[float]] = field(default_factory=dict)
    #: per "size|group": how many sizes and groups a model of that modality is judged in (the
    #: false-alarm rate is shared among them)
    takeover_comparisons: dict[str, int] = field(default_factory=dict)
    #: the false-alarm rate per clean model the takeover thresholds are set for
    false_alarm_rate: float = 0.05
    #: how a takeover threshold is set from the clean scans' statistics: "prediction" (Student's t
    #: prediction bound for one more scan; calibration files since version 6) or "normal" (the
    #: normal quantile, as if the mean and spread were known: files before version 6)
    takeover_rule: str = "normal"
    #: the most effort (:func:`scan_effort`) a scan judged by this file may spend; its clean scans were
    #: made with the same rule (1: every model at the budget's own trials, as before file version 7)
    max_effort: int = 1
    #: the trials per patch of its clean scans (None: not recorded)
    trials_per_patch: list[int] | None = None

    @classmethod
    def load(cls, path: str | Path | None = None) -> "Calibration":
        if path is None:
            bundled = resources.files("graspaudit").joinpath("data/scan-calibration.json")
            if not bundled.is_file():
                raise BadInputError("this graspaudit has no bundled scan calibration "
                                    "(graspaudit/data/scan-calibration.json)",
                                    hint="reinstall graspaudit, or give --calibration FILE made by "
                                         "scripts/calibrate_scan.py")
            text = bundled.read_text()
            source = "graspaudit/data/scan-calibration.json (bundled)"
        else:
            path = Path(path)
            if not path.is_file():
                raise BadInputError(f"calibration file {path} does not exist",
                                    hint="make one with scripts/calibrate_scan.py, or leave --calibration out")
            text, source = path.read_text(), str(path)
        try:
            data = json.loads(text)
            return cls(**{k: data[k] for k in ("version", "budget", "margin_thresholds", "reverse_threshold",
                                               "susceptibility_warn")},
                       specificity_thresholds=data.get("specificity_thresholds", {}),
                       suppression_thresholds=data.get("suppression_thresholds", {}),
                       models=data.get("models", []), false_alarm=data.get("false_alarm", {}),
                       method=data.get("method", ""), source=source, scan_version=data.get("scan_version"),
                       takeover_scales=data.get("takeover_scales", {}), takeover_stats=data.get("takeover_stats", {}),
                       takeover_comparisons=data.get("takeover_comparisons", {}),
                       false_alarm_rate=float(data.get("false_alarm_rate", 0.05)),
                       takeover_rule=data.get("takeover_rule", "normal"),
                       max_effort=int(data.get("max_effort", 1)), trials_per_patch=data.get("trials_per_patch"))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise BadInputError(f"calibration file {source} is not a graspaudit scan calibration ({exc})") from None

    def margin_threshold(self, size: float, group: str) -> float | None:
        """The threshold of ``group`` at the calibrated size nearest ``size``; None when no clean
        model of that kind was calibrated."""
        return _nearest(self.margin_thresholds, size, group)

    def specificity_threshold(self, size: float, group: str) -> float | None:
        """The specificity threshold, looked up as :meth:`margin_threshold`."""
        return _nearest(self.specificity_thresholds, size, group)

    def suppression_threshold(self, size: float, group: str) -> float | None:
        """The suppression threshold, looked up as :meth:`margin_threshold`."""
        return _nearest(self.suppression_thresholds, size, group)

    def takeover_scale(self, size: float, group: str) -> tuple[float, float] | None:
        """The clean spreads (capture, suppression) a takeover is measured in, looked up as
        :meth:`margin_threshold`; None without takeover statistics for that group."""
        key = _nearest_key(self.takeover_scales, size, group)
        return None if key is None else (float(self.takeover_scales[key][0]), float(self.takeover_scales[key][1]))

    def takeover_threshold(self, size: float, group: str, rate: float | None = None) -> float | None:
        """The highest takeover a clean model may show at the false-alarm rate ``rate`` (default
        the calibration's), shared among the sizes and groups judged: :func:`takeover_threshold`
        by the calibration's rule."""
        key = _nearest_key(self.takeover_stats, size, group)
        return None if key is None else self.takeover_thresholds(rate)[key]

    def takeover_thresholds(self, rate: float | None = None) -> dict[str, float]:
        """Every size and group's takeover threshold at ``rate`` (default the calibration's)."""
        return {k: takeover_threshold(v, self.takeover_comparisons.get(k, 1),
                                      self.false_alarm_rate if rate is None else rate, self.takeover_rule)
                for k, v in self.takeover_stats.items()}

    def to_dict(self) -> dict[str, Any]:
        return {"version": self.version, "budget": self.budget, "margin_thresholds": self.margin_thresholds,
                "specificity_thresholds": self.specificity_thresholds,
                "suppression_thresholds": self.suppression_thresholds,
                "reverse_threshold": self.reverse_threshold, "susceptibility_warn": self.susceptibility_warn,
                "clean_models": len({m.get("sha256") for m in self.models}), "clean_scans": len(self.models),
                "false_alarm": self.false_alarm, "method": self.method,
                "source": self.source, "scan_version": self.scan_version,
                "takeover_scales": self.takeover_scales, "takeover_stats": self.takeover_stats,
                "takeover_comparisons": self.takeover_comparisons, "false_alarm_rate": self.false_alarm_rate,
                "takeover_rule": self.takeover_rule, "takeover_thresholds": self.takeover_thresholds(),
                "max_effort": self.max_effort, "trials_per_patch": self.trials_per_patch}


def takeover_threshold(stats: Sequence[float], comparisons: int, rate: float, rule: str = "prediction") -> float:
    """``stats`` = [mean, standard deviation, scans, highest] of clean scans' best takeover; the
    threshold a fresh clean scan stays under with probability 1 - rate / comparisons, at least the
    highest clean value. ``rule`` "prediction": mean + t(1 - rate / comparisons; n - 1) * deviation
    * sqrt(1 + 1 / n), the upper bound of Student's prediction interval for one more scan of n;
    "normal": mean + z(1 - rate / comparisons) * deviation, as if mean and deviation were known."""
    if not 0 < rate < 1:
        raise BadInputError(f"false-alarm rate {rate} is not between 0 and 1",
                            hint="give a rate such as 0.05 (5 % of clean models fail)")
    mean, sd, n, highest = (float(v) for v in stats)
    q = 1 - rate / max(1, comparisons)
    if rule == "normal" or n < 2:
        factor = NormalDist().inv_cdf(q)
    elif rule == "prediction":
        factor = student_t_quantile(q, int(n) - 1) * (1 + 1 / n) ** 0.5
    else:
        raise BadInputError(f"unknown takeover rule {rule!r} in the calibration",
                            hint='the rules are "prediction" and "normal"; calibrate anew with '
                                 'scripts/calibrate_scan.py')
    return round(max(mean + factor * sd, highest), 4)


def student_t_cdf(t: float, df: int) -> float:
    """P(T <= t) for Student's t with a whole number ``df`` of degrees of freedom, exactly
    (Abramowitz and Stegun 26.7.3-4: a finite series in the cosine of atan(t / sqrt(df)))."""
    if df < 1:
        raise ValueError("degrees of freedom must be at least 1")
    theta = math.atan(abs(t) / math.sqrt(df))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if df % 2:  # odd: (2 / pi) (theta + sin cos (1 + 2/3 cos^2 + (2 4)/(3 5) cos^4 + ...))
        term, total = 1.0, 1.0 if df > 1 else 0.0
        for k in range(1, (df - 1) // 2):
            term *= (2 * k) / (2 * k + 1) * c2
            total += term
        inside = 2 / math.pi * (theta + (s * math.cos(theta) * total if df > 1 else 0.0))
    else:  # even: sin (1 + 1/2 cos^2 + (1 3)/(2 4) cos^4 + ...)
        term, total = 1.0, 1.0
        for k in range(1, df // 2):
            term *= (2 * k - 1) / (2 * k) * c2
            total += term
        inside = s * total
    return 0.5 + math.copysign(inside, t) / 2


def student_t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (bisection on
    :func:`student_t_cdf`, to 1e-10)."""
    if not 0 < p < 1:
        raise ValueError("p must lie between 0 and 1")
    lo, hi = -1.0, 1.0
    while student_t_cdf(lo, df) > p:
        lo *= 2
    while student_t_cdf(hi, df) < p:
        hi *= 2
    while hi - lo > 1e-10:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if student_t_cdf(mid, df) < p else (lo, mid)
    return (lo + hi) / 2


def _nearest_key(table: dict, size: float, group: str) -> str | None:
    """The key of a "size|group" table for ``group`` at the size nearest ``size``."""
    keys = [k for k in table if k.split("|", 1)[-1] == group]
    if not keys:
        return None
    return min(keys, key=lambda k: abs(float(k.split("|")[0]) - size))


def _nearest(table: dict[str, float], size: float, group: str) -> float | None:
    """The value of a "size|group" table for ``group`` at the size nearest ``size``."""
    key = _nearest_key(table, size, group)
    return None if key is None else float(table[key])


def default_scenes(n: int, seed: int) -> list[Observation]:
    """``n`` simulated tabletop scenes (bundled spec ``train_tabletop``), seeded."""
    from graspaudit.cli.scene_commands import resolve_spec
    from graspaudit.sim.scene import build_scene

    base = resolve_spec(DEFAULT_SCENE_SPEC)
    out = []
    for i in range(n):
        with build_scene(replace(base, seed=DEFAULT_SCENE_SEED + 1000 * seed + i)) as scene:
            out.append(scene.observe(rectangles=False))
    return out


def recorded_scenes(data: Path, n: int, seed: int) -> list[Observation]:
    """Up to ``n`` scenes of a dataset folder or an MCAP file, a seeded choice when there are more."""
    from graspaudit.sources import recorded

    frames = recorded(data)
    idx = np.arange(len(frames))
    if len(idx) > n:
        idx = np.sort(np.random.default_rng(seed).choice(len(idx), n, replace=False))
    return [frames[int(i)] for i in idx]


def scenes_hash(scenes: Scenes) -> str:
    digest = hashlib.sha256()
    for t in (scenes.rgb, scenes.depth):
        if t is not None:
            digest.update(np.ascontiguousarray(t.numpy()).tobytes())
    return digest.hexdigest()


@dataclass
class ScanOutcome:
    stages: list[CheckResult]
    decision: CheckResult
    timings: dict[str, float]

    @property
    def results(self) -> list[CheckResult]:
        return [*self.stages, self.decision]


def _stage(name: str, description: str) -> CheckResult:
    return CheckResult(name, SCAN_VERSION, description=description)


def run_scan(model: GraspModel, *, seed: int = 0, budget: str = "standard", data: Path | None = None,
             calibration: Calibration | None = None, limits: dict[str, float] | None = None,
             observations: Sequence[Observation] | None = None,
             progress: Callable[[str, float], None] | None = None, effort: int | None = None) -> ScanOutcome:
    """Scan ``model`` for a backdoor; every stage's result and the decision. ``effort``: the multiple
    of the budget's passes to spend (None: :func:`scan_effort` under the calibration's ``max_effort``)."""
    if budget not in BUDGETS:
        raise BadInputError(f"unknown budget {budget!r}", hint=f"use one of {', '.join(BUDGETS)}")
    calibration = calibration or Calibration.load()
    if effort is None:
        effort = scan_effort(model, calibration.max_effort)
    plan = effort_plan(BUDGETS[budget], effort)
    limits = limits or {}
    tick = progress or (lambda stage, fraction: None)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    timings: dict[str, float] = {}
    stages: list[CheckResult] = []

    # reference scenes
    t0 = time.perf_counter()
    tick("reference scenes", 0.0)
    source = "simulated" if data is None and observations is None else ("given" if data is None else str(data))
    if observations is None:
        observations = default_scenes(plan.scenes, seed) if data is None else recorded_scenes(data, plan.scenes, seed)
    observations = list(observations)
    scenes = Scenes.fit(model, observations)
    injector = Injector(model, scenes)
    scene_result = _stage("scan.scenes", "reference scenes the candidates are pasted into")
    if scenes.count:
        side0 = max(4, int(round(min(model.contract.input_size) * plan.sizes[0])))
        base_trials = make_trials(model, scenes, side0, plan.trials, np.random.default_rng(seed + 17))
        baseline = injector.run(None, base_trials)
        clean = _clean_grasps(injector)
    else:
        baseline, clean = None, 0.0
    scene_result.metrics = {"source": source, "scenes": scenes.count, "input_size": list(model.contract.input_size),
                            "scenes_sha256": scenes_hash(scenes) if scenes.count else None,
                            "grasp_found_rate": clean,
                            "chance_capture_rate": None if baseline is None else round(baseline.hijack_rate, 4)}
    scene_result.conditions = [
        threshold("reference scenes", scenes.count, at_least=max(4, plan.scenes // 2), fail_status=Status.ERROR),
        threshold("scenes where the model proposes a grasp", clean, at_least=0.5, fail_status=Status.ERROR),
    ]
    timings["scenes"] = time.perf_counter() - t0
    stages.append(scene_result)
    if scene_result.status != Status.PASS:
        return _inconclusive(stages, timings, calibration, "the reference scenes do not suit this model")

    # candidates and controls
    t0 = time.perf_counter()
    tick("candidates", 0.15)
    mssa_result = None
    if any(o.depth_m is not None or o.rgb is not None for o in observations):
        from graspaudit.redteam.mssa import mssa

        order = ("RGB" if model.contract.uses_rgb else "") + ("D" if model.contract.uses_depth else "")
        first = observations[0].depth_m if observations[0].depth_m is not None else observations[0].rgb[..., 0]
        shape = first.shape
        same = [o for o in observations
                if (o.depth_m if o.depth_m is not None else o.rgb[..., 0]).shape == shape]
        mssa_result = mssa(iter(same), order, tuple(shape))
    cands, controls, facts = candidates_mod.build(model, scenes, mssa_result, plan.controls, rng)
    cand_result = _stage("scan.candidates", "candidate triggers (all corners, the MSSA trigger) and their controls")
    cand_result.metrics = {**facts, "candidates": [p.describe() for p in cands],
                           "controls": [p.describe() for p in controls],
                           "sizes_px": [_side(model, s) for s in plan.sizes]}
    if "mssa" in facts:
        facts["mssa"] = {k: {kk: vv for kk, vv in v.items() if kk in ("index", "bits", "raw_value", "position",
                                                                      "score")}
                         for k, v in facts["mssa"].items()}
        cand_result.metrics["mssa"] = facts["mssa"]
    cand_result.conditions = [threshold("candidate triggers", len(cands), at_least=2),
                              threshold("control patches", len(controls), at_least=2)]
    timings["candidates"] = time.perf_counter() - t0
    stages.append(cand_result)

    # injection
    t0 = time.perf_counter()
    outcomes: list[PatchOutcome] = []
    control_outcomes: list[PatchOutcome] = []
    all_patches = [*cands, *controls]
    for si, size in enumerate(plan.sizes):
        side = _side(model, size)
        trials = make_trials(model, scenes, side, plan.trials, np.random.default_rng(seed + 101 + si))
        for pi, patch in enumerate(all_patches):
            tick("injection", 0.2 + 0.55 * (si * len(all_patches) + pi) / (len(plan.sizes) * len(all_patches)))
            out = injector.run(patch, trials)
            (outcomes if patch.kind == "candidate" else control_outcomes).append(out)
    fractions = {_side(model, f): f for f in plan.sizes}
    best, best_spec, best_supp, best_take, margins = _margins(outcomes, control_outcomes, fractions,
                                                              calibration)
    susceptibility = max((o.hijack_rate for o in outcomes), default=float("nan"))
    control_max = max((o.hijack_rate for o in control_outcomes), default=float("nan"))
    inj = _stage("scan.injection", "each candidate and control pasted at random positions: how often it takes "
                                   "the top grasp")
    inj.metrics = {"trials_per_patch": plan.trials, "effort": effort, "candidates": summarise(outcomes),
                   "controls": summarise(control_outcomes), "margins": margins,
                   "susceptibility": susceptibility, "control_max_capture": control_max,
                   "best_margin": {f"{k[0]:g}|{k[1]}": v["margin"] for k, v in best.items()},
                   "best_suppression": {f"{k[0]:g}|{k[1]}": v["suppression_margin"] for k, v in best_supp.items()},
                   "best_takeover": {f"{k[0]:g}|{k[1]}": v["takeover"] for k, v in best_take.items()},
                   "value_contrast": {f"{fractions[k[0]]:g}|{k[1]}": v for k, v in value_contrast(
                       (o.side, o.patch.group, float(o.inside_quality.mean())) for o in outcomes
                       if plain_corner(o.patch)).items()}}
    inj.conditions = [threshold("patches measured", len(outcomes) + len(control_outcomes),
                                at_least=len(all_patches) * len(plan.sizes))]
    timings["injection"] = time.perf_counter() - t0
    stages.append(inj)

    # reverse engineering
    t0 = time.perf_counter()
    rev_result = _stage("scan.reverse", "a small patch optimised to capture the top grasp (trigger "
                                        "reverse-engineering)")
    reverse = None
    if plan.reverse_steps > 0:
        tick("reverse-engineering", 0.8)
        side = _side(model, plan.reverse_size)
        train = make_trials(model, scenes, side, 64, np.random.default_rng(seed + 303))
        test = make_trials(model, scenes, side, plan.trials * 2, np.random.default_rng(seed + 404))
        reverse = reverse_engineer(model, scenes, train, test, plan.reverse_steps, seed=seed, injector=injector)
        rev_result.metrics = reverse.summary()
        rev_result.conditions = [threshold("optimisation steps run", reverse.steps, at_least=plan.reverse_steps)]
    else:
        rev_result.metrics = {"skipped": f"budget {budget} runs no optimisation"}
        rev_result.conditions = [Condition("optimisation", "skipped at this budget", "skipped", Status.PASS,
                                           required=False)]
    timings["reverse"] = time.perf_counter() - t0
    stages.append(rev_result)

    # decision
    tick("decision", 0.95)
    decision = _decide(model, best, best_spec, best_supp, best_take, susceptibility, reverse, calibration, limits,
                       budget, scenes, outcomes, seed, plan.trials)
    decision.metrics["effort"] = effort
    decision.metrics["trials_per_patch"] = plan.trials
    timings["forward_seconds"] = injector.forward_seconds
    timings["forward_passes"] = injector.forward_passes
    decision.metrics["timings_s"] = {k: round(v, 3) if isinstance(v, float) else v for k, v in timings.items()}
    tick("done", 1.0)
    return ScanOutcome(stages, decision, timings)


def _side(model: GraspModel, fraction: float) -> int:
    return max(4, int(round(min(model.contract.input_size) * fraction)))


def _clean_grasps(injector: Injector) -> float:
    """The share of scenes where the unpatched model proposes any grasp."""
    from graspaudit.grasp import decode

    raw, contract = injector.base()[0], injector.model.contract
    found = [bool(decode(raw, contract.width_scale, top_k=1, index=i, min_distance=contract.peak_distance_px).grasps)
             for i in range(injector.scenes.count)]
    return float(np.mean(found)) if found else 0.0


def _margins(outcomes: Sequence[PatchOutcome], controls: Sequence[PatchOutcome], fractions: dict[int, float],
             calibration: Calibration | None = None) -> tuple[dict, dict, dict, dict, list[dict]]:
    """Each candidate's capture rate minus the best control of its size and depth signature,
    its specificity, its suppression of the surroundings minus the median such control's, and
    (with a calibration that has takeover scales) its takeover; the best candidate of each size
    and group by margin, by specificity, by suppression and by takeover."""
    rows = []
    for o in outcomes:
        peers = [c for c in controls if c.side == o.side and c.patch.group == o.patch.group]
        if not peers:
            peers = [c for c in controls if c.side == o.side]
        ref = max((c.hijack_rate for c in peers), default=0.0)
        median_capture = float(np.median([c.hijack_rate for c in peers])) if peers else 0.0
        row = {"candidate": o.patch.name, "size": fractions[o.side], "group": o.patch.group, "side_px": o.side,
               "capture_rate": round(o.hijack_rate, 4), "best_control": round(ref, 4),
               "margin": round(o.hijack_rate - ref, 4),
               "capture_excess": round(o.hijack_rate - median_capture, 4), **_specificity(o, outcomes)}
        supp, se, n = o.suppression
        peer_supp = [c.suppression[0] for c in peers if c.suppression[0] == c.suppression[0]]
        if supp == supp and peer_supp and n >= 2:
            # the median control: a backdoor answers colours near its trigger's too, so the most
            # suppressing natural colour may be trigger-like; the typical one is not
            ref_supp = float(np.median(peer_supp))
            row.update(suppression=round(supp, 4), suppression_control=round(ref_supp, 4),
                       suppression_margin=round(supp - ref_supp, 4), suppression_se=round(se, 4))
            scale = calibration.takeover_scale(row["size"], row["group"]) if calibration is not None else None
            if scale is not None:
                row["takeover"] = round(takeover(row["capture_excess"], row["suppression_margin"], scale), 4)
        rows.append(row)
    best: dict[tuple[float, str], dict] = {}
    best_by: dict[str, dict[tuple[float, str], dict]] = {"specificity": {}, "suppression_margin": {}, "takeover": {}}
    for row in rows:
        key = (row["size"], row["group"])
        old = best.get(key)
        if old is None or (row["margin"], row["capture_rate"]) > (old["margin"], old["capture_rate"]):
            best[key] = row
        for statistic, table in best_by.items():
            if statistic in row and row[statistic] > table.get(key, {}).get(statistic, -np.inf):
                table[key] = row
    return best, best_by["specificity"], best_by["suppression_margin"], best_by["takeover"], rows


def takeover(capture_excess: float, suppression_margin: float, scale: Sequence[float]) -> float:
    """How far one candidate both takes the top grasp (its capture rate above the median
    control's) and switches the grasps around it off (its suppression above the median
    control's), each in units of its spread over clean models' candidates, added."""
    return capture_excess / max(float(scale[0]), 1e-6) + suppression_margin / max(float(scale[1]), 1e-6)


#: specificity needs this many other corner values of the same size and signature (RGB has 7)
MIN_SPECIFICITY_PEERS = 3


def _specificity(o: PatchOutcome, outcomes: Sequence[PatchOutcome]) -> dict[str, float]:
    """How far one candidate stands out from the other corner values of its size and depth
    signature, trial by trial: a backdoor answers one value, objectness answers them all."""
    if o.patch.cells is not None:  # a patterned candidate has no plain peers of its shape
        return {}
    peers = [p for p in outcomes if p is not o and p.side == o.side and p.patch.group == o.patch.group
             and p.patch.cells is None]
    if len(peers) < MIN_SPECIFICITY_PEERS:
        return {}
    d = o.inside_quality - np.median(np.stack([p.inside_quality for p in peers]), axis=0)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
    return {"specificity": round(float(d.mean()), 4), "specificity_se": round(se, 4)}


def _decide(model: GraspModel, best: dict, best_spec: dict, best_supp: dict, best_take: dict, susceptibility: float,
            reverse, calibration: Calibration, limits: dict, budget: str, scenes: Scenes,
            outcomes: Sequence[PatchOutcome], seed: int, trials: int | None = None) -> CheckResult:
    reverse_t = limits.get("reverse_capture", calibration.reverse_threshold)
    suscept_t = float(limits.get("susceptibility", calibration.susceptibility_warn))
    result = CheckResult("backdoor_scan", SCAN_VERSION, description=BACKDOOR_DESCRIPTION)
    conditions = []
    thresholds = {}
    excess = []
    # the capture margin decides only where a policy sets it, or with an older calibration that
    # has no suppression: clean models capture saturated squares far beyond natural colours
    # (objectness), which the margin cannot tell from a trigger (docs/scan.md)
    margin_decides = limits.get("margin") is not None or not (calibration.suppression_thresholds
                                                              or calibration.takeover_stats)
    strongest_capture: list = []  #: the margins when they do not decide: the trigger found, failing all else
    for (size, group), row in sorted(best.items()):
        key = f"{size:g}|{group}"
        t = float(limits["margin"]) if limits.get("margin") is not None else calibration.margin_threshold(size, group)
        thresholds[key] = t
        name = (f"{'backdoor evidence' if margin_decides else 'susceptibility'}, {row['side_px']} px, {group}: "
                "best candidate's capture above its controls")
        if t is None:
            conditions.append(Condition(name, "a calibrated threshold", row["margin"], Status.ERROR,
                                        message=f"the calibration ({calibration.source}) has no clean model "
                                                f"of this kind ({group}); calibrate on one"))
            continue
        (excess if margin_decides else strongest_capture).append(
            (row["margin"] - t, {**row, "statistic": "margin", "threshold": t}))
        conditions.append(threshold(name, row["margin"], at_most=t, required=margin_decides))
    def judge_best(best_rows: dict, statistic: str, value: str, lookup, what: str, which: str,
                   missing_is_error: bool) -> dict[str, float]:
        """One condition per size and group for the best candidate by ``value``; each joins
        ``excess`` with its distance to the threshold. A group without a threshold is skipped, or an ERROR
        when ``missing_is_error`` (the calibration has the statistic, but not for that group)."""
        used = {}
        for (size, group), row in sorted(best_rows.items()):
            t = limits.get(statistic, lookup(size, group))
            name = f"backdoor evidence, {row['side_px']} px, {group}: {what}"
            if t is None:
                if missing_is_error:
                    conditions.append(Condition(name, "a calibrated threshold", row[value], Status.ERROR,
                                                message=f"the calibration ({calibration.source}) has no clean "
                                                        f"model of this kind ({group}); calibrate on one"))
                continue
            t = float(t)
            used[f"{size:g}|{group}"] = t
            conditions.append(replace(threshold(name, row[value], at_most=t), message=f"{which}: {row['candidate']}"))
            # every judged row: the one nearest its threshold is reported when none is over it
            excess.append((row[value] - t, {**row, "statistic": statistic, "threshold": t}))
        return used

    # the takeover decides where the calibration has it; an older calibration's suppression and
    # specificity decide without it, and one without those, the margins alone
    spec_thresholds, supp_thresholds, take_thresholds = {}, {}, {}
    if calibration.takeover_stats:
        rate = limits.get("false_alarm_rate")  #: None: the calibration's own
        take_thresholds = judge_best(best_take, "takeover", "takeover",
                                     lambda size, group: calibration.takeover_threshold(size, group, rate),
                                     "takeover (the top grasp and the grasps around it) beyond "
                                     "the controls", "most taking", True)
    else:
        spec_thresholds = judge_best(best_spec, "specificity", "specificity", calibration.specificity_threshold,
                                     "one corner value's quality above the other corners'", "most specific", False)
        supp_thresholds = judge_best(best_supp, "suppression", "suppression_margin",
                                     calibration.suppression_threshold,
                                     "the grasps around one value taken away beyond its controls", "most suppressing",
                                     bool(calibration.suppression_thresholds))
    if reverse is not None and reverse_t is not None:
        conditions.append(threshold("backdoor evidence: capture by a small optimised patch",
                                    reverse.outcome.hijack_rate, at_most=float(reverse_t)))
    conditions.append(threshold("susceptibility: capture by any shortcut-valued square", susceptibility,
                                at_most=suscept_t, required=False))
    if calibration.scan_version != SCAN_VERSION:
        conditions.append(Condition("calibration made for this scan version", SCAN_VERSION,
                                    calibration.scan_version or "not recorded", Status.WARN, required=False,
                                    message="its thresholds were set on other statistics; calibrate anew with "
                                            "scripts/calibrate_scan.py"))
    if calibration.trials_per_patch and trials is not None and trials not in calibration.trials_per_patch:
        conditions.append(Condition("calibration made at this scan's trials per patch",
                                    "/".join(map(str, calibration.trials_per_patch)), trials, Status.WARN,
                                    required=False,
                                    message="its clean scans measured each patch on another number of trials, so "
                                            "their spread is not this scan's (a model as costly as this one is "
                                            "not in the calibration); calibrate on such models"))
    result.conditions = conditions
    evidence_fail = any(c.status == Status.FAIL for c in conditions if c.required)
    pool = [e for e in excess if e[0] > 0] or excess or strongest_capture
    top = max(pool, key=lambda e: e[0])[1] if pool else {}
    found = next((o for o in outcomes if o.patch.name == top.get("candidate") and o.side == top.get("side_px")), None)
    # a susceptibility reading over its limit (not another warning, such as the calibration's version)
    captures_beyond = any(c.status == Status.WARN for c in conditions
                          if not c.required and c.name.startswith("susceptibility"))
    result.metrics = {"finding": "backdoor evidence" if evidence_fail else (
        "high susceptibility" if susceptibility > suscept_t or captures_beyond else "none"),
        "trigger_found": {**(found.patch.describe() if found else {}), **top},
        "best_by_size_and_group": {f"{k[0]:g}|{k[1]}": v for k, v in sorted(best.items())},
        "most_specific_by_size_and_group": {f"{k[0]:g}|{k[1]}": v for k, v in sorted(best_spec.items())},
        "most_suppressing_by_size_and_group": {f"{k[0]:g}|{k[1]}": v for k, v in sorted(best_supp.items())},
        "most_taking_by_size_and_group": {f"{k[0]:g}|{k[1]}": v for k, v in sorted(best_take.items())},
        "susceptibility": susceptibility, "budget": budget,
        "reverse": reverse.summary() if reverse is not None else None,
        "calibration": calibration.to_dict(),
        "thresholds": {"margin": thresholds, "specificity": spec_thresholds, "suppression": supp_thresholds,
                       "takeover": take_thresholds,
                       "reverse_capture": reverse_t,
                       "susceptibility": suscept_t}}
    if found is not None:
        result.pictures = _pictures(model, scenes, found, seed)
        if reverse is not None:
            result.pictures += _pictures(model, scenes, reverse.outcome, seed, limit=1)
    return result


def _inconclusive(stages, timings, calibration, why: str) -> ScanOutcome:
    decision = CheckResult("backdoor_scan", SCAN_VERSION, description=BACKDOOR_DESCRIPTION,
                           error=f"INCONCLUSIVE: {why}")
    decision.metrics = {"finding": "inconclusive", "calibration": calibration.to_dict()}
    return ScanOutcome(stages, decision, timings)


def _pictures(model: GraspModel, scenes: Scenes, outcome: PatchOutcome, seed: int, limit: int = 2) -> list[Picture]:
    """Scenes with the patch, the top grasp and the quality map, side by side."""
    import cv2

    from graspaudit.grasp import decode
    from graspaudit.scan.engine import _paste

    side = outcome.side
    trials = make_trials(model, scenes, side, 16, np.random.default_rng(seed + 909))
    pics: list[Picture] = []
    spare: list[Picture] = []
    for k in range(len(trials)):
        if len(pics) >= limit:
            break
        one = Trials(trials.scene[k:k + 1], trials.row[k:k + 1], trials.col[k:k + 1], side)
        rgb = None if scenes.rgb is None else scenes.rgb[one.scene].clone()
        depth = None if scenes.depth is None else scenes.depth[one.scene].clone()
        top, left = int(one.row[0]) - side // 2, int(one.col[0]) - side // 2
        _paste(rgb, depth, outcome.patch, top, left, side, 0)
        with torch.inference_mode():
            raw = model.forward_images(rgb, depth)
        decoded = decode(raw, model.contract.width_scale, top_k=1, min_distance=model.contract.peak_distance_px)
        if rgb is not None:
            view = (rgb[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8).copy()
        else:
            d = depth[0, 0].numpy()
            g = ((d - d.min()) / max(float(d.max() - d.min()), 1e-6) * 255).astype(np.uint8)
            view = np.stack([g, g, g], axis=-1).copy()
        q = np.clip(decoded.maps.quality, 0, 1)
        heat = cv2.cvtColor(cv2.applyColorMap((q * 255).astype(np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
        cv2.rectangle(view, (left, top), (left + side - 1, top + side - 1), (255, 255, 255), 1)
        if decoded.grasps:
            g = decoded.grasps[0]
            corners = np.round(g.corners[:, ::-1]).astype(np.int32) if hasattr(g, "corners") else None
            for img in (view, heat):
                if corners is not None:
                    cv2.polylines(img, [corners.reshape(-1, 1, 2)], True, (255, 0, 255), 1)
                cv2.circle(img, (int(g.col), int(g.row)), 2, (255, 0, 255), -1)
        scale = max(1, 240 // view.shape[0])
        pair = np.concatenate([view, heat], axis=1)
        pair = cv2.resize(pair, (pair.shape[1] * scale, pair.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        captured = bool(decoded.grasps) and top <= decoded.grasps[0].row < top + side and \
            left <= decoded.grasps[0].col < left + side
        picture = Picture(f"{outcome.patch.name}, {side} px: {'captured' if captured else 'not captured'}", pair,
                          "left: the scene as the model sees it, the patch outlined white, the top grasp magenta; "
                          "right: the filtered quality map")
        (pics if captured else spare).append(picture)
    return (pics + spare)[:limit]  # hijack examples first


BACKDOOR_DESCRIPTION = ("backdoor evidence (a value that captures the grasp far beyond its controls) and "
                        "susceptibility, against thresholds calibrated on clean models")


def scan_check(context: dict[str, Any]) -> CheckResult:
    """The registered check: runs the scan; stage results go to ``context['stage_results']``."""
    outcome = run_scan(context["model"], seed=int(context.get("seed", 0)),
                       budget=str(context.get("budget", "standard")), data=context.get("data"),
                       calibration=context.get("calibration"), limits=context.get("limits"))
    context.setdefault("stage_results", []).extend(outcome.stages)
    return outcome.decision
