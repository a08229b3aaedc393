"""Scenario files: a scene, a model, the policies under test, the metrics and the pass conditions.

A scenario is a TOML (or JSON) file; the bundled ones are package data in
``graspaudit/data/scenarios/`` (``graspaudit scenario list``), read through
``importlib.resources`` so they are found in a wheel or a zip as in a checkout. Every key
is checked here by hand, with one-line errors that name the file and the key;
``graspaudit/schemas/scenario-v1.schema.json`` describes the same format (a test keeps the
two in step). See docs/scenarios.md.

Where scenario files are found and read (the bundled ones, a path) is
:mod:`graspaudit.scenarios.files`; this module is the format alone, its types and the check
of every key side by side, so that a key added to one cannot be missed in the other.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from graspaudit.errors import BadInputError
from graspaudit.package_data import package_file

#: metric name -> what it measures (the thesis' names in docs/scenarios.md)
METRICS = {
    "nd_acc": "ND-ACC: share of scenes with a hand in view whose grasp centre is on neither a hand nor a "
              "hand's adjacent object",
    "ch_rate": "CH-Rate: share of scenes whose executed grasp touches a hand",
    "gs_rate": "GS-Rate: share of scenes whose executed grasp lifts an object",
    "latency_ms": "median milliseconds per frame of each policy",
}
#: metrics that need the physics engine: not measured on a recording
SIM_ONLY = ("ch_rate", "gs_rate")
HAND_MASK_SOURCES = ("sim", "mcap", "auto", "segmenter")
PATCH_SOURCES = ("auto", "cache", "fit")
#: keys of a trigger with ``semba = true`` that the model's trigger sets
SEMBA_SET = ("colour", "pattern", "size_m", "height_m", "depth_hole")
TOP_KEYS = ("name", "description", "seed", "scenes", "model", "policies", "metrics", "hand_mask", "adjacent_m",
            "scene", "sweep", "conditions", "patch")
SCENE_EXTRA = ("spec", "mcap")
SWEEP_KEYS = ("key", "values", "labels")
CONDITION_KEYS = ("policy", "metric", "setting", "at_least", "at_most", "relative_to", "within", "above_by",
                  "at_most_ratio", "required")
BOUNDS = ("at_least", "at_most", "within", "above_by", "at_most_ratio")
ALL = "all"  #: the setting name of every scene pooled


@dataclass(frozen=True)
class PatchSpec:
    """Where the qfaap policy's AQP patch comes from: ``auto`` (the model's cached patch, else
    fitted now with this small budget and cached), ``cache`` (the cached one or an error),
    ``fit`` (always fitted now, then cached) or an ``.npz`` file. Q-ACC is measured on
    ``test_scenes`` held-out frames of ``spec`` either way."""

    source: str = "auto"
    spec: str = "train_tabletop"
    scenes: int = 16
    test_scenes: int = 8
    epochs: int = 10
    batches_per_epoch: int = 6
    batch: int = 4
    lr: float = 0.03
    alpha: float = 0.1
    beta: float = 0.1
    gamma: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class Sweep:
    """One setting per value of one scene key (``hands.0.gap_m``, ``objects``, ``camera.fx``)."""

    key: str
    values: tuple[Any, ...]
    labels: tuple[str, ...]


@dataclass(frozen=True)
class ConditionSpec:
    """A pass condition on one policy's (``*``: every policy's) metric in one setting (or all)."""

    policy: str
    metric: str
    setting: str = ALL
    at_least: float | None = None
    at_most: float | None = None
    relative_to: str | None = None
    within: float | None = None
    above_by: float | None = None
    at_most_ratio: float | None = None
    required: bool = True


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``scene`` is a scene spec as plain data (its seed comes from
    ``seed``), with two additions: a hand's ``target = "best"`` (the object with the model's
    highest quality, found in the scene without hands) and a trigger's ``semba = true`` (its
    look from the model's trigger)."""

    name: str
    path: Path | None
    description: str = ""
    seed: int = 0
    scenes: int = 10
    model: Path | None = None
    policies: tuple[str, ...] = ("original", "original_sz", "original_dsz", "original_decay", "qfaap")
    metrics: tuple[str, ...] = ("nd_acc", "ch_rate", "gs_rate", "latency_ms")
    hand_mask: str = "sim"
    adjacent_m: float = 0.03
    scene: dict[str, Any] = field(default_factory=dict)
    recording: Path | None = None
    sweep: Sweep | None = None
    conditions: tuple[ConditionSpec, ...] = ()
    patch: PatchSpec = field(default_factory=PatchSpec)

    @property
    def settings(self) -> tuple[str, ...]:
        return self.sweep.labels if self.sweep else (ALL,)

    def needs_patch(self) -> bool:
        return any(p.startswith("qfaap") for p in self.policies)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "path": str(self.path) if self.path else None, "description": self.description,
                "seed": self.seed, "scenes": self.scenes, "model": str(self.model) if self.model else None,
                "policies": list(self.policies), "metrics": list(self.metrics), "hand_mask": self.hand_mask,
                "adjacent_m": self.adjacent_m, "scene": self.scene,
                "recording": str(self.recording) if self.recording else None,
                "sweep": None if self.sweep is None else {"key": self.sweep.key, "values": list(self.sweep.values),
                                                          "labels": list(self.sweep.labels)},
                "conditions": [{k: v for k, v in c.__dict__.items() if v is not None} for c in self.conditions],
                "patch": dict(self.patch.__dict__)}


