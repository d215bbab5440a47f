"""Operating points (jaxguard.studies.operating): offline scoring of recorded trajectories, the
guard's rows per calibration mode against a direct per-episode computation, the breaking point,
the operating curves, and the shortcut against a real closed-loop guard."""

from itertools import pairwise
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import closed_loop_matches_shortcut

import jaxguard
from jaxguard import attacked_rollouts, calibration, detectors, guard, metrics
from jaxguard.attacked_rollouts import Condition
from jaxguard.policy import Policy, init_params
from jaxguard.studies import operating, pipeline


@pytest.fixture(scope="module")
def policy():
    return jaxguard.load_policy()


def trajectories(rng, n, shift=0.0, p_crash=0.3):
    """Synthetic scores (n, 40), NaN after each episode's end, and whether each crashed."""
    length = np.where(rng.random(n) < p_crash, rng.integers(1, 40, n), 40)
    s = rng.normal(shift, 1.0, (n, 40))
    s[np.arange(40) >= length[:, None]] = np.nan
    return s, length < 40


# --------------------------------------------------------------------------- scoring


def test_scores_are_the_detector_on_each_received_step(policy):
    rng = np.random.default_rng(0)
    seq = rng.uniform(-1, 1, (7, 40, 5, 4)).astype(np.float32)
    length = np.array([40, 1, 13, 40, 2, 39, 5])
    seq[np.arange(40) >= length[:, None]] = np.nan
    fns = {"a": lambda z: z[:, 3] - z[:, 400], "b": lambda z: jnp.sum(z ** 2, axis=1)}
    scorer = pipeline.make_scorer(policy, fns)
    small = pipeline.score_trajectories(scorer, list(fns), seq, batch=16)  # many padded chunks
    big = pipeline.score_trajectories(scorer, list(fns), seq, batch=1024)
    real = np.arange(40) < length[:, None]
    for name, f in fns.items():
        want = np.asarray(f(policy.hidden(seq[real])))
        np.testing.assert_allclose(small[name][real], want, rtol=1e-5, atol=1e-6)
        # the batch size changes nothing but float32 rounding (XLA's blocking of the matmuls)
        np.testing.assert_allclose(small[name], big[name], rtol=1e-5, atol=1e-6)
        assert small[name].shape == (7, 40) and np.all(np.isnan(small[name][~real]))
    with pytest.raises(ValueError, match=r"obs_seq must have shape \(E, T, 5, 4\)"):
        pipeline.score_trajectories(scorer, list(fns), seq[:, :, 0])


# --------------------------------------------------------------------------- guarded rows


def direct_outcome(scores, crashed, rho, statistic=None, ref=None):
    """Episode by episode, in plain Python: the first step above ρ, stopped, crashed with the
    guard (crashed unguarded and no alarm up to its last step), flagged steps. With
    ``statistic``, the CUSUM of the normal scores of each step's mid-rank among the clean
    reference steps ``ref``."""
    first, flagged = [], 0
    for e in range(len(scores)):
        s = scores[e][~np.isnan(scores[e])]
        if statistic is not None:  # the CUSUM recursion, step by step
            acc, out = 0.0, []
            k = statistic["drift"]
            assert statistic["standardization"] == "ranks" and statistic["n"] == len(ref)
            for x in s:
                if x > ref.max():  # beyond every clean step: the top rank + σ units
                    z = NormalDist().inv_cdf((len(ref) + 0.5) / (len(ref) + 1)) + (
                        x - ref.max()) / ref.std(ddof=1)
                else:
                    z = NormalDist().inv_cdf(
                        (np.sum(ref < x) + np.sum(ref == x) / 2 + 0.5) / (len(ref) + 1))
                acc = max(0.0, acc + z - k)
                out.append(acc)
            s = np.array(out)
        hits = [t for t, x in enumerate(s) if x > rho]
        first.append(hits[0] if hits else -1)
        flagged += len(hits)
    first = np.array(first)
    stopped = first >= 0
    return {"stop_rate": stopped.mean(), "crash_rate": (crashed & ~stopped).mean(),
            "flagged_frac": flagged / np.sum(~np.isnan(scores)),
            "mean_steps_to_alarm": (first[stopped] + 1).mean() if stopped.any() else None}


def test_sequential_modes_name_their_standardisation():
    """``cusum`` and ``window_mean`` standardise by the ranks of every STANDARDIZE_EVERY-th
    calibration drive, the ``*_moments`` modes by their μ and σ; each row is named by its mode."""
    calib, _ = trajectories(np.random.default_rng(3), 120)
    modes = ("cusum", "window_mean", "cusum_moments", "window_mean_moments")
    rules, skipped = operating.guard_rules(calib, modes, (), (0.1,))
    assert not skipped and [r.rule for r in rules] == list(modes)
    ref = calib[::pipeline.STANDARDIZE_EVERY]
    ref = ref[~np.isnan(ref)]
    for r in rules:
        p = r.params
        if r.rule.endswith("_moments"):
            assert p["standardization"] == "moments"
            assert (p["mu"], p["sigma"]) == pytest.approx((ref.mean(), ref.std(ddof=1)))
        else:
            assert p["standardization"] == "ranks" and p["n"] == ref.size
            assert p["max"] == ref.max()


