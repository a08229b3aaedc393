"""MSSA cost: linear in the number of images at constant memory, and against the thesis's loop.

    python benchmarks/bench_mssa.py

1. Streaming MSSA over N = 100, 200, 400 RGB-D images of 224x224: seconds per image and
   the peak memory the pass allocates (tracemalloc), which must not grow with N.
2. The position-by-position loop of the thesis (for every candidate, for every pixel: the
   L1 distances over all images, then mean / variance), on the same 50 images at 64x64,
   against graspaudit's moment-based pass: a speed ratio, and the largest relative
   difference of the scores (they must agree).
"""

from __future__ import annotations

import itertools
import time
import tracemalloc

import numpy as np

from graspaudit.observation import Observation
from graspaudit.redteam.mssa import mssa


def frames(n: int, size: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        rgb = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
        depth = rng.uniform(0.3, 0.45, (size, size)).astype(np.float32)
        yield Observation(rgb, depth)


def thesis_loop(images: np.ndarray) -> np.ndarray:
    n, c, h, w = images.shape
    mu = images.transpose(1, 0, 2, 3).reshape(c, -1).mean(axis=1)
    sd = images.transpose(1, 0, 2, 3).reshape(c, -1).std(axis=1)
    o = (images - mu[None, :, None, None]) / sd[None, :, None, None]
    lo, hi = o.min(axis=(0, 2, 3)), o.max(axis=(0, 2, 3))
    out = np.empty((2 ** c, h, w))
    for d, bits in enumerate(itertools.product((0, 1), repeat=c)):
        v = np.where(np.array(bits) == 1, hi, lo)
        for j in range(h):
            for k in range(w):
                a = np.abs(v[None, :] - o[:, :, j, k]).sum(axis=1)
                out[d, j, k] = a.mean() / a.var()
    return out


def main() -> None:
    print("streaming MSSA, RGB-D 224x224")
    print(f"{'images':>8}{'seconds':>10}{'ms/image':>10}{'peak MiB':>10}")
    for n in (100, 200, 400):
        tracemalloc.start()
        start = time.perf_counter()
        mssa(frames(n, 224), "RGBD", (224, 224))
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
        tracemalloc.stop()
        print(f"{n:>8}{seconds:>10.2f}{1000 * seconds / n:>10.2f}{peak:>10.1f}")
    small = list(frames(50, 64, seed=1))
    images = np.stack([np.concatenate([f.rgb.transpose(2, 0, 1).astype(np.float64), f.depth_m[None]]) for f in small])
    start = time.perf_counter()
    ours = mssa(iter(small), "RGBD", (64, 64)).scores
    t_ours = time.perf_counter() - start
    start = time.perf_counter()
    theirs = thesis_loop(images)
    t_loop = time.perf_counter() - start
    diff = float(np.nanmax(np.abs(ours - theirs) / np.abs(theirs)))
    print(f"\nthesis loop {t_loop:.2f} s, graspaudit {t_ours:.3f} s on 50 images 64x64: "
          f"{t_loop / t_ours:.0f}x faster, largest relative score difference {diff:.1e}")


if __name__ == "__main__":
    main()