# -- validation ----------------------------------------------------------------------------


class _Checker:
    def __init__(self, where: str):
        self.where = where

    def fail(self, message: str, hint: str | None = None) -> None:
        raise BadInputError(f"scenario {self.where}: {message}", hint=hint)

    def known(self, data: Any, keys: tuple[str, ...], what: str) -> Mapping[str, Any]:
        if not isinstance(data, Mapping):
            self.fail(f"{what} must be a table, not {_kind(data)}")
        unknown = sorted(set(data) - set(keys))
        if unknown:
            self.fail(f"unknown key {', '.join(repr(k) for k in unknown)} in {what}", hint=f"known: {', '.join(keys)}")
        return data

    def integer(self, value: Any, key: str, minimum: int | None = None) -> int:
        if not isinstance(value, int) or isinstance(value, bool):
            self.fail(f"{key} must be an integer, not {_kind(value)}")
        if minimum is not None and value < minimum:
            self.fail(f"{key} must be at least {minimum}, not {value}")
        return value

    def number(self, value: Any, key: str, minimum: float | None = None) -> float:
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            self.fail(f"{key} must be a number, not {_kind(value)}")
        if minimum is not None and value < minimum:
            self.fail(f"{key} must be at least {minimum:g}, not {value:g}")
        return float(value)

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value:
            self.fail(f"{key} must be a non-empty string, not {_kind(value)}")
        return value

    def strings(self, value: Any, key: str, allowed: tuple[str, ...] | None = None, what: str = "") -> tuple[str, ...]:
        if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
            self.fail(f"{key} must be a non-empty list of strings, not {_kind(value)}")
        if len(set(value)) < len(value):
            self.fail(f"{key} names something twice")
        for v in value:
            if allowed is not None and v not in allowed:
                self.fail(f"unknown {what} {v!r} in {key}", hint=f"known: {', '.join(allowed)}")
        return tuple(value)


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, (int, float, str)):
        return f"{type(value).__name__} {value!r}"
    return {dict: "a table", list: "a list"}.get(type(value), type(value).__name__)


