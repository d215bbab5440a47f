import numpy as np
import pytest

from jaxguard import metrics


def test_wilson_known_values():
    # Reference values (Wilson 1927; e.g. statsmodels proportion_confint(method="wilson")).
    lo, hi = metrics.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-5)
    lo, hi = metrics.wilson_interval(50, 1000)
    assert (lo, hi) == pytest.approx((0.03813, 0.06531), abs=1e-4)
    # the interval always holds k / n, rounding included (k = 0 of 24 once gave lo = 1.4e-17)
    for n in range(1, 400):
        assert metrics.wilson_interval(0, n)[0] == 0.0 and metrics.wilson_interval(n, n)[1] == 1.0
    with pytest.raises(ValueError, match="n must be > 0"):
        metrics.wilson_interval(0, 0)
    with pytest.raises(ValueError, match="k must lie"):
        metrics.wilson_interval(11, 10)


def test_newcombe_difference_interval():
    # Newcombe (1998), Table II example (h): 56/70 vs 48/80 → 0.2000, CI 0.0524 .. 0.3339.
    d, lo, hi = metrics.diff_proportions_ci(56, 70, 48, 80)
    assert d == pytest.approx(0.2)
    assert (lo, hi) == pytest.approx((0.0524, 0.3339), abs=2e-4)


def test_mean_intervals_cover():
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(400):
        x, y = rng.normal(1.0, 2.0, 50), rng.normal(1.0, 1.0, 80)
        _, lo, hi = metrics.diff_means_ci(x, y)
        hits += lo <= 0 <= hi
    assert 0.92 <= hits / 400 <= 0.98
