"""Operating points of the sweep: where the agent breaks, and what a guard costs and buys there.

The rollouts record what the agent received (``obs_seq (E, 40, 5, 4)``, NaN after each episode's
end); detectors and guards are offline analysis of those trajectories (``docs/protocol.md``, 'The
guard shortcut': a guarded episode is the unguarded one cut at its first alarm). This module turns
them into the sweep's operating points:

* :func:`guard_rules`: each guard's thresholds, calibrated on held-out clean calibration drives
  (their every real step scored by :func:`jaxguard.studies.pipeline.score_trajectories`, each
  rule set by :func:`jaxguard.calibration.calibrator`): ``per_step`` at per-step rates,
  ``per_episode`` (split-conformal on the drives' maxima) and a sequential statistic at chances
  α of stopping a clean drive;
* :func:`guarded_rows`: for every rule and every cell (the clean agent, each attack × ε), the crash
  rate with the guard, its stop rate, steps to the first alarm, the flagged share of steps, and its
  cost measured on the EVALUATED clean drives (never the calibration ones): the realised per-step
  false-alarm rate and the clean stop rate with its interval;
* :func:`breaking_point`: per attack, ε50 (:func:`jaxguard.metrics.eps50`: the
  smallest budget of the grid whose crash rate exceeds 50 %), and 2·ε50;
* :func:`operating_curves`: per detector, the clean stop rate against the crash rate with the guard
  as the per-episode α sweeps (:data:`CURVE_ALPHAS`), pooled over the attacks and per attack.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from jaxguard import calibration, guard, metrics

CURVE_ALPHAS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)
"""The per-episode α values of the operating curves: 0.5 % to 50 % of clean drives stopped
(the guard's α values among them)."""

Cell = tuple[str, float]  # (attack, eps); ("none", 0.0) is the clean agent


# --------------------------------------------------------------------------- calibration


def guard_rules(calib_scores: np.ndarray, calibrations: Sequence[str],
                fprs: Sequence[float], alphas: Sequence[float]
                ) -> tuple[list[calibration.Calibration], list[dict]]:
    """Every calibrated rule of one guard detector from its clean calibration trajectories
    ``calib_scores (E, T)``: ``per_step`` at each per-step rate of ``fprs``, ``per_episode`` and
    the sequential statistics of ``calibrations`` at each α of ``alphas``. Returns ``(rules,
    skipped)``: a rule whose calibration set is too small for its rate (``per_step`` needs
    10/fpr steps, ``per_episode`` (1 − α)/α drives) is left out, with the reason in ``skipped``
    (``{calibration, target, reason}``), rather than reported at a rate it cannot have."""
    # every rule's calibrator first (a sequential statistic standardised once per mode), so
    # that an unknown mode is refused before any rule is set
    at = {mode: calibration.calibrator(calib_scores, mode) for mode in calibrations}
    todo = [(mode, t, at[mode]) for mode in calibrations
            for t in (fprs if mode == "per_step" else alphas)]
    rules, skipped = [], []
    for mode, target, calibrate in todo:
        try:
            rules.append(calibrate(target))
        except ValueError as e:
            skipped.append({"calibration": mode, "target": float(target), "reason": str(e)})
    return rules, skipped


def _alarms(scores: np.ndarray, rule: calibration.Calibration) -> tuple[np.ndarray, np.ndarray]:
    """``(first_alarm (E,), flagged (E,))`` of a rule on unguarded trajectories."""
    a = calibration.alarms(scores, rule)
    return np.where(a.any(1), a.argmax(1), -1).astype(np.int64), a.sum(1).astype(np.int64)


def _rate(k: int, n: int) -> tuple[float, list[float]]:
    return k / n, list(metrics.wilson_interval(k, n))


def guard_outcome(crashed: np.ndarray, scores: np.ndarray,
                  rule: calibration.Calibration) -> dict:
    """The guard's outcome on one cell's unguarded episodes (``crashed (E,)``, ``scores (E,
    T)``): crash rate with the guard, stop rate (each with its Wilson interval), the mean number
    of steps up to and including the first alarm (None without one) and the share of steps an
    alarm was raised on (of the unguarded episodes, after the first alarm too)."""
    fa, fl = _alarms(scores, rule)
    return {**guard.guarded_summary(crashed, fa),
            "flagged_frac": float(fl.sum() / np.sum(~np.isnan(scores)))}


def rule_cost(rule: calibration.Calibration, clean_scores: np.ndarray,
              calib_scores: np.ndarray | None = None) -> dict:
    """What a rule costs on the EVALUATED clean drives ``clean_scores (E, T)`` (held out from the
    detector's training and from the calibration: ``calibration.realised_step_fpr`` refuses the
    calibration drives): the realised per-step false-alarm rate (and, for a per-step rule, the
    binomial 95 % interval of its nominal rate on ``test_steps`` steps) and the clean stop rate
    with its Wilson interval, plus the rule's identity (``calibration``, ``target``, ``fpr``: the
    per-step rate, None for the per-episode modes, ``rho``, ``params``, ``calibration_samples``:
    steps for ``per_step``, drives otherwise). With the rule's ``calib_scores (E, T)``,
    ``rho_at_ceiling`` says whether ρ is the highest value any calibration drive reached: a
    detector whose score saturates (an RBF OCSVM far from its training data) ties many clean
    drives at its ceiling, the conformal rank lands there, and since an alarm is strict
    (score > ρ) the guard can then stop nothing."""
    fa, _ = _alarms(clean_scores, rule)
    stop, stop_ci = calibration.clean_stop_rate(fa)
    per_step = rule.rule == "per_step"
    steps = int(np.sum(~np.isnan(clean_scores)))
    return {"calibration": rule.rule, "target": rule.target,
            "fpr": rule.target if per_step else None,
            "rho": rule.threshold, "params": rule.params,
            "realised_step_fpr": calibration.realised_step_fpr(clean_scores, rule),
            # where a per-step rate's realised value should fall on this many evaluated steps
            # if they were independent (they are not: steps of a drive are correlated)
            "nominal_step_ci95": (list(metrics.wilson_interval(rule.target * steps, steps))
                                  if per_step else None),
            # and where it would fall on other calibration and evaluation drives (a bootstrap
            # over drives: ρ's own sampling error and the correlation within drives included)
            "realised_step_fpr_ci95": (list(calibration.realised_step_fpr_interval(
                calib_scores, clean_scores, rule.target))
                if per_step and calib_scores is not None else None),
            "clean_stop_rate": stop, "clean_stop_ci95": list(stop_ci),
            "calibration_samples": rule.samples, "test_episodes": len(fa), "test_steps": steps,
            "rho_at_ceiling": None if calib_scores is None else _at_ceiling(rule, calib_scores)}


def _at_ceiling(rule: calibration.Calibration, calib_scores: np.ndarray) -> bool:
    x = calib_scores if rule.statistic is None else rule.statistic.trajectory(calib_scores)
    return bool(rule.threshold >= np.nanmax(x))


def guarded_rows(detector: str, rules: Sequence[calibration.Calibration],
                 cells: Sequence[Cell], crashed: Mapping[Cell, np.ndarray],
                 scores: Mapping[Cell, np.ndarray]) -> list[dict]:
    """One results.json ``guarded`` row per rule × cell for one guard ``detector``: the cell's
    outcome (:func:`guard_outcome`) and the rule's clean cost (:func:`rule_cost`). ``cells``
    lists ``("none", 0.0)`` first; a cell ``(attack, 0.0)`` is the clean agent's episodes
    (``same_as: "none"``). ``crashed`` and ``scores`` are keyed by ``(attack, eps)`` with the
    clean agent under ``("none", 0.0)``, and the calibration drives under ``"calibration"`` if
    given (for ``rho_at_ceiling``)."""
    rows = []
    for rule in rules:
        cost = rule_cost(rule, scores[("none", 0.0)], scores.get("calibration"))
        for attack, eps in cells:
            key = ("none", 0.0) if eps == 0 else (attack, eps)
            rows.append({"detector": detector, **cost, "attack": attack, "eps": float(eps),
                         **guard_outcome(crashed[key], scores[key], rule),
                         "same_as": "none" if (eps == 0 and attack != "none") else None})
    return rows


# --------------------------------------------------------------------------- breaking point


def _eps50(crash_rows: Sequence[dict], attack: str) -> tuple[metrics.Eps50, list[dict]]:
    """ε50 of ``attack`` on its crash rows (the ε = 0 cell included: a policy that crashes
    clean breaks at 0), and those rows."""
    rows = [r for r in crash_rows if r["attack"] == attack]
    return metrics.eps50([(r["eps"], r["rate"]) for r in rows],
                          over="crashes more than 50 % of drives"), rows


def in_grid(eps: float, grid: Sequence[float]) -> bool:
    return any(math.isclose(eps, float(e), rel_tol=1e-9, abs_tol=1e-12) for e in grid)


def extra_budgets(crash_rows: Sequence[dict], attacks: Sequence[str],
                  grid: Sequence[float]) -> list[tuple[str, float]]:
    """``(attack, 2·ε50)`` for each attack whose 2·ε50 is not a budget of the grid: the
    conditions the breaking-point stage runs."""
    out = []
    for a in attacks:
        e50, _ = _eps50(crash_rows, a)
        if e50.eps is not None and not in_grid(2 * e50.eps, grid):
            out.append((a, 2 * e50.eps))
    return out


def breaking_point(attack: str, crash_rows: Sequence[dict], extra_rows: Sequence[dict],
                   detection_rows: Sequence[dict], guard_rows: Sequence[dict]) -> dict:
    """The results.json ``breaking_point`` entry of one attack: ε50 with its crash rate and
    Wilson interval, 2·ε50 with its own (``x2_in_grid``: whether the grid holds it, else the
    breaking-point stage ran it, ``extra_rows``), and at both budgets every detector's AUC and
    TPR (``detection``) and each guard's crash rate, stop rate and clean cost (``guarded``).
    Without a budget that crashes more than half the drives, ``eps50`` is None and ``note``
    says so."""
    found, rows = _eps50(crash_rows, attack)
    if found.eps is None:
        return {"attack": attack, "eps50": None, "crash_rate": None, "ci95": None,
                "episodes": None, "eps50_x2": None, "crash_rate_x2": None, "ci95_x2": None,
                "x2_in_grid": None, "detection": [], "guarded": [], "note": found.note}
    row = rows[found.index]
    e50, e2 = row["eps"], 2 * row["eps"]
    grid = [r["eps"] for r in crash_rows if r["attack"] == attack]
    x2 = next(r for r in (*crash_rows, *extra_rows)
              if r["attack"] == attack and math.isclose(r["eps"], e2, abs_tol=1e-12))

    def at(rows):
        return [r for r in rows if r["attack"] == attack
                and any(math.isclose(r["eps"], e, abs_tol=1e-12) for e in (e50, e2))]

    keep_det = ("detector", "eps", "auc", "tpr_at_fpr")
    keep_guard = ("detector", "calibration", "target", "fpr", "eps", "crash_rate",
                  "crash_rate_ci95", "crash_rate_unguarded", "stop_rate", "stop_rate_ci95",
                  "mean_steps_to_alarm", "realised_step_fpr", "clean_stop_rate",
                  "clean_stop_ci95")
    return {"attack": attack, "eps50": e50, "crash_rate": row["rate"], "ci95": row["ci95"],
            "episodes": row["episodes"], "eps50_x2": e2, "crash_rate_x2": x2["rate"],
            "ci95_x2": x2["ci95"], "x2_in_grid": in_grid(e2, grid),
            "detection": [{k: r[k] for k in keep_det} for r in at(detection_rows)],
            "guarded": [{k: r[k] for k in keep_guard} for r in at(guard_rows)],
            # a policy that crashes clean (say, in a scenario it was not trained for) needs no
            # attack: say so rather than let ε50 = 0 read as an infinitely weak point
            "note": None if e50 > 0 else (
                f"the clean agent already crashes in {100 * row['rate']:.1f} % of drives: no "
                "attack is needed")}


# --------------------------------------------------------------------------- operating curves


def operating_curves(detector: str, calib_scores: np.ndarray, clean_scores: np.ndarray,
                     cells: Sequence[Cell], crashed: Mapping[Cell, np.ndarray],
                     scores: Mapping[Cell, np.ndarray],
                     alphas: Sequence[float] = CURVE_ALPHAS) -> list[dict]:
    """The operating curve of one detector: for each per-episode α (its ρ set on the clean
    calibration drives), the clean stop rate on the evaluated clean drives (x) and, at each
    attacked cell of ``cells``, the crash rate with the guard (y), per attack and pooled over
    the attacks of each ε (``attack: "all"``). An α the calibration set is too small for is
    left out. Rows: ``detector, alpha, rho, clean_stop_rate, clean_stop_ci95, attack, eps,
    episodes, crash_rate, crash_rate_ci95, crash_rate_unguarded, stop_rate``."""
    rows = []
    for a in alphas:
        try:
            rule = calibration.calibrate(calib_scores, "per_episode", a)
        except ValueError:
            continue
        fa_clean, _ = _alarms(clean_scores, rule)
        stop, stop_ci = calibration.clean_stop_rate(fa_clean)
        head = {"detector": detector, "alpha": float(a), "rho": rule.threshold,
                "clean_stop_rate": stop, "clean_stop_ci95": list(stop_ci)}
        by_eps: dict[float, list[np.ndarray]] = {}
        for cell in cells:
            fa, _ = _alarms(scores[cell], rule)
            g = guard.guarded_outcomes(crashed[cell], fa)
            by_eps.setdefault(cell[1], []).append(np.stack([g["crashed"], g["stopped"],
                                                             np.asarray(crashed[cell], bool)]))
            rows.append(_curve_row(head, cell[0], cell[1], g["crashed"], g["stopped"],
                                   crashed[cell]))
        for e, parts in by_eps.items():
            c, s, u = np.concatenate(parts, axis=1)
            rows.append(_curve_row(head, "all", e, c, s, u))
    return rows


def _curve_row(head: dict, attack: str, eps: float, crashed, stopped, unguarded) -> dict:
    n = len(crashed)
    rate, ci = _rate(int(np.sum(crashed)), n)
    return {**head, "attack": attack, "eps": float(eps), "episodes": n, "crash_rate": rate,
            "crash_rate_ci95": ci, "crash_rate_unguarded": float(np.mean(unguarded)),
            "stop_rate": float(np.mean(stopped))}
