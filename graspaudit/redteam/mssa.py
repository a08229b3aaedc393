"""MSSA, multimodal shortcut searching (thesis §3.3, Eq 3.1-3.6), in one streaming pass.

For every candidate value V(d) (each channel at its dataset minimum, bit 0, or maximum,
bit 1; d read as bits in the channel order, e.g. (R,G,B,D)) and every pixel position,
Score(d, j, k) = mean_i a_i / var_i a_i with a_i = ‖V(d) - O_i(j,k)‖₁ over channels and O the
per-channel standardised image. Because each V_c is the channel's min or max,
|V_c - O_c| = s_c (V_c - O_c) with s_c = ±1, so a_i is linear in the image and its per-pixel
mean and variance follow exactly from per-pixel first and second moments (cross-channel
included), gathered in one pass with 2·C + C(C+1)/2 accumulators per pixel: the dataset is
never held in memory. The shortcut is the argmax over (d, j, k), the longcut the argmin.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from graspaudit.errors import BadInputError
from graspaudit.observation import Observation

CHANNELS = {"R": 0, "G": 1, "B": 2}


@dataclass
class Moments:
    """Streaming per-pixel moments of the raw channels, plus global min/max per channel."""

    order: str
    size: tuple[int, int]
    n: int = 0
    s1: np.ndarray | None = None  # C×H×W sums
    s2: np.ndarray | None = None  # C×C×H×W sums of products
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None

    def add(self, x: np.ndarray) -> None:
        """Add one C×H×W image (float64)."""
        if self.s1 is None:
            c = x.shape[0]
            self.s1 = np.zeros_like(x)
            self.s2 = np.zeros((c, c, *x.shape[1:]))
            self.lo = np.full(c, np.inf)
            self.hi = np.full(c, -np.inf)
        self.n += 1
        self.s1 += x
        for a in range(x.shape[0]):
            for b in range(a, x.shape[0]):
                prod = x[a] * x[b]
                self.s2[a, b] += prod
                if a != b:
                    self.s2[b, a] += prod
        self.lo = np.minimum(self.lo, x.reshape(x.shape[0], -1).min(axis=1))
        self.hi = np.maximum(self.hi, x.reshape(x.shape[0], -1).max(axis=1))


@dataclass
class MSSAResult:
    """Shortcut and longcut, their values (raw and standardised) and positions, the scores."""

    order: str
    size: tuple[int, int]
    images: int
    mean: np.ndarray
    std: np.ndarray
    raw_min: np.ndarray
    raw_max: np.ndarray
    scores: np.ndarray  # 2^C × H × W
    candidates: list[tuple[int, ...]] = field(default_factory=list)

    def _best(self, pick: Any) -> dict[str, Any]:
        d, j, k = np.unravel_index(pick(self.scores), self.scores.shape)
        bits = self.candidates[int(d)]
        raw = [float(self.raw_max[c] if b else self.raw_min[c]) for c, b in enumerate(bits)]
        return {"candidate": int(d), "bits": list(bits), "raw_value": raw,
                "value": [float((raw[c] - self.mean[c]) / self.std[c]) for c in range(len(bits))],
                "position": [int(j), int(k)], "score": float(self.scores[d, j, k])}

    @property
    def shortcut(self) -> dict[str, Any]:
        return self._best(np.nanargmax)

    @property
    def longcut(self) -> dict[str, Any]:
        return self._best(np.nanargmin)

    def table(self) -> list[dict[str, Any]]:
        """Per candidate: its bits, raw value, and the max, mean and min of its score map."""
        rows = []
        for d, bits in enumerate(self.candidates):
            s = self.scores[d]
            raw = [float(self.raw_max[c] if b else self.raw_min[c]) for c, b in enumerate(bits)]
            j, k = np.unravel_index(np.nanargmax(s), s.shape)
            rows.append({"candidate": d, "bits": "".join(map(str, bits)), "raw_value": raw,
                         "max_score": float(np.nanmax(s)), "mean_score": float(np.nanmean(s)),
                         "min_score": float(np.nanmin(s)), "argmax": [int(j), int(k)]})
        return rows

    def to_dict(self) -> dict[str, Any]:
        return {"channel_order": self.order, "size": list(self.size), "images": self.images,
                "mean": self.mean.tolist(), "std": self.std.tolist(), "raw_min": self.raw_min.tolist(),
                "raw_max": self.raw_max.tolist(), "shortcut": self.shortcut, "longcut": self.longcut,
                "table": self.table()}


def image_channels(observation: Observation, order: str, size: tuple[int, int]) -> np.ndarray:
    """The observation's raw channels (RGB 0-255, depth metres with holes as 0) at ``size``, C×H×W."""
    import cv2

    planes = []
    h, w = size
    for ch in order:
        if ch == "D":
            if observation.depth_m is None:
                raise BadInputError("an image has no depth, but the channel order reads depth")
            plane = np.nan_to_num(observation.depth_m.astype(np.float64), nan=0.0)
        else:
            if observation.rgb is None:
                raise BadInputError("an image has no RGB, but the channel order reads colour")
            plane = observation.rgb[:, :, CHANNELS[ch]].astype(np.float64)
        if plane.shape != (h, w):
            plane = cv2.resize(plane, (w, h), interpolation=cv2.INTER_NEAREST)
        planes.append(plane)
    return np.stack(planes)


