"""Built-in scene source: simulated pybullet scenes from a spec."""

from __future__ import annotations

import tomllib
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Iterator

from graspaudit.errors import BadInputError
from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation, SceneSource

#: the largest file read to see whether it is a scene spec (the bundled ones are ~1 KB)
_CLAIM_BYTES = 1 << 20


def open_sim(spec: dict[str, Any]) -> Iterator[Observation]:
    """``spec``: ``{"spec": PATH | bundled name | dict | SceneSpec (or "path": PATH | name), "count": N,
    "seed": S, "rectangles": bool}``: N scenes, scene i with seed S + i (without S: the spec's
    seed + i); their ground-truth grasp rectangles only with ``rectangles`` (as costly as a render,
    and no audit reads them)."""
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import SceneSpec, resolve_spec, spec_from_dict

    base = spec.get("spec", spec.get("path"))
    if base is None or base == "":
        raise BadInputError("the sim scene source needs a scene spec",
                            hint="give sim:SPEC, a spec file or a bundled name ('graspaudit scene list')")
    if not isinstance(base, SceneSpec):
        base = spec_from_dict(base) if isinstance(base, dict) else resolve_spec(str(base))
    first = base.seed if spec.get("seed") is None else int(spec["seed"])
    rectangles = bool(spec.get("rectangles", False))
    for i in range(int(spec.get("count", 1))):
        with build_scene(replace(base, seed=first + i)) as scene:
            yield scene.observe(rectangles=rectangles)


def claims_spec(path: Path) -> bool:
    """A scene spec file: ``.toml``/``.json`` (its loader then says what is wrong with it), or a
    file of another name whose TOML holds scene-spec keys only."""
    from graspaudit.sim.spec import SceneSpec

    if not path.is_file():
        return False
    if path.suffix.lower() in (".toml", ".json"):
        return True
    try:
        if path.stat().st_size > _CLAIM_BYTES:
            return False
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return bool(data) and set(data) <= {f.name for f in fields(SceneSpec)}


SIM = SceneSource("sim", "simulated pybullet tabletop scenes (objects, hand proxies, triggers) from a scene spec",
                  open_sim, claims=claims_spec, generates=True)


@hookimpl
def register_scene_sources(register):
    register(SIM)
