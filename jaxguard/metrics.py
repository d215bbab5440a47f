"""Interval estimates for the figures jaxguard reports (crash rates, means, differences)."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

Z95 = 1.959963984540054


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a proportion k / n (sane at k = 0 and k = n)."""
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must lie in [0, n={n}], got {k}")
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the interval holds p exactly; rounding may leave a bound a hair past it at k = 0 or n
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def diff_proportions_ci(k1: int, n1: int, k2: int, n2: int, z: float = Z95):
    """p1 − p2 with Newcombe's hybrid score interval (method 10), built from Wilson intervals."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return d, lo, hi


def mean_ci(x, z: float = Z95) -> tuple[float, float, float]:
    """Mean with a normal 95 % interval (standard error from the sample sd)."""
    x = np.asarray(x, np.float64)
    m = float(x.mean())
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0
    return m, m - z * se, m + z * se


def diff_means_ci(x, y, z: float = Z95) -> tuple[float, float, float]:
    """mean(x) − mean(y) with a Welch (unequal variance) normal 95 % interval."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    d = float(x.mean() - y.mean())
    se = math.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y))
    return d, d - z * se, d + z * se


def ks_2samp(x, y) -> tuple[float, float]:
    """Two-sample Kolmogorov–Smirnov statistic and p-value."""
    r = stats.ks_2samp(np.asarray(x), np.asarray(y))
    return float(r.statistic), float(r.pvalue)
