"""Interval estimates for the figures jaxguard reports (crash rates, means, differences), and the
breaking point of a curve: ε50 on the grid (:func:`eps50`) and read off it with a bootstrap
interval (:func:`eps50_interpolated`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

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


# --------------------------------------------------------------------------- ε50


class Eps50(NamedTuple):
    """The breaking point of one curve: ``eps`` (ε50) and the ``rate`` there, and ``index``,
    the point's position in the curve (None, None, None when no budget's rate exceeds 50 %);
    ``max_eps``, the curve's largest budget; ``note``, why there is none (the curve's highest
    rate and where), else None."""

    eps: float | None
    rate: float | None
    index: int | None
    max_eps: float | None
    note: str | None


def eps50(points: Sequence[tuple[float, float]], over: str = "exceeds 50 %") -> Eps50:
    """ε50 of a curve ``points [(ε, rate)]`` (any order): the smallest budget whose rate exceeds
    50 %, strictly (a rate of exactly 0.5 does not count, and a later dip below does not
    matter); of two points at one budget, the first. Where none does, ``note`` reads "no
    budget of the grid {over} (the most: X % at eps = Y)", the highest rate (at its smallest
    budget)."""
    if not points:
        return Eps50(None, None, None, None, f"no budget of the grid {over} (no budget)")
    max_eps = max(e for e, _ in points)
    hits = [i for i, (_, r) in enumerate(points) if r > 0.5]
    if hits:
        i = min(hits, key=lambda j: points[j][0])  # min keeps the first of equal budgets
        return Eps50(points[i][0], points[i][1], i, max_eps, None)
    e_top, r_top = max(points, key=lambda p: (p[1], -p[0]))
    return Eps50(None, None, None, max_eps,
                 f"no budget of the grid {over} (the most: {100 * r_top:.1f} % at "
                 f"eps = {e_top:g})")


def _monotone(rates: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The non-decreasing fit of ``rates`` (least squares, ``weights``: pool adjacent
    violators), along the last axis of ``rates (B, K)``."""
    out = np.empty_like(rates, dtype=float)
    for b in range(rates.shape[0]):
        vals, wts, sizes = [], [], []
        for r, w in zip(rates[b], weights):
            vals.append(float(r))
            wts.append(float(w))
            sizes.append(1)
            while len(vals) > 1 and vals[-2] > vals[-1]:
                w2 = wts[-2] + wts[-1]
                v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / w2
                n = sizes[-2] + sizes[-1]
                vals[-2:], wts[-2:], sizes[-2:] = [v], [w2], [n]
        out[b] = np.repeat(vals, sizes)
    return out


def _crossing(eps: np.ndarray, fit: np.ndarray) -> np.ndarray:
    """Per row of ``fit (B, K)`` (non-decreasing rates at the budgets ``eps (K,)``, sorted,
    the first 0), the budget where the rate reaches 50 %: between the last point at or below
    and the first above, interpolated linearly in log ε (in ε from the clean point ε = 0);
    NaN where no point exceeds 50 % or the clean rate already does."""
    out = np.full(fit.shape[0], np.nan)
    for b, f in enumerate(fit):
        above = np.flatnonzero(f > 0.5)
        if not len(above) or above[0] == 0:
            continue
        j = above[0]
        e0, e1, r0, r1 = eps[j - 1], eps[j], f[j - 1], f[j]
        t = (0.5 - r0) / (r1 - r0)
        out[b] = (e0 + t * (e1 - e0) if e0 <= 0
                  else float(np.exp(np.log(e0) + t * (np.log(e1) - np.log(e0)))))
    return out