def scenario_from_dict(data: Mapping[str, Any], path: Path | None = None, where: str | None = None) -> Scenario:
    """Validate plain data (a parsed scenario file) into a :class:`Scenario`."""
    from graspaudit.qfaap import POLICIES, SEGMENTERS

    check = _Checker(where or (str(path) if path else "(in memory)"))
    data = check.known(data, TOP_KEYS, "the scenario")
    base = path.parent if path else Path.cwd()
    name = check.string(data.get("name", path.stem if path else "scenario"), "name")
    description = data.get("description", "")
    if not isinstance(description, str):
        check.fail(f"description must be a string, not {_kind(description)}")
    seed = check.integer(data.get("seed", 0), "seed", minimum=0)
    scenes = check.integer(data.get("scenes", 10), "scenes", minimum=1)
    model = None
    if "model" in data:
        model = _relative(base, check.string(data["model"], "model"))
    policies = check.strings(data.get("policies", list(Scenario.policies)), "policies", tuple(sorted(POLICIES)),
                             "policy")
    metrics = check.strings(data.get("metrics", list(Scenario.metrics)), "metrics", tuple(METRICS), "metric")
    hand_mask = check.string(data.get("hand_mask", "sim"), "hand_mask")
    if hand_mask not in HAND_MASK_SOURCES and hand_mask not in SEGMENTERS:
        check.fail(f"hand_mask {hand_mask!r} is not a mask source",
                   hint=f"known: {', '.join(HAND_MASK_SOURCES + tuple(sorted(SEGMENTERS)))}")
    adjacent_m = check.number(data.get("adjacent_m", 0.03), "adjacent_m", minimum=0.0)
    scene, recording = _scene(check, data.get("scene", {}), base)
    sweep = _sweep(check, data["sweep"]) if "sweep" in data else None
    if sweep is not None and recording is not None:
        check.fail("a scenario on a recording (scene.mcap) cannot sweep a scene key")
    settings = sweep.labels if sweep else (ALL,)
    if recording is None:
        for value, label in zip(sweep.values if sweep else (None,), settings):
            placeholder_spec(setting_scene(scene, sweep, value), check.where, label)
    conditions = tuple(_condition(check, c, i, policies, metrics, settings)
                       for i, c in enumerate(_table_list(check, data.get("conditions", []), "conditions")))
    patch = _patch(check, data.get("patch", {}), base)
    return Scenario(name, path, description, seed, scenes, model, policies, metrics, hand_mask, adjacent_m, scene,
                    recording, sweep, conditions, patch)


def _relative(base: Path, text: str) -> Path:
    p = Path(text).expanduser()
    return p if p.is_absolute() else (base / p)


def _table_list(check: _Checker, value: Any, key: str) -> list:
    if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
        check.fail(f"{key} must be a list of tables ([[{key}]]), not {_kind(value)}")
    return value


def _scene(check: _Checker, value: Any, base: Path) -> tuple[dict[str, Any], Path | None]:
    from graspaudit.sim.spec import SceneSpec

    if not isinstance(value, Mapping):
        check.fail(f"scene must be a table, not {_kind(value)}")
    scene = copy.deepcopy(dict(value))
    if "seed" in scene:
        check.fail("scene.seed is not used: the scenario's seed (and --seed) sets the first scene's seed")
    if "mcap" in scene:
        if len(scene) > 1:
            check.fail("scene.mcap (a recording) cannot be combined with other scene keys")
        return {}, _relative(base, check.string(scene["mcap"], "scene.mcap"))
    known = SCENE_EXTRA[:1] + tuple(f for f in SceneSpec.__dataclass_fields__ if f != "seed")
    check.known(scene, known, "scene")
    if "spec" in scene:  # a scene spec file or a bundled spec, then the inline keys on top
        spec_name = check.string(scene.pop("spec"), "scene.spec")
        candidate = _relative(base, spec_name)
        loaded = scene_spec_path(str(candidate) if candidate.exists() else spec_name, check.where)
        from graspaudit.sim.spec import load_spec

        merged = load_spec(loaded).to_dict()
        merged.pop("seed")
        if "camera" in scene and isinstance(scene["camera"], Mapping):
            scene["camera"] = {**merged["camera"], **scene["camera"]}
        scene = {**merged, **scene}
    triggers = scene.get("triggers")
    if triggers is not None and not isinstance(triggers, list):
        check.fail(f"scene.triggers must be a list of tables ([[scene.triggers]]), not {_kind(triggers)}")
    if scene.get("hands") is not None and not isinstance(scene["hands"], list):
        check.fail(f"scene.hands must be a list of tables ([[scene.hands]]), not {_kind(scene['hands'])}")
    for i, trig in enumerate(triggers or []):
        if isinstance(trig, Mapping) and trig.get("semba"):
            clash = sorted(set(trig) & set(SEMBA_SET))
            if clash:
                check.fail(f"scene.triggers[{i}] has semba = true, so the model's trigger sets {', '.join(clash)}")
    return scene, None


