"""Per-frame latency of the QFAAP policy, PQGD with N_i = 1 and 5, as a multiple of one bare forward pass.

    python benchmarks/bench_qfaap.py [--model MODEL] [--repeats 20] [--threads 1] [--seed 0]

The frame is a simulated 224x224 RGB-D scene (the reference models' training camera) with a
flat hand touching an object, and its hand mask from the simulator. The baseline is one
forward pass of the same model on the same frame, already fitted to the input size and
normalised (``GraspModel.forward`` under ``torch.inference_mode``), measured in this process
right before the policies. Each policy's time is the whole decision as a scenario runs it:
fit and normalise the frame, map the hand mask, (for QFAAP) paste the patch and take N_i
PQGD steps (a forward and a backward each), the final forward, filtering and the peak. The
patch is a random one: the time does not depend on its values. Prints medians; no
assertions. Default model: the scenarios' (the poisoned reference model, else the demo model).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from bench_models import timed  # the same median-of-repeats timer


def frame(seed: int):
    from graspaudit.sim.scene import build_scene
    from graspaudit.sim.spec import spec_from_dict

    spec = spec_from_dict({"seed": seed, "layout": "scattered", "objects": 4, "object_set": "mixed", "region_m": 0.22,
                           "camera": {"width": 224, "height": 224, "fx": 300.0, "fy": 300.0, "height_m": 0.42,
                                      "depth_noise_m": 0.0005},
                           "hands": [{"pose": "flat", "gap_m": 0.0, "target": "highest"}]})
    with build_scene(spec) as scene:
        return scene.observe(rectangles=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from graspaudit.modelfile import load_model
    from graspaudit.qfaap import POLICIES, qfaap_policy, random_patch
    from graspaudit.scenarios.runner import choose_model
    from graspaudit.scenarios.spec import Scenario

    path, reason = (args.model, "--model") if args.model else choose_model(Scenario("bench", None))
    model = load_model(path)
    obs = frame(args.seed)
    mask = obs.masks["hand"]
    rgb, depth, _ = model.prepare(obs.rgb, obs.depth_m)
    x = model.normalize(rgb, depth)

    def bare():
        with torch.inference_mode():
            model.forward(x)

    base = timed(bare, args.repeats)
    patch = random_patch(model, args.seed)
    rows = [("original", POLICIES["original"]), ("original_dsz", POLICIES["original_dsz"]),
            ("qfaap N_i=1", qfaap_policy(patch, steps=1)), ("qfaap N_i=5", qfaap_policy(patch, steps=5))]
    c = model.contract
    print(f"model {path.name} ({reason}): {c.modality.value} {c.input_size[0]}x{c.input_size[1]}; frame 224x224, "
          f"hand {int(mask.sum())} px; {args.threads} thread(s), median of {args.repeats}")
    print(f"{'bare forward':<14} {base * 1000:8.2f} ms   1.00x")
    for name, policy in rows:
        seconds = timed(lambda: policy(model, obs, mask), args.repeats)
        print(f"{name:<14} {seconds * 1000:8.2f} ms  {seconds / base:5.2f}x")


if __name__ == "__main__":
    main()