def eps50_interpolated(curve: Mapping[float, np.ndarray], *, boot: int = 1000,
                       seed: int = 0, monotone: bool = True) -> dict:
    """ε50 read off the curve rather than the grid: ``curve {ε: outcomes (n,) bool}`` (a
    crash, or an attack's success, per episode or state; ε = 0 the clean run), its rates made
    non-decreasing in ε (a larger budget cannot help the defender: pool adjacent violators,
    weighted by the counts), then the budget where the fit crosses 50 %, linear in log ε
    between the grid points around it (from ε = 0: linear in ε). Its 95 % interval: the 2.5
    and 97.5 percentiles over ``boot`` bootstrap resamples of the outcomes, each budget's
    apart, seeded ``seed``; a resample whose curve never crosses counts as beyond the grid
    (the interval's upper end is then None). ``monotone=False``: the curve as measured, its
    first crossing (an attacker's success against a guard falls again at large ε, where the
    guard sees the full-budget perturbation). Returns ``{"eps50_interp",
    "eps50_interp_ci95"}``, None where the curve never crosses (or the clean rate already
    exceeds 50 %)."""
    eps = np.array(sorted(curve), float)
    if not len(eps) or eps[0] != 0:
        raise ValueError(f"the curve needs the clean point eps = 0, got budgets {list(eps)}")
    outs = [np.asarray(curve[e], bool).ravel() for e in eps]
    if any(len(o) == 0 for o in outs):
        raise ValueError("every budget of the curve needs at least one outcome")
    n = np.array([len(o) for o in outs], float)
    rates = np.array([o.mean() for o in outs])[None]
    def fit(r):
        return _monotone(r, n) if monotone else r

    point = _crossing(eps, fit(rates))[0]
    rng = np.random.default_rng(seed)
    boot_rates = np.stack([rng.binomial(len(o), o.mean(), size=boot) / len(o) for o in outs],
                          axis=1)  # resampling n Bernoulli outcomes = a binomial count
    cross = _crossing(eps, fit(boot_rates))
    if np.isnan(point):
        return {"eps50_interp": None, "eps50_interp_ci95": None}
    beyond = np.where(np.isnan(cross), np.inf, cross)
    with np.errstate(invalid="ignore"):  # inf - inf between two beyond-the-grid resamples:
        lo, hi = np.percentile(beyond, [2.5, 97.5])  # NaN, read as beyond (None) below
    return {"eps50_interp": float(point),
            "eps50_interp_ci95": [float(lo) if np.isfinite(lo) else None,
                                  float(hi) if np.isfinite(hi) else None]}


# --------------------------------------------------------------------------- the strongest
# attacker of a table


def strongest_rows(rows: Sequence[dict], *, cell: Sequence[str] = (), attack: str = "attack",
                   eps: str = "eps", rate: str = "rate", ci: str = "ci95",
                   episodes: str = "episodes") -> list[dict]:
    """Per cell of a results table the strongest attacker (the robust-RL convention: a
    defence is judged by the worst of the attackers it met): ``rows`` are the table's attacked
    rows (one per attacker × cell × ε > 0; the field names as given), ``cell`` the fields that
    make a cell beside ε (a detector, a defence, a radius). Returns one row per cell and ε,
    in the order of first appearance: ``{**cell, "attack": "strongest", "eps", "crash_rate",
    "ci95", "episodes", "which"}``, ``which`` the attacker of the highest crash rate (the first
    of equals, in the rows' order). The maximum of several noisy rates leans high by about
    the spread of the rates it picks from: read it with its interval and ``which``."""
    best: dict[tuple, dict] = {}
    for r in rows:
        if r.get(eps) is None or float(r[eps]) <= 0 or r.get(rate) is None:
            continue
        key = (*(r.get(c) for c in cell), float(r[eps]))
        if key not in best or r[rate] > best[key][rate]:
            best[key] = r
    return [{**{c: r.get(c) for c in cell}, "attack": "strongest", "eps": float(r[eps]),
             "crash_rate": r[rate], "ci95": r.get(ci), "episodes": r.get(episodes),
             "which": r[attack]} for r in best.values()]


def strongest_eps50(strongest: Sequence[dict], *, cell: Sequence[str] = ()) -> list[dict]:
    """ε50 of the strongest attacker's curve per cell (:func:`strongest_rows`'s rows): the
    smallest budget whose strongest crash rate exceeds 50 %, with that rate, its interval
    and which attacker it was; ``eps50`` None (and ``note``) where none does. It is never
    above the ε50 of any one attacker of the table."""
    cells: dict[tuple, list[dict]] = {}
    for r in strongest:
        cells.setdefault(tuple(r.get(c) for c in cell), []).append(r)
    out = []
    for key, rs in cells.items():
        found = eps50([(r["eps"], r["crash_rate"]) for r in rs])
        hit = None if found.index is None else rs[found.index]
        out.append({**dict(zip(cell, key)), "attack": "strongest", "eps50": found.eps,
                    "crash_rate": found.rate, "ci95": None if hit is None else hit["ci95"],
                    "which": None if hit is None else hit["which"], "note": found.note})
    return out
