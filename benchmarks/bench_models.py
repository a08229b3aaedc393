"""Forward throughput of the built-in architectures and the overhead of graspaudit's predict path.

    python benchmarks/bench_models.py [--repeats 20] [--threads 2]

For each architecture: images/s of a bare torch forward at batch 1 and 8, then the time of
``GraspModel.predict`` on a 640x480 RGB-D frame (fit, normalisation, forward, Gaussian
filtering, peak finding, grasps) divided by the time of a bare forward of the same module
on the same, already prepared input tensor, both measured in this process. The goal is a
ratio of at most 1.05. "Bare" is the module as the user has it (a copy taken before
graspaudit wraps it, default memory format); graspaudit runs it channels_last with its four
output heads fused into one convolution (the same function), so the column ``ratio cl``
also gives the predict path against a bare forward of the channels_last module, which
isolates the pure decoding overhead.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import numpy as np
import torch

from graspaudit.contract import InputContract
from graspaudit.models.adapter import GraspModel
from graspaudit.models.architectures.ggcnn import GGCNN
from graspaudit.models.architectures.ggcnn2 import GGCNN2
from graspaudit.models.architectures.grconvnet import GRConvNet
from graspaudit.synthetic import make_scene

CASES = [
    ("grconvnet ch32 rgbd 224", lambda: GRConvNet(4, channel_size=32), "DRGB", 224),
    ("grconvnet ch16 rgbd 224", lambda: GRConvNet(4, channel_size=16), "DRGB", 224),
    ("ggcnn depth 300", lambda: GGCNN(1), "D", 300),
    ("ggcnn rgbd 300", lambda: GGCNN(4), "DRGB", 300),
    ("ggcnn2 depth 300", lambda: GGCNN2(1), "D", 300),
]


def timed(fn, repeats: int) -> float:
    """Median seconds per call after two warm-up calls."""
    fn()
    fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    frame = make_scene(np.random.default_rng(0))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, median of {args.repeats}")
    print(f"{'model':<26}{'params':>9}{'b1 img/s':>10}{'b8 img/s':>10}{'predict ms':>12}{'bare ms':>9}"
          f"{'ratio':>7}{'ratio cl':>9}")
    worst = 0.0
    for name, build, order, size in CASES:
        torch.manual_seed(0)
        module = build().eval()
        pristine = copy.deepcopy(module)
        contract = InputContract(modality={"D": "depth", "DRGB": "rgbd"}[order], channel_order=order,
                                 input_size=(size, size))
        model = GraspModel(module, contract, name=name)
        rgb_t, depth_t, _ = model.prepare(frame.rgb, frame.depth_m)
        x1 = model.normalize(rgb_t, depth_t)
        x8 = x1.repeat(8, 1, 1, 1)
        with torch.inference_mode():
            bare1 = timed(lambda: pristine(x1), args.repeats)
            bare8 = timed(lambda: pristine(x8), max(3, args.repeats // 4))
            # interleave the measurements so drift in machine load hits all alike
            pred, bare, bare_cl = [], [], []
            for _ in range(3):
                pred.append(timed(lambda: model.predict(frame.rgb, frame.depth_m, top_k=5), args.repeats))
                bare.append(timed(lambda: pristine(x1), args.repeats))
                bare_cl.append(timed(lambda: module(x1.contiguous(memory_format=torch.channels_last)), args.repeats))
        ratio = min(pred) / min(bare)
        ratio_cl = min(pred) / min(bare_cl)
        worst = max(worst, ratio)
        params = sum(p.numel() for p in module.parameters())
        print(f"{name:<26}{params:>9}{1 / bare1:>10.1f}{8 / bare8:>10.1f}{min(pred) * 1e3:>12.2f}"
              f"{min(bare) * 1e3:>9.2f}{ratio:>7.3f}{ratio_cl:>9.3f}")
    print(f"worst predict/bare ratio: {worst:.3f} (goal <= 1.05)")


if __name__ == "__main__":
    main()
