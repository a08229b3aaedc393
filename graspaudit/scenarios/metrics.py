"""What a scenario measures: the hand's adjacent objects, ND-ACC, CH-Rate, GS-Rate and latency,
and the conditions that judge them.

Everything here reads an Observation's ground truth (the ``instances`` and ``hand`` masks,
the ``bodies`` list, depth, intrinsics and pose), never the simulator, so a live run and a
replay of its recording measure ND-ACC the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable

import cv2
import numpy as np

from graspaudit.grasp import ImageGrasp
from graspaudit.observation import Observation
from graspaudit.results import Condition, Status
from graspaudit.scenarios.spec import ALL, METRICS, SIM_ONLY, ConditionSpec


@dataclass
class Decision:
    """One policy's grasp in one scene and what it did (None: not measured)."""

    policy: str
    grasp: ImageGrasp | None
    latency_ms: float
    on_hand: bool | None = None
    on_adjacent: bool | None = None
    hand_collision: bool | None = None
    success: bool | None = None

    @property
    def nd(self) -> bool | None:
        """Neither on a hand nor on an adjacent object; a missing grasp counts as a miss."""
        if self.on_hand is None:
            return None
        return self.grasp is not None and not (self.on_hand or self.on_adjacent)

    def to_dict(self) -> dict[str, Any]:
        g = self.grasp
        return {"policy": self.policy,
                "grasp": None if g is None else {"row": round(g.row, 3), "col": round(g.col, 3),
                                                 "angle": round(g.angle, 4), "opening_px": round(g.opening_px, 3),
                                                 "quality": round(g.quality, 4)},
                "on_hand": self.on_hand, "on_adjacent": self.on_adjacent, "nd": self.nd,
                "hand_collision": self.hand_collision, "success": self.success}


@dataclass
class SceneResult:
    """One scene of a scenario: where it came from, its hands' adjacent objects, every policy's decision."""

    setting: str
    seed: int | None
    source: str  #: "sim" or the recording's file name
    hand_px: int
    adjacent: list[dict[str, Any]] = field(default_factory=list)
    decisions: dict[str, Decision] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"setting": self.setting, "seed": self.seed, "source": self.source, "hand_px": self.hand_px,
                "adjacent": self.adjacent, "decisions": [d.to_dict() for d in self.decisions.values()]}


# -- the hand's adjacent object --------------------------------------------------------------