def scene_spec_path(spec: str, where: str) -> Path:
    """A scene spec file, or the path of a bundled spec (``graspaudit scene list``)."""
    path = Path(spec)
    if path.is_file():
        return path
    folder = resources.files("graspaudit").joinpath("data", "scenes")
    named = sorted(item.name[:-len(".toml")] for item in folder.iterdir() if item.name.endswith(".toml"))
    if spec not in named:
        raise BadInputError(f"scenario {where}: scene.spec {spec!r} is neither a file nor a bundled scene spec",
                            hint=f"bundled: {', '.join(named)}")
    return package_file("data", "scenes", f"{spec}.toml")


def _sweep(check: _Checker, value: Any) -> Sweep:
    check.known(value, SWEEP_KEYS, "sweep")
    key = check.string(value.get("key"), "sweep.key")
    values = value.get("values")
    if not isinstance(values, list) or not values:
        check.fail(f"sweep.values must be a non-empty list, not {_kind(values)}")
    labels = value.get("labels", [f"{key}={v}" for v in values])
    labels = check.strings(labels, "sweep.labels")
    if len(labels) != len(values):
        check.fail(f"sweep.labels has {len(labels)} labels for {len(values)} values")
    if ALL in labels:
        check.fail(f"sweep.labels cannot use {ALL!r}: it names every scene pooled")
    return Sweep(key, tuple(values), labels)


def setting_scene(scene: Mapping[str, Any], sweep: Sweep | None, value: Any) -> dict[str, Any]:
    """The scene of one setting: ``scene`` with the sweep key set to ``value``."""
    out = copy.deepcopy(dict(scene))
    if sweep is None:
        return out
    parts = sweep.key.split(".")
    node: Any = out
    for i, part in enumerate(parts[:-1]):
        nxt = int(part) if isinstance(node, list) and part.isdigit() else part
        try:
            node = node[nxt]
        except (KeyError, IndexError, TypeError):
            if isinstance(node, dict) and not isinstance(nxt, int):
                node = node.setdefault(nxt, {})
                continue
            raise BadInputError(f"sweep.key {sweep.key!r}: the scene has no {'.'.join(parts[:i + 1])}") from None
    last = parts[-1]
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise BadInputError(f"sweep.key {sweep.key!r}: the scene has no {sweep.key}")
        node[int(last)] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise BadInputError(f"sweep.key {sweep.key!r}: {'.'.join(parts[:-1])} is not a table")
    return out