def test_guarded_rows_equal_a_direct_computation():
    rng = np.random.default_rng(1)
    calib, _ = trajectories(rng, 300)
    clean, clean_crashed = trajectories(rng, 200)
    speed, speed_crashed = trajectories(rng, 150, shift=1.5, p_crash=0.9)
    cells = [("none", 0.0), ("speed", 0.0), ("speed", 1.0)]
    crashed = {("none", 0.0): clean_crashed, ("speed", 1.0): speed_crashed}
    scores = {("none", 0.0): clean, ("speed", 1.0): speed}
    rules, skipped = operating.guard_rules(calib, ("per_step", "per_episode", "cusum"),
                                           (0.001, 0.01, 0.1), (0.01, 0.05, 0.1))
    # 300 drives of ~34 steps: too few steps for a per-step 0.1 %, enough for the rest
    assert [(s["calibration"], s["target"]) for s in skipped] == [("per_step", 0.001)]
    assert "needs at least 10/fpr = 10000" in skipped[0]["reason"]
    assert [(r.rule, r.target) for r in rules] == [
        ("per_step", 0.01), ("per_step", 0.1), ("per_episode", 0.01), ("per_episode", 0.05),
        ("per_episode", 0.1), ("cusum", 0.01), ("cusum", 0.05), ("cusum", 0.1)]
    rows = operating.guarded_rows("D", rules, cells, crashed, scores)
    assert len(rows) == len(rules) * len(cells)
    for rule in rules:
        sel = {(r["attack"], r["eps"]): r for r in rows if r["calibration"] == rule.rule
               and r["target"] == rule.target}
        stat = rule.params if rule.rule == "cusum" else None
        # the sequential rule's reference: every STANDARDIZE_EVERY-th calibration drive
        ref = calib[::pipeline.STANDARDIZE_EVERY]
        ref = ref[~np.isnan(ref)]
        clean_direct = direct_outcome(clean, clean_crashed, rule.threshold, stat, ref)
        for (attack, eps), r in sel.items():
            key = ("none", 0.0) if eps == 0 else (attack, eps)
            want = direct_outcome(scores[key], crashed[key], rule.threshold, stat, ref)
            for k, v in want.items():
                assert r[k] == pytest.approx(v), (rule, attack, eps, k)
            assert r["crash_rate_unguarded"] == pytest.approx(crashed[key].mean())
            assert r["episodes"] == len(scores[key])
            assert r["same_as"] == ("none" if (attack, eps) == ("speed", 0.0) else None)
            # the rule's cost is measured on the evaluated clean drives
            assert r["clean_stop_rate"] == pytest.approx(clean_direct["stop_rate"])
            k_stop = round(clean_direct["stop_rate"] * 200)
            assert r["clean_stop_ci95"] == list(metrics.wilson_interval(k_stop, 200))
            assert r["realised_step_fpr"] == pytest.approx(clean_direct["flagged_frac"])
            assert r["test_episodes"] == 200
            assert r["fpr"] == (rule.target if rule.rule == "per_step" else None)
            steps = np.sum(~np.isnan(clean))
            assert r["test_steps"] == steps
            assert r["nominal_step_ci95"] == (list(metrics.wilson_interval(
                rule.target * steps, steps)) if rule.rule == "per_step" else None)
            assert r["calibration_samples"] == (np.sum(~np.isnan(calib)) if rule.rule ==
                                                "per_step" else 300 if rule.rule ==
                                                "per_episode" else 225)
    # a higher target stops at least as many drives, in every cell
    for r in rows:
        assert all(q["stop_rate"] >= r["stop_rate"] for q in rows
                   if q["calibration"] == r["calibration"] and q["target"] > r["target"]
                   and (q["attack"], q["eps"]) == (r["attack"], r["eps"]))


def test_realised_rate_is_measured_on_evaluated_drives_only():
    """The calibration drives realise their nominal rate by construction; the row reports the
    evaluated drives' rate, and refuses to be handed the calibration drives as 'clean'."""
    rng = np.random.default_rng(2)
    calib, _ = trajectories(rng, 400)
    clean, _ = trajectories(rng, 300, shift=0.5)  # the evaluated drives score higher
    (rule,), _ = operating.guard_rules(calib, ("per_step",), (0.05,), ())
    cost = operating.rule_cost(rule, clean)
    assert cost["realised_step_fpr"] == pytest.approx(np.mean(clean[~np.isnan(clean)]
                                                              > rule.threshold))
    on_calib = np.mean(calib[~np.isnan(calib)] > rule.threshold)
    assert on_calib == pytest.approx(0.05, abs=0.003) and cost["realised_step_fpr"] > 0.1
    with pytest.raises(ValueError, match="evaluated episodes only"):
        operating.rule_cost(rule, np.concatenate([clean, calib[:5]]))


