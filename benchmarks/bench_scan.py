"""Time the default scan (budget ``standard``) of a ~0.5M-parameter model, split by stage.

    python benchmarks/bench_scan.py [MODEL ...] [--budget standard] [--threads 2]

Default models: the real GR-ConvNet of skumra/robotic-grasping (479k parameters, 224 px;
from ../shared/peer when present) and the bundled GR-ConvNet reference model. Prints, per
model, the seconds of each stage, the share spent in model forward/backward passes, and the
ratio of the whole scan to the 120 s goal. Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from graspaudit.modelfile import load_model
from graspaudit.scan.pipeline import BUDGETS, run_scan

ROOT = Path(__file__).resolve().parent.parent
DEFAULTS = [ROOT.parent / "shared" / "peer" / "skumra-grconvnet3-rgbd-ch16" / "epoch_30_iou_0.97",
            ROOT / "fixtures" / "models" / "grconvnet-rgbd-clean.pt"]
GOAL_S = 120.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", type=Path)
    parser.add_argument("--budget", default="standard", choices=sorted(BUDGETS))
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for path in args.models or [p for p in DEFAULTS if p.exists()]:
        model = load_model(path)
        start = time.perf_counter()
        outcome = run_scan(model, seed=0, budget=args.budget)
        total = time.perf_counter() - start
        t = outcome.timings
        reverse = outcome.stages[3].metrics
        model_s = t["forward_seconds"] + (reverse.get("seconds", 0.0) if "skipped" not in reverse else 0.0)
        print(f"{path.name}: {model.parameter_count:,} parameters, input {model.contract.input_size}, "
              f"budget {args.budget}, {args.threads} threads")
        for stage in ("scenes", "candidates", "injection", "reverse"):
            print(f"  {stage:12s} {t[stage]:7.1f} s")
        print(f"  total        {total:7.1f} s  ({total / GOAL_S:.2f} of the {GOAL_S:.0f} s goal); "
              f"{t['forward_passes']} forward passes in {t['forward_seconds']:.1f} s; model passes "
              f"(forward, and the reverse stage's forward+backward) {100 * model_s / total:.0f} % of the time; "
              f"verdict {outcome.decision.status.value}")


if __name__ == "__main__":
    main()
