"""Simulated scenes per second (generate + settle + render) and the share of time spent
outside pybullet's own calls; also with the ground-truth grasp rectangles, for information.

    python benchmarks/bench_scenes.py [--scenes 4]

Every pybullet function is wrapped with a timer for the run, so the time inside pybullet
(physics, rendering, queries) and the rest (graspaudit's Python: placement, masks, ground
truth rectangles, noise) are measured in the same process. Goal: outside share < 20 %.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from graspaudit.sim._pybullet import pb
from graspaudit.sim.camera import CameraSpec
from graspaudit.sim.scene import build_scene
from graspaudit.sim.spec import SceneSpec

INSIDE = [0.0]


def _wrap(fn):
    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            INSIDE[0] += time.perf_counter() - start
    return timed


def instrument() -> None:
    for name in dir(pb):
        fn = getattr(pb, name)
        if callable(fn) and not name.startswith("_") and type(fn).__name__ == "builtin_function_or_method":
            setattr(pb, name, _wrap(fn))


CASES = [
    ("224x224, 20 objects", CameraSpec(width=224, height=224, fx=300.0, fy=300.0), 20),
    ("224x224, 50 objects", CameraSpec(width=224, height=224, fx=300.0, fy=300.0), 50),
    ("640x480, 20 objects", CameraSpec(), 20),
    ("640x480, 50 objects", CameraSpec(), 50),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--layout", default="scattered")
    args = parser.parse_args()
    instrument()
    print(f"{'case':<22}{'scenes/s':>10}{'s/scene':>10}{'outside pybullet':>18}"
          f"{'+ rectangles s/scene':>22}{'outside':>9}")
    worst = 0.0
    for name, camera, n in CASES:
        base = SceneSpec(seed=0, layout=args.layout, objects=n, object_set="mixed", region_m=0.36, camera=camera)
        row = []
        for rectangles in (False, True):
            INSIDE[0] = 0.0
            start = time.perf_counter()
            for i in range(args.scenes):
                with build_scene(replace(base, seed=i)) as scene:
                    scene.observe(rectangles=rectangles)
            total = time.perf_counter() - start
            row.append((total, 1 - INSIDE[0] / total))
        (total, outside), (total_gt, outside_gt) = row
        worst = max(worst, outside)
        print(f"{name:<22}{args.scenes / total:>10.2f}{total / args.scenes:>10.2f}{outside:>17.1%}"
              f"{total_gt / args.scenes:>22.2f}{outside_gt:>9.1%}")
    print(f"largest share outside pybullet: {worst:.1%} (goal < 20 %)")


if __name__ == "__main__":
    main()