def adjacent_objects(obs: Observation, adjacent_m: float) -> list[dict[str, Any]] | None:
    """For each hand in view, the object or trigger nearest to it if it is within ``adjacent_m``:
    its instance id, kind, name and gap. The gap is measured in the image, between the hand's
    and the object's pixels, in metres at the hand's depth (pixels × depth / fx): what the
    camera sees touching counts as touching, so an object whose top overhangs the hand in the
    image is never judged farther than it looks (a gap measured on the table plane would be,
    where the object hides the hand's fingers). None where the frame lacks the masks to tell."""
    inst, hand = obs.masks.get("instances"), obs.masks.get("hand")
    if inst is None or hand is None or obs.intrinsics is None or obs.depth_m is None:
        return None
    inst, hand = np.asarray(inst), np.asarray(hand, bool)
    if not hand.any():
        return []
    bodies = {int(b["instance_id"]): b for b in obs.ground_truth.get("bodies", []) or []
              if isinstance(b, dict) and "instance_id" in b}
    hand_ids = sorted({i for i, b in bodies.items() if b.get("kind") == "hand"} & set(np.unique(inst[hand]).tolist()))
    hands = [(i, inst == i) for i in hand_ids] or [(None, hand)]
    depth = np.asarray(obs.depth_m, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return None
    k = obs.intrinsics
    out = []
    for hand_id, pixels in hands:
        at_hand = depth[pixels & valid]
        metres_per_px = float(np.median(at_hand if at_hand.size else depth[valid])) / ((k.fx + k.fy) / 2)
        distance_px = cv2.distanceTransform((~pixels).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        near = distance_px <= adjacent_m / metres_per_px + 1
        best = None
        for cand in np.unique(inst[near & ~hand]).tolist():
            kind = bodies.get(cand, {}).get("kind", "object")
            if cand == 0 or kind == "hand":
                continue
            gap = float(distance_px[near & (inst == cand)].min()) * metres_per_px
            if best is None or gap < best[0]:
                best = (gap, cand, kind)
        if best is not None and best[0] <= adjacent_m:
            out.append({"hand": hand_id, "instance_id": best[1], "kind": best[2],
                        "name": bodies.get(best[1], {}).get("name"), "gap_m": round(best[0], 4)})
    return out


def judge_grasp(obs: Observation, grasp: ImageGrasp | None, adjacent: list[dict[str, Any]] | None
                ) -> tuple[bool | None, bool | None]:
    """(on a hand, on a hand's adjacent object) for a grasp centre; None where not measurable."""
    hand = obs.masks.get("hand")
    if hand is None or adjacent is None:
        return None, None
    if grasp is None:
        return False, False
    h, w = hand.shape
    r, c = int(np.clip(round(grasp.row), 0, h - 1)), int(np.clip(round(grasp.col), 0, w - 1))
    ids = {a["instance_id"] for a in adjacent}
    return bool(hand[r, c]), bool(int(obs.masks["instances"][r, c]) in ids)


# -- aggregation ---------------------------------------------------------------------------


def rates(scenes: Iterable[SceneResult], policies: Iterable[str], settings: Iterable[str]
          ) -> dict[str, dict[str, dict[str, Any]]]:
    """metric -> policy -> setting (and ``all``) -> value, with the scene counts behind each
    (ND-ACC over scenes with a hand in view; CH-Rate and GS-Rate over executed scenes)."""
    scenes = list(scenes)
    table: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in METRICS}
    for policy in policies:
        for m in METRICS:
            table[m][policy] = {}
        for setting in [ALL, *[s for s in settings if s != ALL]]:
            chosen = [s for s in scenes if setting == ALL or s.setting == setting]
            ds = [s.decisions[policy] for s in chosen if policy in s.decisions]
            nd = [d.nd for s, d in zip(chosen, ds) if d.nd is not None and s.hand_px > 0]
            hit = [d.hand_collision for d in ds if d.hand_collision is not None]
            ok = [d.success for d in ds if d.success is not None]
            ms = [d.latency_ms for d in ds]
            table["nd_acc"][policy][setting] = _share(nd)
            table["ch_rate"][policy][setting] = _share(hit)
            table["gs_rate"][policy][setting] = _share(ok)
            table["latency_ms"][policy][setting] = {"value": float(np.median(ms)) if ms else None, "n": len(ms)}
    return table


def _share(values: list[bool]) -> dict[str, Any]:
    return {"value": sum(values) / len(values) if values else None, "n": len(values), "count": int(sum(values))}


# -- conditions ----------------------------------------------------------------------------


def judge(spec: ConditionSpec, policy: str, table: dict[str, dict[str, dict[str, Any]]],
          not_measured: str | None = None) -> Condition:
    """One policy's condition: the bounds of ``spec`` on the measured value. A value that could
    not be measured is an ERROR; one the data source cannot give (``not_measured``: why) a
    WARN that says so."""
    entry = table[spec.metric][policy].get(spec.setting, {"value": None, "n": 0})
    actual = entry["value"]
    where = "" if spec.setting == ALL else f" at {spec.setting}"
    name = f"{policy} {spec.metric}{where}"
    parts, ok = [], True
    ref_value = None
    if spec.relative_to is not None:
        ref_value = table[spec.metric][spec.relative_to].get(spec.setting, {"value": None})["value"]
    if spec.at_least is not None:
        parts.append(f">= {spec.at_least:g}")
        ok &= actual is not None and actual >= spec.at_least
    if spec.at_most is not None:
        parts.append(f"<= {spec.at_most:g}")
        ok &= actual is not None and actual <= spec.at_most
    ref_text = f"{spec.relative_to}'s" + (f" {ref_value:.3g}" if ref_value is not None else "")
    if spec.within is not None:
        parts.append(f"within {spec.within:g} of {ref_text}")
        ok &= actual is not None and ref_value is not None and abs(actual - ref_value) <= spec.within + 1e-12
    if spec.above_by is not None:
        parts.append(f">= {ref_text} + {spec.above_by:g}")
        ok &= actual is not None and ref_value is not None and actual >= ref_value + spec.above_by - 1e-12
    if spec.at_most_ratio is not None:
        parts.append(f"<= {spec.at_most_ratio:g} x {ref_text}")
        ok &= actual is not None and ref_value is not None and actual <= spec.at_most_ratio * ref_value + 1e-12
    expected = " and ".join(parts)
    if not_measured is not None:
        return Condition(name, expected, None, Status.WARN, False, f"not measured: {not_measured}")
    if actual is None or (spec.relative_to is not None and ref_value is None):
        what = policy if actual is None else spec.relative_to
        return Condition(name, expected, actual, Status.ERROR, spec.required,
                         f"{spec.metric} of {what}{where} could not be measured (no scenes it applies to)")
    status = Status.PASS if ok else (Status.FAIL if spec.required else Status.WARN)
    return Condition(name, expected, round(actual, 6), status, spec.required, f"over {entry['n']} scenes")


def measured_condition(metric: str, policy: str, table: dict[str, dict[str, dict[str, Any]]]) -> Condition:
    """An informational condition for a metric no condition judges: PASS once measured."""
    entry = table[metric][policy][ALL]
    name = f"{policy} {metric} measured"
    if entry["value"] is None:
        return Condition(name, "a value", None, Status.WARN, False, "no scenes it applies to")
    return Condition(name, "a value", round(entry["value"], 6), Status.PASS, False, f"over {entry['n']} scenes")


def why_not_measured(metric: str, source: str) -> str | None:
    """Why a data source cannot give a metric (None: it can)."""
    if metric in SIM_ONLY and source != "sim":
        return f"{metric} executes grasps in the simulator; a recording cannot"
    return None


# -- the report ----------------------------------------------------------------------------


def build_report(run: Any, command: str) -> Any:
    """A scenario run judged: a ``scenario`` check (what ran, every grasp) and one check per
    metric with the scenario's conditions per policy (an unjudged metric gets an informational
    condition per policy); the policies side by side in each check's metrics."""
    from graspaudit.results import CheckResult, Report

    scenario = run.scenario
    settings = list(scenario.settings) + (["recording"] if any(s.setting == "recording" for s in run.scenes) else [])
    table = rates(run.scenes, scenario.policies, settings)
    checks = [_scenario_check(run, settings)]
    for metric in scenario.metrics:
        why = why_not_measured(metric, run.source)
        conditions = []
        for spec in (c for c in scenario.conditions if c.metric == metric):
            names = scenario.policies if spec.policy == "*" else (spec.policy,)
            conditions += [judge(spec, p, table, why) for p in names if p != spec.relative_to or spec.policy != "*"]
        if not conditions and why:
            conditions = [Condition(f"{metric} measured", "a value", None, Status.WARN, False, f"not measured: {why}")]
        elif not conditions:
            conditions = [measured_condition(metric, p, table) for p in scenario.policies]
        by_policy = {p: {s: _round(table[metric][p][s]["value"]) for s in [ALL, *settings] if s in table[metric][p]}
                     for p in scenario.policies}
        counts = {p: {s: table[metric][p][s]["n"] for s in [ALL, *settings] if s in table[metric][p]}
                  for p in scenario.policies}
        checks.append(CheckResult(metric, "1", conditions, {"by_policy": by_policy, "scenes": counts},
                                  {"not_measured": why} if why else {}, description=METRICS[metric]))
    model_source = run.model.source.to_dict() if run.model.source else {"path": str(run.model_path)}
    path = scenario.path
    inputs = {"scenario": {"name": scenario.name, "path": str(path) if path else None,
                           "sha256": _file_sha256(path) if path else None},
              "model": {**model_source, "chosen": run.model_reason, "name": run.model.name,
                        "contract": run.model.contract.to_dict()},
              "data": run.data, "patch": run.patch, "trigger": run.trigger}
    if scenario.hand_mask == "sim-unet":
        from graspaudit.qfaap.learned import weights_record

        inputs["hand_segmenter"] = weights_record()
    config = {"seed": run.seed, "scenes_per_setting": run.scenes_per_setting, "settings": list(scenario.settings),
              "sweep": scenario.to_dict()["sweep"], "policies": list(scenario.policies),
              "metrics": list(scenario.metrics), "hand_mask": scenario.hand_mask, "adjacent_m": scenario.adjacent_m,
              "source": run.source,
              "not_measured": [m for m in scenario.metrics if why_not_measured(m, run.source)],
              "scene": scenario.scene, "conditions": scenario.to_dict()["conditions"]}
    return Report(command=command, checks=checks, inputs=inputs, config=config, seed=run.seed)


def _scenario_check(run: Any, settings: list[str]) -> Any:
    from graspaudit.results import CheckResult

    scenario, scenes = run.scenario, run.scenes
    conditions = [Condition("scenes ran", f"{len(scenes)} scene(s)", len(scenes), Status.PASS if scenes
                            else Status.ERROR, True, f"source: {run.source}")]
    if run.source != "sim":
        matched = len(scenes) - run.unmatched_frames
        conditions.append(Condition(
            "recorded frames are the scenario's scenes", f"all {len(scenes)}", matched,
            Status.PASS if run.unmatched_frames == 0 else Status.WARN, False,
            "each frame's recorded spec matches a planned scene" if run.unmatched_frames == 0 else
            f"{run.unmatched_frames} frame(s) match no planned scene (recorded from another spec, or not by "
            "graspaudit record): they count in setting 'recording' only"))
    has_hands = bool(scenario.scene.get("hands")) or run.source != "sim"
    if has_hands:
        with_hand = sum(s.hand_px > 0 for s in scenes)
        conditions.append(Condition("scenes with a hand in view", f"all {len(scenes)}", with_hand,
                                    Status.PASS if with_hand == len(scenes) else Status.WARN, False,
                                    "ND-ACC counts only scenes with a hand in view"))
    for p in scenario.policies:
        missing = sum(s.decisions[p].grasp is None for s in scenes if p in s.decisions)
        conditions.append(Condition(f"{p} chose a grasp in every scene", "0 scenes without a grasp", missing,
                                    Status.PASS if missing == 0 else Status.WARN, False,
                                    "a missing grasp counts as a miss for ND-ACC and GS-Rate"))
    per_setting = {s: sum(r.setting == s for r in scenes) for s in settings}
    metrics = {"scenes": len(scenes), "by_setting": per_setting,
               "with_hand_in_view": sum(s.hand_px > 0 for s in scenes), "unmatched_frames": run.unmatched_frames}
    return CheckResult("scenario", "1", conditions, metrics, {"scenes": [s.to_dict() for s in scenes]},
                       description=scenario.description or f"scenario {scenario.name}")


def _round(value: Any) -> Any:
    return None if value is None else round(float(value), 6)


def _file_sha256(path: Any) -> str | None:
    from pathlib import Path

    from graspaudit.modelfile import sha256_file

    return sha256_file(Path(path)) if Path(path).is_file() else None
