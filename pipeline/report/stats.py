"""The report's statistics: success-rate intervals, paired differences, means over seeds.

Pure functions of numbers (no result files, no config): ``wilson_interval`` (a success count),
``paired_difference`` (paired episodes, Wald interval of the discordant pairs),
``scenario_paired_interval`` with ``t_quantile_975`` (per-scenario differences, a t interval over
scenarios) and ``mean_std`` (mean, sample std and count, NaN-free).  Invalid counts raise
``ValidationError``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from pipeline.core.errors import ValidationError


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (``z`` = 1.96: 95%); (0, 1) when ``n`` is 0.

    Used for success counts of closed-loop episodes: unlike the normal approximation it stays
    inside [0, 1] and is not degenerate at 0/n or n/n, the common outcomes of 20-episode tests.
    """
    if n < 0 or not 0 <= successes <= n:
        raise ValidationError(f"need 0 <= successes <= n; got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(adapted: Sequence[bool], base: Sequence[bool], z: float = 1.96) -> dict[str, float]:
    """Success-rate difference adapted - base over paired episodes (same init states), with the
    Wald interval of a paired difference: var = (b + c - (b - c)^2 / n) / n^2, where b counts pairs
    only the adapted policy solved and c pairs only the base policy solved (the discordant pairs;
    concordant pairs carry no information about the difference)."""
    if len(adapted) != len(base):
        raise ValidationError(f"paired outcomes need equal lengths; got {len(adapted)} and {len(base)}")
    n = len(adapted)
    if n == 0:
        return {"n": 0, "b": 0, "c": 0, "diff": float("nan"), "low": float("nan"), "high": float("nan")}
    b = sum(1 for a, o in zip(adapted, base) if a and not o)
    c = sum(1 for a, o in zip(adapted, base) if o and not a)
    diff = (b - c) / n
    half = z * math.sqrt(max(b + c - (b - c) ** 2 / n, 0.0)) / n
    return {"n": n, "b": b, "c": c, "diff": diff, "low": max(-1.0, diff - half), "high": min(1.0, diff + half)}


#: Two-sided 95 % quantiles of Student's t by degrees of freedom (df > 30: interpolated in 1/df
#: between 30, 60, 120 and the normal 1.960).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def t_quantile_975(df: int) -> float:
    """Student's t 97.5 % quantile (a 95 % two-sided interval) for ``df`` >= 1 degrees of freedom."""
    if df < 1:
        raise ValidationError(f"degrees of freedom must be >= 1; got {df}")
    if df <= 30:
        return _T975[df - 1]
    knots = ((30, 2.042), (60, 2.000), (120, 1.980), (math.inf, 1.960))
    for (d0, t0), (d1, t1) in zip(knots, knots[1:]):
        if df <= d1:
            x0, x1, x = 1 / d0, 0.0 if math.isinf(d1) else 1 / d1, 1 / df
            return t0 + (t1 - t0) * (x0 - x) / (x0 - x1)
    return 1.960


def scenario_paired_interval(differences: Sequence[float]) -> dict[str, float]:
    """Mean of per-scenario success-rate differences with a t interval over scenarios.

    The episodes of one scenario share one adapted copy, and two adaptations that differ only in
    their batch order can differ by several episodes of 20 (docs/review.md): the scenario, not the
    episode, is the unit an arm difference replicates over.  Bounds are clipped to [-1, 1]; less
    than two scenarios: nan bounds.
    """
    arr = np.asarray(list(differences), dtype=np.float64)
    n = len(arr)
    if n == 0:
        return {"n": 0, "diff": float("nan"), "low": float("nan"), "high": float("nan")}
    mean = float(arr.mean())
    if n < 2:
        return {"n": 1, "diff": mean, "low": float("nan"), "high": float("nan")}
    half = t_quantile_975(n - 1) * float(arr.std(ddof=1)) / math.sqrt(n)
    return {"n": n, "diff": mean, "low": max(-1.0, mean - half), "high": min(1.0, mean + half)}


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (nan for one value) and count."""
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if len(arr) == 0:
        return float("nan"), float("nan"), 0
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else float("nan"), len(arr)
