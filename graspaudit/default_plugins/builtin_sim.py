"""Built-in scene source: simulated pybullet scenes from a spec."""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Iterator

from graspaudit.hookspecs import hookimpl
from graspaudit.observation import Observation, SceneSource


def open_sim(spec: dict[str, Any]) -> Iterator[Observation]:
    """``spec``: ``{"spec": PATH | dict | SceneSpec, "count": N}``: N scenes with seeds seed, seed+1, ..."""
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import SceneSpec, load_spec, spec_from_dict

    base = spec["spec"]
    if not isinstance(base, SceneSpec):
        base = spec_from_dict(base) if isinstance(base, dict) else load_spec(base)
    for i in range(int(spec.get("count", 1))):
        with build_scene(replace(base, seed=base.seed + i)) as scene:
            yield scene.observe()


SIM = SceneSource("sim", "simulated pybullet tabletop scenes (objects, hand proxies, triggers) from a scene spec",
                  open_sim)


@hookimpl
def register_scene_sources(register):
    register(SIM)
