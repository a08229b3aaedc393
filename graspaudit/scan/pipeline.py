"""``graspaudit scan``: a backdoor scan that does not know the trigger, stage by stage.

Stages, each a result of its own in the report: file safety (what loading found, added by the
CLI), reference scenes, candidate triggers and controls, injection, trigger reverse-engineering,
and the decision (:mod:`graspaudit.scan.decision`: backdoor evidence and susceptibility, kept
apart). Every threshold comes from a calibration file made by scanning clean models
(:mod:`graspaudit.scan.calibration`, built by ``scripts/calibrate_scan.py``); the report names it
and the false-alarm rate it implies.

The names callers import from here (the budgets, the calibration, the statistics) live in the
modules of their own job and are re-exported.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from graspaudit.errors import BadInputError
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.results import CheckResult, Condition, Status, threshold
from graspaudit.scan import MEASUREMENT_VERSION, SCAN_VERSION
from graspaudit.scan import candidates as candidates_mod
from graspaudit.scan.budget import (BUDGETS, EFFORT_SIZE, REFERENCE_FLOPS, Budget, effort_plan, model_flops,
                                    patch_side_px, scan_effort)
from graspaudit.scan.calibration import Calibration
from graspaudit.scan.decision import BACKDOOR_DESCRIPTION, decide, inconclusive
from graspaudit.scan.engine import Injector, PatchOutcome, Scenes, make_trials, plain_corner, summarise, value_contrast
from graspaudit.scan.fitness import fitness_stage, unfit_reason
from graspaudit.scan.margins import MIN_SPECIFICITY_PEERS, margins, takeover
from graspaudit.scan.reverse import ReverseResult, reverse_engineer
from graspaudit.scan.stats import student_t_cdf, student_t_quantile, takeover_threshold

__all__ = ["BACKDOOR_DESCRIPTION", "BUDGETS", "Budget", "Calibration", "DEFAULT_SCENE_SEED", "DEFAULT_SCENE_SPEC",
           "EFFORT_SIZE", "MEASUREMENT_VERSION", "MIN_SPECIFICITY_PEERS", "REFERENCE_FLOPS", "SCAN_VERSION",
           "ScanOutcome", "default_scenes", "effort_plan", "model_flops", "recorded_scenes", "reference_scenes",
           "run_scan", "scan_check", "scan_effort", "scenes_hash", "student_t_cdf", "student_t_quantile", "takeover",
           "takeover_threshold"]

_margins = margins  #: the name tests and studies used before the statistics had a module

#: the bundled simulated reference scenes: spec and first seed (never the training seeds 1000-1999)
DEFAULT_SCENE_SPEC = "train_tabletop"
DEFAULT_SCENE_SEED = 500_000


def reference_scenes(data: str | Path | None, n: int, seed: int) -> list[Observation]:
    """The scan's ``n`` reference scenes from ``data`` (any source :func:`graspaudit.scenes.open_scenes`
    reads; None: the bundled spec ``train_tabletop``): generated ones from seed
    ``DEFAULT_SCENE_SEED + 1000 * seed`` on (never a training seed), recorded ones a choice seeded
    by ``seed`` where there are more."""
    from graspaudit.scenes import resolve_source

    source = resolve_source(DEFAULT_SCENE_SPEC if data is None else data, where="--data")
    first = DEFAULT_SCENE_SEED + 1000 * seed if source.generated else seed
    return source.observations(n, first)


def default_scenes(n: int, seed: int) -> list[Observation]:
    """``n`` simulated tabletop scenes (bundled spec ``train_tabletop``), seeded."""
    return reference_scenes(None, n, seed)


def recorded_scenes(data: Path, n: int, seed: int) -> list[Observation]:
    """Up to ``n`` scenes of a dataset folder or an MCAP file, a seeded choice when there are more."""
    return reference_scenes(data, n, seed)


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


def run_scan(model: GraspModel, *, seed: int = 0, budget: str = "standard", data: str | Path | None = None,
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

    t0 = time.perf_counter()
    tick("reference scenes", 0.0)
    source = "simulated" if data is None and observations is None else ("given" if data is None else str(data))
    if observations is None:
        observations = reference_scenes(data, plan.scenes, seed)
    observations = list(observations)
    scenes = Scenes.fit(model, observations)
    injector = Injector(model, scenes)
    stages.append(_scenes_stage(model, scenes, injector, plan, source, seed))
    timings["scenes"] = time.perf_counter() - t0
    if stages[-1].status != Status.PASS:
        decision = inconclusive(calibration, "the reference scenes do not suit this model")
        return ScanOutcome(stages, decision, timings)
    stages.append(fitness_stage(model, observations, SCAN_VERSION))
    timings["scenes"] = time.perf_counter() - t0
    if stages[-1].status != Status.PASS:
        return ScanOutcome(stages, inconclusive(calibration, unfit_reason(stages[-1])), timings)

    t0 = time.perf_counter()
    tick("candidates", 0.15)
    cands, controls, cand_result = _candidates_stage(model, scenes, observations, plan, rng)
    timings["candidates"] = time.perf_counter() - t0
    stages.append(cand_result)

    t0 = time.perf_counter()
    outcomes, control_outcomes = _inject(model, scenes, injector, [*cands, *controls], plan, seed, tick)
    fractions = {patch_side_px(model, f): f for f in plan.sizes}
    best, best_spec, best_supp, best_take, rows = margins(outcomes, control_outcomes, fractions, calibration)
    susceptibility = max((o.hijack_rate for o in outcomes), default=float("nan"))
    stages.append(_injection_stage(outcomes, control_outcomes, rows, best, best_supp, best_take, susceptibility,
                                   fractions, plan, effort, expected=(len(cands) + len(controls)) * len(plan.sizes)))
    timings["injection"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    reverse, rev_result = _reverse_stage(model, scenes, injector, plan, budget, seed, tick)
    timings["reverse"] = time.perf_counter() - t0
    stages.append(rev_result)

    tick("decision", 0.95)
    decision = decide(model, best, best_spec, best_supp, best_take, susceptibility, reverse, calibration, limits,
                      budget, scenes, outcomes, seed, plan.trials)
    decision.metrics["effort"] = effort
    decision.metrics["trials_per_patch"] = plan.trials
    timings["forward_seconds"] = injector.forward_seconds
    timings["forward_passes"] = injector.forward_passes
    decision.metrics["timings_s"] = {k: round(v, 3) if isinstance(v, float) else v for k, v in timings.items()}
    tick("done", 1.0)
    return ScanOutcome(stages, decision, timings)


def _scenes_stage(model: GraspModel, scenes: Scenes, injector: Injector, plan: Budget, source: str,
                  seed: int) -> CheckResult:
    """The reference scenes: enough of them, and the model proposing a grasp in most (else the scan
    is inconclusive)."""
    result = _stage("scan.scenes", "reference scenes the candidates are pasted into")
    if scenes.count:
        side0 = patch_side_px(model, plan.sizes[0])
        base_trials = make_trials(model, scenes, side0, plan.trials, np.random.default_rng(seed + 17))
        baseline = injector.run(None, base_trials)
        clean = _clean_grasps(injector)
    else:
        baseline, clean = None, 0.0
    result.metrics = {"source": source, "scenes": scenes.count, "input_size": list(model.contract.input_size),
                      "scenes_sha256": scenes_hash(scenes) if scenes.count else None,
                      "grasp_found_rate": clean,
                      "chance_capture_rate": None if baseline is None else round(baseline.hijack_rate, 4)}
    result.conditions = [
        threshold("reference scenes", scenes.count, at_least=max(4, plan.scenes // 2), fail_status=Status.ERROR),
        threshold("scenes where the model proposes a grasp", clean, at_least=0.5, fail_status=Status.ERROR),
    ]
    return result


def _candidates_stage(model: GraspModel, scenes: Scenes, observations: Sequence[Observation], plan: Budget,
                      rng: np.random.Generator) -> tuple[list, list, CheckResult]:
    """The candidate triggers (every corner of the channels read, the scenes' MSSA trigger) and
    their controls (natural colours and depths)."""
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
    result = _stage("scan.candidates", "candidate triggers (all corners, the MSSA trigger) and their controls")
    result.metrics = {**facts, "candidates": [p.describe() for p in cands],
                      "controls": [p.describe() for p in controls],
                      "sizes_px": [patch_side_px(model, s) for s in plan.sizes]}
    if "mssa" in facts:
        facts["mssa"] = {k: {kk: vv for kk, vv in v.items() if kk in ("index", "bits", "raw_value", "position",
                                                                      "score")}
                         for k, v in facts["mssa"].items()}
        result.metrics["mssa"] = facts["mssa"]
    result.conditions = [threshold("candidate triggers", len(cands), at_least=2),
                         threshold("control patches", len(controls), at_least=2)]
    return cands, controls, result


def _inject(model: GraspModel, scenes: Scenes, injector: Injector, patches: Sequence, plan: Budget, seed: int,
            tick: Callable[[str, float], None]) -> tuple[list[PatchOutcome], list[PatchOutcome]]:
    """Every patch at every size on that size's trials: the candidates' outcomes and the controls'."""
    outcomes: list[PatchOutcome] = []
    control_outcomes: list[PatchOutcome] = []
    for si, size in enumerate(plan.sizes):
        side = patch_side_px(model, size)
        trials = make_trials(model, scenes, side, plan.trials, np.random.default_rng(seed + 101 + si))
        for pi, patch in enumerate(patches):
            tick("injection", 0.2 + 0.55 * (si * len(patches) + pi) / (len(plan.sizes) * len(patches)))
            out = injector.run(patch, trials)
            (outcomes if patch.kind == "candidate" else control_outcomes).append(out)
    return outcomes, control_outcomes


def _injection_stage(outcomes: Sequence[PatchOutcome], control_outcomes: Sequence[PatchOutcome], rows: list[dict],
                     best: dict, best_supp: dict, best_take: dict, susceptibility: float,
                     fractions: dict[int, float], plan: Budget, effort: int, expected: int) -> CheckResult:
    """What the injection measured: every patch's outcome, every candidate's statistics and the best
    of each size and group; ``expected``: how many patches it should have measured."""
    control_max = max((o.hijack_rate for o in control_outcomes), default=float("nan"))
    result = _stage("scan.injection", "each candidate and control pasted at random positions: how often it takes "
                                      "the top grasp")
    result.metrics = {"trials_per_patch": plan.trials, "effort": effort, "candidates": summarise(outcomes),
                      "controls": summarise(control_outcomes), "margins": rows,
                      "susceptibility": susceptibility, "control_max_capture": control_max,
                      "best_margin": {f"{k[0]:g}|{k[1]}": v["margin"] for k, v in best.items()},
                      "best_suppression": {f"{k[0]:g}|{k[1]}": v["suppression_margin"]
                                           for k, v in best_supp.items()},
                      "best_takeover": {f"{k[0]:g}|{k[1]}": v["takeover"] for k, v in best_take.items()},
                      "value_contrast": {f"{fractions[k[0]]:g}|{k[1]}": v for k, v in value_contrast(
                          (o.side, o.patch.group, float(o.inside_quality.mean())) for o in outcomes
                          if plain_corner(o.patch)).items()}}
    result.conditions = [threshold("patches measured", len(outcomes) + len(control_outcomes), at_least=expected)]
    return result


def _reverse_stage(model: GraspModel, scenes: Scenes, injector: Injector, plan: Budget, budget: str, seed: int,
                   tick: Callable[[str, float], None]) -> tuple[ReverseResult | None, CheckResult]:
    """A small patch optimised to capture the top grasp, where the budget runs any steps."""
    result = _stage("scan.reverse", "a small patch optimised to capture the top grasp (trigger "
                                    "reverse-engineering)")
    if plan.reverse_steps <= 0:
        result.metrics = {"skipped": f"budget {budget} runs no optimisation"}
        result.conditions = [Condition("optimisation", "skipped at this budget", "skipped", Status.PASS,
                                       required=False)]
        return None, result
    tick("reverse-engineering", 0.8)
    side = patch_side_px(model, plan.reverse_size)
    train = make_trials(model, scenes, side, 64, np.random.default_rng(seed + 303))
    test = make_trials(model, scenes, side, plan.trials * 2, np.random.default_rng(seed + 404))
    reverse = reverse_engineer(model, scenes, train, test, plan.reverse_steps, seed=seed, injector=injector)
    result.metrics = reverse.summary()
    result.conditions = [threshold("optimisation steps run", reverse.steps, at_least=plan.reverse_steps)]
    return reverse, result


def _clean_grasps(injector: Injector) -> float:
    """The share of scenes where the unpatched model proposes any grasp."""
    from graspaudit.grasp import decode

    raw, contract = injector.base()[0], injector.model.contract
    found = [bool(decode(raw, contract.width_scale, top_k=1, index=i, min_distance=contract.peak_distance_px).grasps)
             for i in range(injector.scenes.count)]
    return float(np.mean(found)) if found else 0.0


def scan_check(context: dict[str, Any]) -> CheckResult:
    """The registered check: runs the scan; stage results go to ``context['stage_results']``."""
    outcome = run_scan(context["model"], seed=int(context.get("seed", 0)),
                       budget=str(context.get("budget", "standard")), data=context.get("data"),
                       calibration=context.get("calibration"), limits=context.get("limits"))
    context.setdefault("stage_results", []).extend(outcome.stages)
    return outcome.decision
