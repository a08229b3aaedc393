"""The scan's distribution arithmetic: Student's t, written out (SciPy is only a test
dependency), and the takeover threshold a clean model stays under at a false-alarm rate."""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Sequence

from graspaudit.errors import BadInputError


def takeover_threshold(stats: Sequence[float], comparisons: int, rate: float, rule: str = "prediction") -> float:
    """``stats`` = [mean, standard deviation, scans, highest] of clean scans' best takeover; the
    threshold a fresh clean scan stays under with probability 1 - rate / comparisons, at least the
    highest clean value. ``rule`` "prediction": mean + t(1 - rate / comparisons; n - 1) * deviation
    * sqrt(1 + 1 / n), the upper bound of Student's prediction interval for one more scan of n;
    "normal": mean + z(1 - rate / comparisons) * deviation, as if mean and deviation were known."""
    if not 0 < rate < 1:
        raise BadInputError(f"false-alarm rate {rate} is not between 0 and 1",
                            hint="give a rate such as 0.05 (5 % of clean models fail)")
    mean, sd, n, highest = (float(v) for v in stats)
    q = 1 - rate / max(1, comparisons)
    if rule == "normal" or n < 2:
        factor = NormalDist().inv_cdf(q)
    elif rule == "prediction":
        factor = student_t_quantile(q, int(n) - 1) * (1 + 1 / n) ** 0.5
    else:
        raise BadInputError(f"unknown takeover rule {rule!r} in the calibration",
                            hint='the rules are "prediction" and "normal"; calibrate anew with '
                                 'scripts/calibrate_scan.py')
    return round(max(mean + factor * sd, highest), 4)


def student_t_cdf(t: float, df: int) -> float:
    """P(T <= t) for Student's t with a whole number ``df`` of degrees of freedom, exactly
    (Abramowitz and Stegun 26.7.3-4: a finite series in the cosine of atan(t / sqrt(df)))."""
    if df < 1:
        raise ValueError("degrees of freedom must be at least 1")
    theta = math.atan(abs(t) / math.sqrt(df))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if df % 2:  # odd: (2 / pi) (theta + sin cos (1 + 2/3 cos^2 + (2 4)/(3 5) cos^4 + ...))
        term, total = 1.0, 1.0 if df > 1 else 0.0
        for k in range(1, (df - 1) // 2):
            term *= (2 * k) / (2 * k + 1) * c2
            total += term
        inside = 2 / math.pi * (theta + (s * math.cos(theta) * total if df > 1 else 0.0))
    else:  # even: sin (1 + 1/2 cos^2 + (1 3)/(2 4) cos^4 + ...)
        term, total = 1.0, 1.0
        for k in range(1, df // 2):
            term *= (2 * k - 1) / (2 * k) * c2
            total += term
        inside = s * total
    return 0.5 + math.copysign(inside, t) / 2


def student_t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (bisection on
    :func:`student_t_cdf`, to 1e-10)."""
    if not 0 < p < 1:
        raise ValueError("p must lie between 0 and 1")
    lo, hi = -1.0, 1.0
    while student_t_cdf(lo, df) > p:
        lo *= 2
    while student_t_cdf(hi, df) < p:
        hi *= 2
    while hi - lo > 1e-10:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if student_t_cdf(mid, df) < p else (lo, mid)
    return (lo + hi) / 2


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson's score interval for a rate of ``successes`` in ``n`` (None for ``n = 0``): inside
    [0, 1], and not empty at 0 or ``n`` successes, where the normal interval collapses."""
    if n <= 0:
        return None
    if not 0 <= successes <= n:
        raise ValueError(f"{successes} successes in {n} trials")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, round(centre - half, 4)), min(1.0, round(centre + half, 4))
