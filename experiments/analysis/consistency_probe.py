"""A short probe of the temporal-consistency guard (not a study): per noise level, fit the
one-step model on clean drives, calibrate per episode, and score clean vs attacked drives.

    python -m experiments.analysis.consistency_probe --episodes 64 --out scratch/cons.json

Per level (none, and jaxguard.noise.STATED): 96 clean drives of the detector_fit stream train
the model, 48 more set its residual scale, 100 of the calibration stream calibrate ρ per episode
at α (:func:`jaxguard.consistency_guard.fit_on_clean_drives`); the evaluated drives (``--episodes``
each, of the evaluation stream, common to every condition) are clean, speed@ε and
lane_change@ε. The streams are disjoint from each other and from the policy's training slots.
Reports the per-step AUC (clean vs attacked real steps after the first, which has no
predecessor), the clean stop rate and the flagged share of attacked drives.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from sklearn.metrics import roc_auc_score

import jaxguard
from jaxguard import attacked_rollouts, calibration, consistency_guard, files, metrics, noise, seeds


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--episodes", type=int, default=64,
                   help="evaluated drives per condition (the same scenes for every condition)")
    p.add_argument("--eps", type=float, default=0.05,
                   help="l2 budget of the speed and lane-change attacks")
    p.add_argument("--alpha", type=float, default=0.05,
                   help="the guard's per-episode chance of stopping a clean drive")
    p.add_argument("--position-m", type=float, default=noise.STATED.position_m,
                   help="the noisy level's position std (m); default the stated 1 m")
    p.add_argument("--speed-ms", type=float, default=noise.STATED.speed_ms,
                   help="the noisy level's speed std (m/s); default the stated 0.5 m/s")
    p.add_argument("--out", default=None, help="also write the results as JSON here")
    a = p.parse_args(argv)
    if a.episodes < 1 or not a.eps > 0 or not 0 < a.alpha < 1 or a.position_m < 0 or a.speed_ms < 0:
        p.error(f"need --episodes >= 1, --eps > 0, --alpha in (0, 1) and noise sizes >= 0, got "
                f"{a.episodes}, {a.eps}, {a.alpha}, {a.position_m}, {a.speed_ms}")
    pol = jaxguard.load_policy()
    conds = [attacked_rollouts.Condition("none", 0.0), attacked_rollouts.Condition("speed", a.eps),
             attacked_rollouts.Condition("lane_change", a.eps)]
    out = {"episodes": a.episodes, "eps": a.eps, "alpha": a.alpha, "levels": {}}
    noisy = noise.SensorNoise(a.position_m, a.speed_ms)
    for name, sn in (("zero", None), ("noisy", noisy)):
        t0 = time.time()
        kw = {"keep_trajectory": True, "keep_actions": True, "sensor_noise": sn}
        g, rule = consistency_guard.fit_on_clean_drives(pol, a.alpha, sensor_noise=sn)
        recs = attacked_rollouts.run_conditions(pol, conds, a.episodes,
                                                seed=seeds.stream_start("evaluation", 0), **kw)
        scores = [g.score_trajectory(r["obs_seq"], r["action_seq"]) for r in recs]
        clean = scores[0][:, 1:][~np.isnan(scores[0][:, 1:])]
        level = {"noise": None if sn is None else sn.as_dict(),
                 "rho": rule.threshold,
                 "clean_crash_rate": float(recs[0]["crashed"].mean())}
        fa = calibration.first_alarm(scores[0], rule)
        rate, ci = calibration.clean_stop_rate(fa)
        level["clean_stop_rate"], level["clean_stop_rate_ci95"] = rate, list(ci)
        for c, r, s in zip(conds[1:], recs[1:], scores[1:], strict=True):
            att = s[:, 1:][~np.isnan(s[:, 1:])]
            y = np.r_[np.zeros(len(clean)), np.ones(len(att))]
            k = int((calibration.first_alarm(s, rule) >= 0).sum())
            level[c.name] = {"step_auc": float(roc_auc_score(y, np.r_[clean, att])),
                             "flagged": k / len(fa), "flagged_ci95":
                             list(metrics.wilson_interval(k, len(r["length"]))),
                             "crash_rate": float(r["crashed"].mean()),
                             "target_frac": float(np.mean(r["target_frac"]))}
        level["seconds"] = round(time.time() - t0, 1)
        out["levels"][name] = level
        print(name, json.dumps(level), flush=True)
    if a.out:
        files.write_json(a.out, out)
    return out


if __name__ == "__main__":
    main()
