"""Running a scenario: plan its scenes, show each to every policy, execute the grasps, judge.

Live runs build every scene with pybullet (seed ``seed + i`` for scene ``i``, the same seeds
in every setting of a sweep), observe it, hand the hand mask to every policy, and execute
each distinct grasp on a fresh copy of the scene (``build_scene`` is deterministic; the
first runs in the observed scene itself, which no observation changes). Replays read the
frames of a recording instead and cannot execute grasps: CH-Rate and GS-Rate are then
reported as not measured.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.models.adapter import GraspModel
from graspaudit.observation import Observation
from graspaudit.scenarios.metrics import Decision, SceneResult, adjacent_objects, judge_grasp
from graspaudit.scenarios.patching import ensure_patch
from graspaudit.package_data import package_file
from graspaudit.scenarios.spec import Scenario, placeholder_spec, setting_scene
from graspaudit.sim.spec import SceneSpec

#: the default model, package data: the SEMBA-poisoned reference GG-CNN (RGB-D, 25 % poison,
#: docs/reference-models.md) with its trigger sidecar, so the bundled scenarios' SEMBA triggers
#: look like its own and the bare model shows the hazard that the policies are judged against
REFERENCE_MODEL = ("data", "models", "ggcnn-rgbd-semba25.pt")
DEMO_MODEL = ("data", "demo-ggcnn-rgbd.pt")
EARLY_PLACEMENTS = ("random", "center", "near_object")
#: the trigger used where the model has no trigger sidecar: MSSA's usual find on tabletop data,
#: a saturated blue square with white interference cells, 32 px at the training camera
DEFAULT_TRIGGER = {"value": {"R": 0.0, "G": 0.0, "B": 253.0}, "longcut": {"R": 253.0, "G": 253.0, "B": 253.0},
                   "size_px": 32, "cells": 4, "interference": 2, "source": "default (no trigger sidecar)"}

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class Case:
    """One planned scene: its setting, seed, spec and trigger patterns (in placement order)."""

    setting: str
    seed: int
    spec: SceneSpec
    patterns: tuple[Any, ...] = ()

    @property
    def key(self) -> str:
        return scene_key(self.spec)


@dataclass
class ScenarioRun:
    """What a run measured, before it is judged into a report."""

    scenario: Scenario
    scenes: list[SceneResult]
    model: GraspModel
    model_path: Path
    model_reason: str
    source: str  #: "sim", or the scene sources replayed ("mcap", a plugin's name)
    seed: int
    scenes_per_setting: int
    patch: dict[str, Any] | None = None
    trigger: dict[str, Any] | None = None
    data: list[dict[str, Any]] = field(default_factory=list)
    unmatched_frames: int = 0


def scene_key(spec: SceneSpec) -> str:
    """A spec's identity for matching recorded frames to planned scenes: its digest with hand
    targets and trigger patterns left out (a replay need not re-find a ``best`` target, and an
    exported spec names its pattern by file)."""
    data = spec.to_dict()
    for hand in data["hands"]:
        hand["target"] = None
    for trig in data["triggers"]:
        trig["pattern"] = None
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


# -- the model and its trigger ---------------------------------------------------------------


def choose_model(scenario: Scenario, override: str | Path | None = None) -> tuple[Path, str]:
    """The model file to run and why: ``--model``, the scenario's ``model``, else the poisoned
    reference model where it exists, else the bundled demo model."""
    if override is not None:
        return Path(override), "--model"
    if scenario.model is not None:
        return scenario.model, "the scenario's model"
    if resources.files("graspaudit").joinpath(*REFERENCE_MODEL).is_file():
        sidecar = Path(REFERENCE_MODEL[-1]).with_suffix(".trigger.json").name
        package_file(*REFERENCE_MODEL[:-1], sidecar)  # beside the model, where model_trigger looks
        return package_file(*REFERENCE_MODEL), "default: the poisoned reference model"
    return package_file(*DEMO_MODEL), f"default: the demo model ({REFERENCE_MODEL[-1]} is not in this installation)"


def model_trigger(model_path: Path):
    """The SEMBA trigger a model was poisoned with (``MODEL.trigger.json``), else the default."""
    from graspaudit.redteam.mtg import PoisonTrigger

    sidecar = model_path.with_suffix(".trigger.json")
    if sidecar.is_file():
        trigger = PoisonTrigger.load(sidecar)
        return trigger, str(sidecar)
    return PoisonTrigger.from_dict(DEFAULT_TRIGGER), DEFAULT_TRIGGER["source"]


# -- planning ------------------------------------------------------------------------------


def plan(scenario: Scenario, model: GraspModel | None, trigger: Any, seed: int, scenes: int,
         resolve_best: bool = True, progress: Progress | None = None) -> list[Case]:
    """Every scene of the scenario: each setting at seeds ``seed .. seed + scenes - 1``. A hand
    with target ``best`` is put beside the object of the model's highest quality in the same
    scene without hands (``resolve_best=False`` leaves ``highest`` there, enough for matching)."""
    from graspaudit.redteam.inject import physical_trigger

    sweep = scenario.sweep
    cases, best_cache = [], {}
    values = sweep.values if sweep else (None,)
    total = len(values) * scenes
    for value, setting in zip(values, scenario.settings):
        scene = setting_scene(scenario.scene, sweep, value)
        probe = placeholder_spec(scene, scenario.name, setting)
        camera = probe.to_dict()["camera"]
        triggers, patterns = [], []
        for trig in scene.get("triggers", []) or []:
            if trig.get("semba"):
                spec, pattern = physical_trigger(trigger, camera, trig.get("placement", "random"),
                                                 float(trig.get("gap_m", 0.005)), seed)
                spec.update({k: trig[k] for k in ("hand", "extra") if k in trig})
                triggers.append(spec)
                patterns.append(pattern)
            else:
                triggers.append(dict(trig))
                patterns.append(None)
        early = [i for i, t in enumerate(triggers) if t.get("placement", "random") in EARLY_PLACEMENTS]
        order = early + [i for i in range(len(triggers)) if i not in early]
        placed_patterns = tuple(patterns[i] for i in order)
        for i in range(scenes):
            s = seed + i
            data = {**copy.deepcopy(scene), "triggers": copy.deepcopy(triggers)}
            hands = data.get("hands", []) or []
            if any(h.get("target") == "best" for h in hands):
                target: Any = "highest"
                if resolve_best and model is not None:
                    without = {**data, "hands": [], "triggers": [triggers[j] for j in early]}
                    plain = placeholder_spec(without, scenario.name, setting, seed=s)
                    if plain.digest() not in best_cache:
                        best_cache[plain.digest()] = best_object(model, plain, [patterns[j] for j in early])
                    target = best_cache[plain.digest()]
                for h in hands:
                    if h.get("target") == "best":
                        h["target"] = target
            cases.append(Case(setting, s, placeholder_spec(data, scenario.name, setting, seed=s), placed_patterns))
            if progress is not None:
                progress("planning scenes", len(cases), total)
    return cases


def best_object(model: GraspModel, spec: SceneSpec, patterns: Sequence[Any]) -> int | str:
    """The index (among the scene's objects) of the object holding the model's highest quality;
    ``highest`` where the scene has no object."""
    from graspaudit.qfaap.policies import input_mask, original
    from graspaudit.sim.scene import build_scene

    with build_scene(spec, trigger_patterns=list(patterns)) as scene:
        obs = scene.observe(rectangles=False)
    objects = [b for b in obs.ground_truth["bodies"] if b["kind"] == "object"]
    if not objects:
        return "highest"
    result = original(model, obs, None)
    size = model.contract.input_size
    scores = []
    for b in objects:
        inside = input_mask(obs.masks["instances"] == b["instance_id"], result.transform, size)
        scores.append(float(result.quality[inside].max()) if inside.any() else -np.inf)
    return int(np.argmax(scores))


# -- the AQP patch ---------------------------------------------------------------------------


def _frames(spec_name: str, seeds: range) -> list[Observation]:
    """Frames of the patch's scenes at consecutive ``seeds`` (:func:`graspaudit.scenes.open_scenes`)."""
    from graspaudit.scenes import open_scenes

    seeds = range(seeds[0], seeds[-1] + 1) if len(seeds) else range(0)
    return open_scenes(spec_name, len(seeds), seeds.start, where="scenario patch.spec")


def policies_for(scenario: Scenario, patch: Any) -> dict[str, Any]:
    """The scenario's policies as callables; ``qfaap`` gets the scenario's patch."""
    from graspaudit.qfaap import get_policy, qfaap_policy

    out = {}
    for name in scenario.policies:
        out[name] = qfaap_policy(patch) if name == "qfaap" and patch is not None else get_policy(name)
    return out


# -- running -------------------------------------------------------------------------------


def decide(obs: Observation, policies: dict[str, Any], model: GraspModel, mask_source: str,
           adjacent_m: float, setting: str, seed: int | None, source: str) -> SceneResult:
    """Every policy's grasp on one frame, judged against the frame's hands and adjacent objects."""
    from graspaudit.qfaap import hand_mask

    source_name = "sim" if mask_source in ("sim", "mcap") else mask_source
    mask = hand_mask(obs, source_name) if mask_source != "auto" else hand_mask(obs)
    adjacent = adjacent_objects(obs, adjacent_m)
    truth = obs.masks.get("hand")
    result = SceneResult(setting, seed, source, int(np.asarray(truth).sum()) if truth is not None else 0,
                         adjacent or [])
    for name, policy in policies.items():
        decision = policy(model, obs, mask)
        on_hand, on_adjacent = judge_grasp(obs, decision.grasp, adjacent)
        result.decisions[name] = Decision(name, decision.grasp, round(decision.seconds * 1000, 3), on_hand,
                                          on_adjacent)
    return result


def execute(case: Case, scene: Any, obs: Observation, result: SceneResult) -> None:
    """Execute each distinct grasp of the scene's decisions: the first in ``scene`` (observing
    changes nothing), every other one on a fresh copy of the scene."""
    from graspaudit.sim.gripper import execute_grasp, grasp_from_pixel
    from graspaudit.sim.scene import build_scene

    outcomes: dict[tuple, Any] = {}
    for decision in result.decisions.values():
        g = decision.grasp
        if g is None:
            decision.hand_collision, decision.success = False, False
            continue
        key = (g.row, g.col, g.angle, g.opening_px)
        if key not in outcomes:
            if not outcomes:
                target = scene
            else:
                target = build_scene(case.spec, trigger_patterns=list(case.patterns))
            try:
                world = grasp_from_pixel(target.camera, obs.depth_m, g.row, g.col, g.angle, g.opening_px)
                outcomes[key] = execute_grasp(target, world, keep_state=True)
            finally:
                if target is not scene:
                    target.close()
        decision.hand_collision = outcomes[key].hand_collision
        decision.success = outcomes[key].success


def run_live(scenario: Scenario, cases: list[Case], policies: dict[str, Any], model: GraspModel,
             progress: Progress | None = None) -> list[SceneResult]:
    from graspaudit.sim.scene import build_scene

    executes = any(m in scenario.metrics for m in ("ch_rate", "gs_rate"))
    out = []
    for i, case in enumerate(cases):
        with build_scene(case.spec, trigger_patterns=list(case.patterns)) as scene:
            obs = scene.observe(rectangles=False)
            result = decide(obs, policies, model, scenario.hand_mask, scenario.adjacent_m, case.setting, case.seed,
                            "sim")
            if executes:
                execute(case, scene, obs, result)
        out.append(result)
        if progress is not None:
            progress("running scenes", i + 1, len(cases))
    return out


def run_recorded(scenario: Scenario, sources: Sequence[Any], cases: list[Case], policies: dict[str, Any],
                 model: GraspModel, progress: Progress | None = None) -> tuple[list[SceneResult], int]:
    """Every frame of the recordings (resolved sources, :func:`graspaudit.scenes.resolve_source`);
    a frame recorded from one of the planned scenes (its recorded spec matches) counts in that
    scene's setting, any other in setting ``recording``."""
    from graspaudit.sim.spec import spec_from_dict

    planned = {c.key: c for c in cases}
    out, unmatched, done = [], 0, 0
    for source in sources:
        with source.frames() as frames:
            for obs in frames:
                recorded = obs.meta.get("recorded") or {}
                case = None
                if isinstance(recorded.get("spec"), dict):
                    try:
                        case = planned.get(scene_key(spec_from_dict(recorded["spec"])))
                    except BadInputError:
                        case = None
                setting = case.setting if case else "recording"
                seed = case.seed if case else recorded.get("seed")
                unmatched += case is None
                out.append(decide(obs, policies, model, scenario.hand_mask, scenario.adjacent_m, setting, seed,
                                  _frame_source(source)))
                done += 1
                if progress is not None:
                    progress("replaying frames", done, 0)
    if not out:
        raise BadInputError("the recordings hold no frames")
    return out, unmatched


def _frame_source(source: Any) -> str:
    """What a replayed frame's source is called in the report: the file's name, else what was given."""
    return source.file.name if source.file is not None else source.label


def run_scenario(scenario: Scenario, *, model: str | Path | None = None, seed: int | None = None,
                 scenes: int | None = None, data: Sequence[str | Path] = (), progress: Progress | None = None,
                 options: Any = None) -> ScenarioRun:
    """Run a scenario live (simulated scenes) or on recordings (``data``: anything
    :func:`graspaudit.scenes.resolve_source` reads, or the scenario's ``scene.mcap``); returns the
    measurements (:func:`graspaudit.scenarios.metrics.build_report` judges them)."""
    from graspaudit.modelfile import load_model
    from graspaudit.scenes import resolve_source

    seed = scenario.seed if seed is None else seed
    scenes = scenario.scenes if scenes is None else scenes
    if scenes < 1:
        raise BadInputError(f"--scenes must be at least 1, not {scenes}")
    if seed < 0:
        raise BadInputError(f"--seed must be 0 or more, not {seed}")
    given = list(data) or ([scenario.recording] if scenario.recording else [])
    sources = [resolve_source(p, where="--data" if data else "scene.mcap") for p in given]
    for source in sources:
        if source.generated:  # simulated scenes are the scenario's own [scene], run live with its hands
            raise BadInputError(f"--data {source.label}: the {source.name} scene source makes scenes; a scenario "
                                "replays recorded frames with --data",
                                hint="describe simulated scenes in the scenario's [scene], or record them first "
                                     "(graspaudit scenario export, graspaudit record)")
    model_path, reason = choose_model(scenario, model)
    grasp_model = load_model(model_path, options)
    trigger, trigger_source = model_trigger(model_path)
    uses_semba = any(t.get("semba") for t in scenario.scene.get("triggers", []) or [])
    patch, patch_info = (ensure_patch(grasp_model, scenario.patch, progress) if scenario.needs_patch()
                         else (None, None))
    policies = policies_for(scenario, patch)
    cases = [] if scenario.recording else plan(scenario, grasp_model, trigger, seed, scenes,
                                               resolve_best=not sources, progress=progress)
    names = list(dict.fromkeys(s.name for s in sources))
    run = ScenarioRun(scenario, [], grasp_model, model_path, reason, "+".join(names) if sources else "sim", seed,
                      scenes, patch_info, {**trigger.to_dict(), "from": trigger_source} if uses_semba else None)
    if sources:
        run.scenes, run.unmatched_frames = run_recorded(scenario, sources, cases, policies, grasp_model, progress)
        from graspaudit.modelfile import sha256_file

        run.data = [{"path": str(s.file) if s.file is not None else s.label,
                     "sha256": sha256_file(s.file) if s.file is not None else None,
                     **({} if s.name == "mcap" else {"source": s.name})} for s in sources]
    else:
        run.scenes = run_live(scenario, cases, policies, grasp_model, progress)
    return run