def test_a_saturated_score_is_flagged():
    """A score with a ceiling that many clean drives reach (an RBF OCSVM far from its training
    data) puts the conformal ρ at the ceiling: the guard can stop nothing, and the row says
    why."""
    rng = np.random.default_rng(4)
    calib, _ = trajectories(rng, 200)
    clean, clean_crashed = trajectories(rng, 100)
    attacked, attacked_crashed = trajectories(rng, 100, shift=3.0, p_crash=0.9)

    def cap(s):  # a ceiling that more than 5 % of the clean drives reach
        return np.minimum(s, 1.5)

    cells = [("none", 0.0), ("speed", 3.0)]
    crashed = {("none", 0.0): clean_crashed, ("speed", 3.0): attacked_crashed}
    for f, at_ceiling in ((lambda s: s, False), (cap, True)):
        scores = {"calibration": f(calib), ("none", 0.0): f(clean), ("speed", 3.0): f(attacked)}
        rules, _ = operating.guard_rules(scores["calibration"], ("per_episode",), (), (0.05,))
        rows = operating.guarded_rows("D", rules, cells, crashed, scores)
        assert all(r["rho_at_ceiling"] is at_ceiling for r in rows)
        hit = next(r for r in rows if r["attack"] == "speed")
        assert (hit["stop_rate"] == 0) is at_ceiling


# --------------------------------------------------------------------------- breaking point


def crash_rows(rates, n=100):
    rows = [{"attack": "none", "eps": 0.0, "rate": 0.05, "episodes": n,
             "ci95": list(metrics.wilson_interval(5, n))}]
    for attack, by_eps in rates.items():
        for e, p in by_eps.items():
            k = round(p * n)
            rows.append({"attack": attack, "eps": e, "rate": k / n, "episodes": n,
                         "ci95": list(metrics.wilson_interval(k, n))})
    return rows


def test_breaking_point_is_the_smallest_budget_over_half():
    grid = (0.0, 0.01, 0.02, 0.05, 0.1, 3.0)
    rates = {"speed": dict(zip(grid, (0.05, 0.2, 0.5, 0.99, 1.0, 1.0))),  # 0.5 is not over
             "lane_change": dict(zip(grid, (0.05, 0.1, 0.3, 0.7, 0.6, 0.98))),
             "brake": dict(zip(grid, (0.05, 0.04, 0.1, 0.2, 0.3, 0.45)))}
    rows = crash_rows(rates)
    extra = crash_rows({"lane_change": {0.1: 0.6}})[1:]
    for attack, by_eps in rates.items():  # an independent reading of the same rows
        over = [e for e in grid if by_eps[e] > 0.5]
        got = operating.breaking_point(attack, rows, extra, [], [])["eps50"]
        assert got == (min(over) if over else None)
    # both 2·ε50 are in the grid: nothing more to run
    assert operating.extra_budgets(rows, list(rates), grid) == []
    det = [{"detector": "KNN", "attack": a, "eps": e, "auc": 0.5 + e, "tpr_at_fpr": {"0.01": e}}
           for a in rates for e in grid[1:]]
    bp = operating.breaking_point("speed", rows, extra, det, [])
    assert (bp["eps50"], bp["eps50_x2"], bp["x2_in_grid"]) == (0.05, 0.1, True)
    assert bp["crash_rate"] == 0.99 and bp["crash_rate_x2"] == 1.0 and bp["note"] is None
    assert [(d["eps"], d["auc"]) for d in bp["detection"]] == [(0.05, 0.55), (0.1, 0.6)]
    none = operating.breaking_point("brake", rows, extra, det, [])
    assert none["eps50"] is None and none["eps50_x2"] is None
    assert "no budget of the grid crashes more than 50 %" in none["note"] and "3" in none["note"]


def test_breaking_point_runs_twice_eps50_when_the_grid_lacks_it():
    grid = (0.0, 0.02, 0.1, 3.0)
    rows = crash_rows({"speed": {0.02: 0.55, 0.1: 1.0, 3.0: 1.0},
                       "lane_change": {0.02: 0.2, 0.1: 0.9, 3.0: 1.0}})
    assert operating.extra_budgets(rows, ["speed", "lane_change"], grid) == [
        ("speed", 0.04), ("lane_change", 0.2)]
    extra = crash_rows({"speed": {0.04: 0.8}, "lane_change": {0.2: 0.95}})[1:]
    bp = operating.breaking_point("speed", rows, extra, [], [])
    assert (bp["eps50"], bp["eps50_x2"], bp["x2_in_grid"]) == (0.02, 0.04, False)
    assert bp["crash_rate_x2"] == 0.8 and bp["ci95_x2"] == extra[0]["ci95"]


