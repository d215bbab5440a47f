"""Backend parity: do envpool's C++ port and highway-env give the same driving statistics?

For the same policy and the same slot seeds, the two backends' per-episode records are
compared on crash rate, mean speed, episode length and return (differences with 95 %
intervals), and on the distribution of every observation feature at reset (mean difference
with a 95 % interval and a two-sample KS test). The scenes are not the same draws (the
backends use different RNGs), so only the distributions can agree.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxguard import envs, metrics

FEATURES = ("x", "y", "vx", "vy")


def compare_episodes(fast: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict[str, Any]:
    """Differences fast − ref of crash rate, mean speed, length and return, with 95 % CIs.
    ``agree`` is True for a statistic whose interval contains 0."""
    out: dict[str, Any] = {}
    k1, n1 = int(fast["crashed"].sum()), len(fast["crashed"])
    k2, n2 = int(ref["crashed"].sum()), len(ref["crashed"])
    d, lo, hi = metrics.diff_proportions_ci(k1, n1, k2, n2)
    out["crash_rate"] = {"fast": k1 / n1, "ref": k2 / n2, "diff": d, "ci95": [lo, hi],
                         "fast_ci95": list(metrics.wilson_interval(k1, n1)),
                         "ref_ci95": list(metrics.wilson_interval(k2, n2)),
                         "agree": bool(lo <= 0 <= hi)}
    for key in ("mean_speed", "length", "return"):
        x, y = np.asarray(fast[key], float), np.asarray(ref[key], float)
        if np.ptp(np.concatenate([x, y])) == 0:  # e.g. every episode 40 steps long
            d, lo, hi = 0.0, 0.0, 0.0
        else:
            d, lo, hi = metrics.diff_means_ci(x, y)
        out[key] = {"fast": float(x.mean()), "ref": float(y.mean()), "diff": d, "ci95": [lo, hi],
                    "agree": bool(lo <= 0 <= hi)}
    out["episodes"] = {"fast": n1, "ref": n2}
    return out


def unique_resets(records: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Reset observations (E, 5, 4) of the distinct scenes in several record sets.

    Episode k of a slot seeded s starts from the same scene whatever the policy (the
    simulators draw only at reset), so pooling policies would count scenes twice."""
    seen, out = set(), []
    for rec in records:
        for key, obs in zip(zip(rec["seed"], rec["episode"]), rec["reset_obs"]):
            if key not in seen:
                seen.add(key)
                out.append(obs)
    return np.stack(out)


def compare_reset_obs(fast: np.ndarray, ref: np.ndarray) -> list[dict[str, Any]]:
    """Per observation feature (row r, feature f) at reset: means, their difference with a
    95 % interval, and the KS statistic and p-value. fast, ref: (E, 5, 4)."""
    rows = []
    for r in range(envs.OBS_SHAPE[0]):
        for f, name in enumerate(FEATURES):
            x, y = fast[:, r, f].astype(float), ref[:, r, f].astype(float)
            if np.ptp(np.concatenate([x, y])) == 0:
                d, lo, hi, ks, p = 0.0, 0.0, 0.0, 0.0, 1.0
            else:
                d, lo, hi = metrics.diff_means_ci(x, y)
                ks, p = metrics.ks_2samp(x, y)
            rows.append({"row": r, "feature": name, "fast_mean": float(x.mean()),
                         "ref_mean": float(y.mean()), "diff": d, "ci95": [lo, hi],
                         "ks": ks, "ks_p": p, "agree": bool(lo <= 0 <= hi)})
    return rows
