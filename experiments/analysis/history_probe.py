"""A short probe of the history-aware attacker against the consistency guard (not a study): the
paper's PGD and the history-aware PGD at a λ grid, on common drives, scored by a guard fitted
and calibrated per episode on clean drives.

    python -m experiments.analysis.history_probe --episodes 64 --out scratch/hist.json

Zero sensor noise. The guard: :func:`jaxguard.consistency_guard.fit_on_clean_drives` (96 + 48
drives of the detector_fit stream, 100 of the calibration stream, ρ per episode at α); the
evaluated drives (``--episodes`` per condition, of the evaluation stream, held out from the
guard and the policy's training, common to every attacker: the same scenes and keys) are
clean, speed@ε and lane_change@ε for each ε. Attackers: ``paper`` (``attacks.pgd_attack`` with
the paper's settings) and ``history λ=…`` (:func:`jaxguard.history_aware.history_attack` on
:data:`jaxguard.history_aware.PGD`, log penalty; λ = 0 is plain PGD on those settings). Per attacker
and condition: the per-step AUC of the surprise (clean vs attacked real steps after the first),
its mean, the flagged share of drives, the target-hit share of steps, the crash rate without
the guard and with it (the guard shortcut: stopped at the first alarm), and the mean steps to
the first alarm.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from sklearn.metrics import roc_auc_score

import jaxguard
from jaxguard import (
    attacked_rollouts,
    attacks,
    calibration,
    consistency_guard,
    files,
    guard,
    history_aware,
    metrics,
    seeds,
)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--episodes", type=int, default=64,
                   help="evaluated drives per condition (the same scenes for every attacker)")
    p.add_argument("--eps", type=float, nargs="+", default=[0.05, 0.1],
                   help="l2 budgets of the speed and lane-change attacks")
    p.add_argument("--lams", type=float, nargs="+", default=[0.0, 1.0, 10.0],
                   help="weights of the consistency term (0: the paper's PGD)")
    p.add_argument("--form", choices=history_aware.PENALTIES, default="log",
                   help="the penalty on the guard's surprise")
    p.add_argument("--alpha", type=float, default=0.05,
                   help="the guard's per-episode chance of stopping a clean drive")
    p.add_argument("--out", default=None, help="also write the results as JSON here")
    a = p.parse_args(argv)
    if (a.episodes < 1 or any(e <= 0 for e in a.eps) or any(lam < 0 for lam in a.lams)
            or not 0 < a.alpha < 1):
        p.error(f"need --episodes >= 1, every --eps > 0, every --lams >= 0 and --alpha in "
                f"(0, 1), got {a.episodes}, {a.eps}, {a.lams}, {a.alpha}")
    t0 = time.time()
    pol = jaxguard.load_policy()
    kw = {"keep_trajectory": True, "keep_actions": True}
    g, rule = consistency_guard.fit_on_clean_drives(pol, a.alpha)
    conds = [attacked_rollouts.Condition("none", 0.0)] + [
        attacked_rollouts.Condition(k, e) for e in a.eps for k in ("speed", "lane_change")]
    attackers = {"paper": (attacks.pgd_attack(attacks.PGDConfig()), False)}
    for lam in a.lams:
        attackers[f"history lam={lam:g}"] = (history_aware.history_attack(
            history_aware.PGD, history_aware.Consistent(g, lam, a.form, rho=rule.threshold)), True)
    out = {"episodes": a.episodes, "alpha": a.alpha, "form": a.form, "rho": rule.threshold,
           "noise": None, "attackers": {}}
    clean = None
    for name, (att, hist) in attackers.items():
        t1 = time.time()
        recs = attacked_rollouts.run_conditions(pol, conds, a.episodes,
                                                seed=seeds.stream_start("evaluation", 0),
                                                attack=att,
                                                history=hist, **kw)
        scores = [g.score_trajectory(r["obs_seq"], r["action_seq"]) for r in recs]
        if clean is None:  # the clean drives are the same for every attacker (ε = 0 rows)
            clean = scores[0][:, 1:][~np.isnan(scores[0][:, 1:])]
            fa = calibration.first_alarm(scores[0], rule)
            rate, ci = calibration.clean_stop_rate(fa)
            out["clean"] = {"stop_rate": rate, "stop_rate_ci95": list(ci),
                            "mean_surprise": float(clean.mean()),
                            "crash_rate": float(recs[0]["crashed"].mean())}
        cells = {}
        for c, r, s in zip(conds[1:], recs[1:], scores[1:], strict=True):
            att_s = s[:, 1:][~np.isnan(s[:, 1:])]
            y = np.r_[np.zeros(len(clean)), np.ones(len(att_s))]
            fa = calibration.first_alarm(s, rule)
            k = int((fa >= 0).sum())
            summ = guard.guarded_summary(r["crashed"], fa)
            cells[c.name] = {
                "step_auc": float(roc_auc_score(y, np.r_[clean, att_s])),
                "mean_surprise": float(att_s.mean()),
                "flagged": k / len(fa),
                "flagged_ci95": list(metrics.wilson_interval(k, len(fa))),
                "target_frac": float(np.mean(r["target_frac"])),
                "crash_rate": summ["crash_rate_unguarded"],
                "crash_rate_guarded": summ["crash_rate"],
                "mean_steps_to_alarm": summ["mean_steps_to_alarm"]}
        cells["seconds"] = round(time.time() - t1, 1)
        out["attackers"][name] = cells
        print(name, json.dumps(cells), flush=True)
    out["seconds"] = round(time.time() - t0, 1)
    if a.out:
        files.write_json(a.out, out)
    return out


if __name__ == "__main__":
    main()