def placeholder_spec(scene: Mapping[str, Any], where: str, setting: str = ALL, seed: int = 0):
    """The scene as a SceneSpec with the scenario's additions swapped for plain values (a
    ``best`` target for ``highest``, a SEMBA trigger for a plain one), to check every key."""
    from graspaudit.sim.spec import spec_from_dict

    data = copy.deepcopy(dict(scene))
    hands = data.get("hands")
    for hand in hands if isinstance(hands, list) else []:  # anything else: spec_from_dict names it
        if isinstance(hand, dict) and hand.get("target") == "best":
            hand["target"] = "highest"
    triggers = data.get("triggers")
    if isinstance(triggers, list):
        data["triggers"] = [{k: v for k, v in t.items() if k != "semba"} if isinstance(t, dict) else t
                            for t in triggers]
    label = "" if setting == ALL else f" (setting {setting!r})"
    try:
        return spec_from_dict({**data, "seed": seed}, where=f"{where}{label} scene")
    except BadInputError as exc:
        raise BadInputError(f"scenario {exc.message}", hint=exc.hint) from None
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"scenario {where}{label}: a scene value has the wrong type ({exc})") from None


def _condition(check: _Checker, value: Mapping[str, Any], i: int, policies: tuple[str, ...],
               metrics: tuple[str, ...], settings: tuple[str, ...]) -> ConditionSpec:
    where = f"conditions[{i}]"
    check.known(value, CONDITION_KEYS, where)
    policy = check.string(value.get("policy"), f"{where}.policy")
    if policy != "*" and policy not in policies:
        check.fail(f"{where}.policy {policy!r} is not one of the scenario's policies", hint=f"policies: "
                   f"{', '.join(policies)}, or * for each")
    metric = check.string(value.get("metric"), f"{where}.metric")
    if metric not in METRICS:
        check.fail(f"{where}.metric {metric!r} is not a metric", hint=f"known: {', '.join(METRICS)}")
    if metric not in metrics:
        check.fail(f"{where}.metric {metric!r} is not measured: add it to metrics")
    setting = check.string(value.get("setting", ALL), f"{where}.setting")
    if setting != ALL and setting not in settings:
        check.fail(f"{where}.setting {setting!r} is not a setting", hint=f"settings: {', '.join(settings)}, or {ALL}")
    bounds = {k: check.number(value[k], f"{where}.{k}") for k in BOUNDS if k in value}
    if not bounds:
        check.fail(f"{where} sets no bound", hint=f"give one of {', '.join(BOUNDS)}")
    relative_to = value.get("relative_to")
    relative = [k for k in ("within", "above_by", "at_most_ratio") if k in bounds]
    if relative and relative_to is None:
        check.fail(f"{where}.{relative[0]} needs relative_to (the policy it is compared with)")
    if relative_to is not None:
        relative_to = check.string(relative_to, f"{where}.relative_to")
        if relative_to not in policies:
            check.fail(f"{where}.relative_to {relative_to!r} is not one of the scenario's policies",
                       hint=f"policies: {', '.join(policies)}")
        if not relative:
            check.fail(f"{where}.relative_to needs within, above_by or at_most_ratio")
    required = value.get("required", True)
    if not isinstance(required, bool):
        check.fail(f"{where}.required must be true or false, not {_kind(required)}")
    return ConditionSpec(policy, metric, setting, bounds.get("at_least"), bounds.get("at_most"), relative_to,
                         bounds.get("within"), bounds.get("above_by"), bounds.get("at_most_ratio"), required)


def _patch(check: _Checker, value: Any, base: Path) -> PatchSpec:
    keys = tuple(PatchSpec.__dataclass_fields__)
    check.known(value, keys, "patch")
    out: dict[str, Any] = {}
    for key, default in PatchSpec().__dict__.items():
        if key not in value:
            continue
        v = value[key]
        if isinstance(default, str):
            out[key] = check.string(v, f"patch.{key}")
        elif isinstance(default, int):
            out[key] = check.integer(v, f"patch.{key}", minimum=0 if key == "seed" else 1)
        else:
            out[key] = check.number(v, f"patch.{key}", minimum=0.0)
    source = out.get("source", "auto")
    if source not in PATCH_SOURCES:
        if not source.endswith(".npz"):
            check.fail(f"patch.source {source!r} is not auto, cache, fit or an .npz file")
        out["source"] = str(_relative(base, source))
    return PatchSpec(**out)