def accumulate(observations: Iterable[Observation], order: str, size: tuple[int, int]) -> Moments:
    moments = Moments(order.upper(), tuple(size))
    for obs in observations:
        moments.add(image_channels(obs, moments.order, moments.size))
    if moments.n < 2:
        raise BadInputError(f"MSSA needs at least 2 images, got {moments.n}")
    return moments


def mssa(observations: Iterable[Observation], order: str = "RGBD", size: tuple[int, int] = (224, 224)) -> MSSAResult:
    """Run MSSA over a stream of observations (one pass)."""
    return scores_from_moments(accumulate(observations, order, size))


def scores_from_moments(m: Moments) -> MSSAResult:
    n, c = m.n, len(m.order)
    mean_px = m.s1 / n  # per-pixel mean of raw x
    cov_px = m.s2 / n - mean_px[:, None] * mean_px[None, :]  # per-pixel covariance (population)
    mu = m.s1.reshape(c, -1).sum(axis=1) / (n * m.s1[0].size)  # per-channel dataset mean
    second = np.array([m.s2[a, a].sum() for a in range(c)]) / (n * m.s1[0].size)
    sigma = np.sqrt(np.maximum(second - mu ** 2, 1e-12))
    candidates = list(itertools.product((0, 1), repeat=c))
    scores = np.empty((len(candidates), *m.size))
    o_mean = (mean_px - mu[:, None, None]) / sigma[:, None, None]
    o_cov = cov_px / (sigma[:, None, None, None] * sigma[None, :, None, None])
    v_lo, v_hi = (m.lo - mu) / sigma, (m.hi - mu) / sigma
    for d, bits in enumerate(candidates):
        s = np.array([1.0 if b else -1.0 for b in bits])  # |V - O| = s (V - O): V is the max (s=+1) or min
        v = np.where(np.array(bits) == 1, v_hi, v_lo)
        mean_a = np.einsum("c,chw->hw", s, v[:, None, None] - o_mean)
        var_a = np.einsum("a,b,abhw->hw", s, s, o_cov)
        with np.errstate(divide="ignore", invalid="ignore"):
            scores[d] = np.where(var_a > 1e-12, mean_a / var_a, np.nan)
    return MSSAResult(m.order, m.size, n, mu, sigma, m.lo, m.hi, scores, candidates)


def direct_scores(images: np.ndarray, order: str = "RGBD") -> np.ndarray:
    """The thesis's definition computed directly on an N×C×H×W array (for tests and benchmarks)."""
    n, c = images.shape[:2]
    mu = images.transpose(1, 0, 2, 3).reshape(c, -1).mean(axis=1)
    sigma = images.transpose(1, 0, 2, 3).reshape(c, -1).std(axis=1)
    o = (images - mu[None, :, None, None]) / sigma[None, :, None, None]
    lo, hi = o.transpose(1, 0, 2, 3).reshape(c, -1).min(axis=1), o.transpose(1, 0, 2, 3).reshape(c, -1).max(axis=1)
    out = []
    for bits in itertools.product((0, 1), repeat=c):
        v = np.where(np.array(bits) == 1, hi, lo)
        a = np.abs(v[None, :, None, None] - o).sum(axis=1)
        out.append(a.mean(axis=0) / a.var(axis=0))
    return np.stack(out)


def agent_positions(agent: Any, observations: Iterable[Observation]) -> list[tuple[int, int]]:
    """Eq 3.6: per image, the argmax of a clean agent model's quality map (in image pixels)."""
    import torch

    out = []
    for obs in observations:
        rgb, depth, transform = agent.prepare(obs.rgb, obs.depth_m)
        with torch.inference_mode():
            q = agent.forward_images(rgb, depth).quality[0, 0].numpy()
        from graspaudit.imaging import gaussian_filter

        r, c = np.unravel_index(int(np.argmax(gaussian_filter(q, 2.0))), q.shape)
        row, col = transform.to_image(float(r), float(c))
        out.append((int(round(row)), int(round(col))))
    return out