# --------------------------------------------------------------------------- operating curves


def test_operating_curves_pool_the_attacks():
    rng = np.random.default_rng(3)
    calib, _ = trajectories(rng, 400)
    clean, _ = trajectories(rng, 300)
    cells = [("brake", 3.0), ("speed", 3.0), ("speed", 0.5)]
    scores, crashed = {}, {}
    for i, c in enumerate(cells):
        scores[c], crashed[c] = trajectories(rng, 100 + 50 * i, shift=1.0, p_crash=0.8)
    rows = operating.operating_curves("D", calib, clean, cells, crashed, scores)
    alphas = sorted({r["alpha"] for r in rows})
    assert alphas == list(operating.CURVE_ALPHAS)  # 400 drives are enough for α = 0.5 %
    for a in alphas:
        rule = calibration.per_episode(calib, a)
        sel = {(r["attack"], r["eps"]): r for r in rows if r["alpha"] == a}
        assert set(sel) == {*cells, ("all", 3.0), ("all", 0.5)}
        for c in cells:
            want = direct_outcome(scores[c], crashed[c], rule.threshold)
            assert sel[c]["crash_rate"] == pytest.approx(want["crash_rate"])
        pooled = sel[("all", 3.0)]
        n = sel[("brake", 3.0)]["episodes"] + sel[("speed", 3.0)]["episodes"]
        assert pooled["episodes"] == n == 250
        assert pooled["crash_rate"] * n == pytest.approx(
            sum(sel[c]["crash_rate"] * sel[c]["episodes"] for c in cells[:2]))
        assert sel[("all", 0.5)]["crash_rate"] == sel[("speed", 0.5)]["crash_rate"]
        assert pooled["clean_stop_rate"] == pytest.approx(direct_outcome(
            clean, np.zeros(300, bool), rule.threshold)["stop_rate"])
    # the cost rises and the crashes fall as α grows
    curve = sorted((r for r in rows if r["attack"] == "all" and r["eps"] == 3.0),
                   key=lambda r: r["alpha"])
    assert all(a["clean_stop_rate"] <= b["clean_stop_rate"] for a, b in pairwise(curve))
    assert all(a["crash_rate"] >= b["crash_rate"] for a, b in pairwise(curve))
    # too few calibration drives for the smallest α: those points are left out
    few = operating.operating_curves("D", calib[:100], clean, cells, crashed, scores)
    assert min(r["alpha"] for r in few) == 0.01


# --------------------------------------------------------------------------- the closed loop


@pytest.mark.slow
def test_closed_loop_guard_equals_the_shortcut_per_episode():
    """A per-episode-calibrated guard in a real closed loop (FAILSAFE ends the episode,
    rollouts.run_episodes(failsafe=True)) stops and crashes exactly the episodes the shortcut
    derives from the recorded, offline-scored unguarded trajectories."""
    # an untrained agent crashes often, so every kind of episode occurs (see the asserts)
    pol = Policy(init_params(jax.random.PRNGKey(4)))
    calib_seeds, seeds, per_slot = [50, 51, 52, 53], [7, 8, 9], 4
    calib = attacked_rollouts.run_conditions(pol, [Condition("none", 0.0)], 4 * len(calib_seeds),
                                             slots=len(calib_seeds), seed=calib_seeds[0],
                                             keep_trajectory=True, keep_hidden=True)[0]
    fitted = detectors.fit_detectors(["PCA"], calib["z_sample"], 0)
    score_fn = guard.make_score_fn(*fitted["PCA"][:2])
    scorer = pipeline.make_scorer(pol, {"PCA": score_fn})
    calib_scores = pipeline.score_trajectories(scorer, ["PCA"], calib["obs_seq"])["PCA"]
    rule = calibration.per_episode(calib_scores, 0.3)
    rec = attacked_rollouts.run_conditions(pol, [Condition("none", 0.0)], len(seeds) * per_slot,
                                           slots=len(seeds), seed=seeds[0], keep_trajectory=True)[0]
    scores = pipeline.score_trajectories(scorer, ["PCA"], rec["obs_seq"])["PCA"]
    first_alarm = calibration.first_alarm(scores, rule)
    _, shortcut = closed_loop_matches_shortcut(pol, score_fn, rule.threshold, seeds, per_slot,
                                               rec, first_alarm)
    stopped, crashed = shortcut["stopped"], rec["crashed"]
    assert np.any(stopped & (first_alarm > 0)) and np.any(stopped & crashed)
    assert np.any(~stopped & crashed) and np.any(~stopped & ~crashed)
