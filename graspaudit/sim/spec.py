"""Scene specs: what a simulated scene holds, as a file (TOML or JSON) or in code.

    seed = 3
    layout = "pile"            # single | scattered | pile | packed
    objects = 20
    object_set = "mixed"       # random_urdfs | primitives | household | mixed

    [camera]
    width = 640
    height = 480
    depth_noise_m = 0.001

    [[hands]]
    pose = "flat"              # flat | cupped | pointing | pinching
    gap_m = 0.005
    target = "highest"

    [[triggers]]
    colour = [0, 0, 0]
    size_m = 0.04
    height_m = 0.03
    placement = "near_hand"    # random | center | near_hand | on_hand | near_object

Unknown keys and bad values are errors that name the key.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from graspaudit.errors import BadInputError
from graspaudit.limits import check_limit
from graspaudit.sim.camera import CameraSpec
from graspaudit.sim.hand import HAND_POSES, HandSpec
from graspaudit.sim.objects import OBJECT_SETS
from graspaudit.sim.trigger import TRIGGER_PLACEMENTS, TriggerSpec

LAYOUTS = ("single", "scattered", "pile", "packed")
MAX_OBJECTS = 80
#: a focal length per pixel of the image's side: 0.05 to 50 is a field of view of about 170 to 1
#: degrees (a degenerate projection, e.g. fy = 2^63, keeps pybullet's CPU renderer busy for ever)
MIN_FOCAL_PER_SIDE, MAX_FOCAL_PER_SIDE = 0.05, 50.0
MIN_NEAR_M, MAX_FAR_M = 0.001, 100.0  #: the camera's clipping planes
MAX_CAMERA_SIDE_PX = 4096  #: the simulated camera renders on the CPU: larger frames take minutes
MAX_SETTLE_S = 60.0
MAX_SOLVER_ITERATIONS = 1000
MAX_REGION_M = 1.0  #: the side of the simulated table (sim/scene.py TABLE_HALF_M)


@dataclass(frozen=True)
class SceneSpec:
    """Everything that determines a simulated scene; the same spec gives the same scene."""

    seed: int = 0
    layout: str = "scattered"
    objects: int = 5
    object_set: str = "mixed"
    region_m: float = 0.30  #: side of the square (on the table, centred under the camera) objects land in
    camera: CameraSpec = field(default_factory=CameraSpec)
    hands: tuple[HandSpec, ...] = ()
    triggers: tuple[TriggerSpec, ...] = ()
    solver_iterations: int = 50
    settle_max_s: float = 4.0

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["hands"] = [asdict(h) for h in self.hands]
        data["triggers"] = [asdict(t) for t in self.triggers]
        return data

    def digest(self) -> str:
        """A hash of the spec, recorded in reports and recordings."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def load_spec(path: str | Path) -> SceneSpec:
    """Read a spec file (``.toml`` or ``.json``)."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(f"scene spec {path} does not exist", hint="give a .toml or .json scene spec")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadInputError(f"scene spec {path} is not UTF-8 text (byte {exc.start})") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise BadInputError(f"scene spec {path} does not parse ({exc})") from None
    return spec_from_dict(data, where=str(path))


def spec_from_dict(data: Mapping[str, Any], where: str = "scene spec", **overrides: Any) -> SceneSpec:
    """Validate plain data into a :class:`SceneSpec`; unknown keys and bad values are errors."""
    _known(data, SceneSpec, where)
    data = {**dict(data), **{k: v for k, v in overrides.items() if v is not None}}
    values: dict[str, Any] = {k: v for k, v in data.items() if k not in ("camera", "hands", "triggers")}
    if "camera" in data:
        _known(data["camera"], CameraSpec, f"{where} [camera]")
        cam = dict(data["camera"])
        if "offset_xy_m" in cam:
            cam["offset_xy_m"] = _numbers(cam["offset_xy_m"], float, 2, f"{where} camera.offset_xy_m")
        _typed(cam, CameraSpec, f"{where} camera")
        values["camera"] = CameraSpec(**cam)
    for key in ("hands", "triggers"):
        if not isinstance(data.get(key, []), list):
            raise BadInputError(f"{where}: {key} must be a list of tables ([[{key}]]), not {data[key]!r:.40}")
    hands = []
    for i, hand in enumerate(data.get("hands", []) or []):
        _known(hand, HandSpec, f"{where} hands[{i}]")
        _typed(hand, HandSpec, f"{where} hands[{i}]")
        hands.append(HandSpec(**hand))
    triggers = []
    for i, trig in enumerate(data.get("triggers", []) or []):
        _known(trig, TriggerSpec, f"{where} triggers[{i}]")
        trig = dict(trig)
        if "colour" in trig:
            trig["colour"] = _numbers(trig["colour"], int, 3, f"{where} triggers[{i}].colour")
        _typed(trig, TriggerSpec, f"{where} triggers[{i}]")
        triggers.append(TriggerSpec(**trig))
    values["hands"], values["triggers"] = tuple(hands), tuple(triggers)
    _typed(values, SceneSpec, where)
    try:
        spec = SceneSpec(**values)
    except TypeError as exc:
        raise BadInputError(f"{where}: {exc}") from None
    validate(spec, where)
    return spec


def validate(spec: SceneSpec, where: str = "scene spec") -> None:
    def fail(message: str) -> None:
        raise BadInputError(f"{where}: {message}")

    if not isinstance(spec.seed, int) or not 0 <= spec.seed < 2**63:
        fail(f"seed must be an integer from 0 to 2^63-1, not {spec.seed!r}")
    if spec.layout not in LAYOUTS:
        fail(f"layout {spec.layout!r} is not one of {', '.join(LAYOUTS)}")
    if spec.object_set not in OBJECT_SETS:
        fail(f"object_set {spec.object_set!r} is not one of {', '.join(OBJECT_SETS)}")
    if not 0 <= spec.objects <= MAX_OBJECTS:
        fail(f"objects must be between 0 and {MAX_OBJECTS}, not {spec.objects}")
    if spec.layout == "single" and spec.objects > 1:
        fail("layout 'single' holds one object; use 'scattered', 'pile' or 'packed' for more")
    cam = spec.camera
    if cam.width < 16 or cam.height < 16 or cam.fx <= 0 or cam.fy <= 0:
        fail("camera width/height must be at least 16 px and fx/fy positive")
    if not 0 < spec.region_m <= MAX_REGION_M:
        fail(f"region_m must be in (0, {MAX_REGION_M:g}] m (the table), not {spec.region_m}")
    if max(cam.width, cam.height) > MAX_CAMERA_SIDE_PX:
        fail(f"camera width/height must be at most {MAX_CAMERA_SIDE_PX} px, not {cam.width}x{cam.height}")
    for name, focal, side, what in (("fx", cam.fx, cam.width, "width"), ("fy", cam.fy, cam.height, "height")):
        if not MIN_FOCAL_PER_SIDE * side <= focal <= MAX_FOCAL_PER_SIDE * side:
            fail(f"camera {name} must be {MIN_FOCAL_PER_SIDE:g} to {MAX_FOCAL_PER_SIDE:g} times its {what} "
                 f"({MIN_FOCAL_PER_SIDE * side:g} to {MAX_FOCAL_PER_SIDE * side:g} px: a field of view of about "
                 f"1 to 170 degrees), not {focal:g}")
    for name, centre, side in (("cx", cam.cx, cam.width), ("cy", cam.cy, cam.height)):
        if centre is not None and not 0 <= centre <= side:
            fail(f"camera {name} must lie inside the image (0 to {side} px), not {centre:g}")
    if not MIN_NEAR_M <= cam.near_m < cam.far_m <= MAX_FAR_M:
        fail(f"camera near_m and far_m must satisfy {MIN_NEAR_M:g} <= near_m < far_m <= {MAX_FAR_M:g} m, "
             f"not {cam.near_m:g} and {cam.far_m:g}")
    check_limit(cam.width * cam.height, "render_pixels", f"{where}'s {cam.width}x{cam.height} simulated camera")
    if not 0 < spec.settle_max_s <= MAX_SETTLE_S or not 1 <= spec.solver_iterations <= MAX_SOLVER_ITERATIONS:
        fail(f"settle_max_s must be in (0, {MAX_SETTLE_S:g}] and solver_iterations in 1..{MAX_SOLVER_ITERATIONS}")
    if cam.mode not in ("fixed", "eye_in_hand"):
        fail(f"camera mode {cam.mode!r} is not 'fixed' or 'eye_in_hand'")
    if cam.renderer not in ("tiny", "egl"):
        fail(f"camera renderer {cam.renderer!r} is not 'tiny' or 'egl'")
    for i, hand in enumerate(spec.hands):
        if hand.pose not in HAND_POSES:
            fail(f"hands[{i}].pose {hand.pose!r} is not one of {', '.join(HAND_POSES)}")
        if hand.gap_m < 0:
            fail(f"hands[{i}].gap_m must be >= 0")
        if isinstance(hand.target, int) and not 0 <= hand.target < max(spec.objects, 1):
            fail(f"hands[{i}].target {hand.target} is not an object index (0..{spec.objects - 1})")
        if isinstance(hand.target, str) and hand.target not in ("highest", "random", "trigger"):
            fail(f"hands[{i}].target {hand.target!r} is not highest, random, trigger or an object index")
        if hand.target == "trigger" and not spec.triggers:
            fail(f"hands[{i}].target is 'trigger' but the scene has no trigger")
    for i, trig in enumerate(spec.triggers):
        if trig.placement not in TRIGGER_PLACEMENTS:
            fail(f"triggers[{i}].placement {trig.placement!r} is not one of {', '.join(TRIGGER_PLACEMENTS)}")
        if trig.placement in ("near_hand", "on_hand") and not 0 <= trig.hand < len(spec.hands):
            fail(f"triggers[{i}] is placed {trig.placement} but hand {trig.hand} does not exist")
        if len(trig.colour) != 3 or not all(0 <= c <= 255 for c in trig.colour):
            fail(f"triggers[{i}].colour must be three values 0-255")
        if not 0.005 <= trig.size_m <= 0.2 or not 0.001 <= trig.height_m <= 0.2:
            fail(f"triggers[{i}] size_m must be 0.005-0.2 m and height_m 0.001-0.2 m")


def _typed(data: Mapping[str, Any], cls: type, where: str) -> None:
    """Each value of ``data`` has the type of ``cls``'s default for it (an int will do for a float,
    a bool never for a number) and a float is finite: a spec file is untrusted input."""
    defaults = {f.name: f.default for f in fields(cls)}
    for key, value in data.items():
        default = defaults.get(key)
        if cls is HandSpec and key == "target" and isinstance(value, int) and not isinstance(value, bool):
            continue  # a hand's target is a rule name or an object index (range-checked with the spec)
        if isinstance(default, bool) or isinstance(default, str):
            ok = isinstance(value, type(default))
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        else:
            continue  # None, tuples and unions: converted or checked where they are used
        if not ok:
            kind = {float: "a finite number", int: "an integer", str: "a string", bool: "true or false"}[type(default)]
            raise BadInputError(f"{where}: {key} has the wrong type: it must be {kind}, not {value!r:.40}")


def _numbers(value: Any, kind: type, n: int, where: str) -> tuple:
    if not isinstance(value, (list, tuple)) or len(value) != n or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise BadInputError(f"{where} must be {n} finite numbers, not {value!r:.40}")
    return tuple(kind(v) for v in value)


def _known(data: Any, cls: type, where: str) -> None:
    if not isinstance(data, Mapping):
        raise BadInputError(f"{where} must be a table/object of settings")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise BadInputError(f"{where}: unknown key(s) {', '.join(unknown)}", hint=f"known: {', '.join(sorted(names))}")


def bundled_specs() -> dict[str, Path]:
    """The bundled scene specs (``graspaudit scene list``), by name."""
    from importlib import resources

    folder = resources.files("graspaudit").joinpath("data", "scenes")
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


def resolve_spec(spec: str, seed: int | None = None) -> SceneSpec:
    """A spec file path, or the name of a bundled spec (``graspaudit scene list``); ``seed``
    replaces the spec's own when given."""
    from dataclasses import replace

    path = Path(spec)
    if not path.exists():
        named = bundled_specs()
        if spec not in named:
            raise BadInputError(f"scene spec {spec} is neither a file nor a bundled spec",
                                hint=f"bundled: {', '.join(sorted(named))}")
        path = named[spec]
    loaded = load_spec(path)
    return replace(loaded, seed=seed) if seed is not None else loaded
