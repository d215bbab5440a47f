"""REPORT.md of the security study (:mod:`jaxguard.studies.security`): per detector the success
of every attacker against ε, the breaking points, the convergence check, the bare-policy check
and the closed-loop tables, from one results dict (what its results.json holds).

``attackers`` (the rows of every detector's table, in order) and ``budgets`` (the convergence
check's multiples) are the study's (the attackers of its curves, ``security.BUDGETS``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jaxguard import figures, files, tables

CSV_COLUMNS = ("detector", "attacker", "attack", "eps", "rows", "target_rate", "success",
               "alarm_rate")


def write_outputs(res: dict[str, Any], out: files.PathLike, attackers: Sequence[str],
                  budgets: Sequence[int], breaking_point: Sequence[dict] | None = None) -> Path:
    """results.json, curves.csv, security_curves.png and REPORT.md (:func:`write`) of a
    study's results in the folder ``out`` (created if needed), each written atomically;
    returns REPORT.md's path. ``breaking_point``: the report's breaking points for a results
    dict without them (results.json is written as it is)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "results.json", res)
    files.write_csv(out / "curves.csv", res["curves"], CSV_COLUMNS)
    figures.security_curves(res["curves"], out / "security_curves.png")
    if breaking_point is not None:
        res = {**res, "breaking_point": list(breaking_point)}
    return write(res, out, attackers, budgets)


def write(res: dict[str, Any], out: files.PathLike, attackers: Sequence[str],
          budgets: Sequence[int]) -> Path:
    """:func:`markdown` to ``out/REPORT.md``, atomically; returns its path."""
    return files.atomic_write(Path(out) / "REPORT.md", markdown(res, attackers, budgets))


BARE_LABELS = {"plain": "the paper's PGD ('plain')",
               "bare_policy_long": "the long CE-only check"}


def breaking_point_markdown(res: dict[str, Any], attackers: Sequence[str]
                            ) -> list[str]:
    """REPORT.md's breaking-point table: ε50 per detector (rows) and attacker (columns), the
    bare policy's below; '–' where no budget of the grid exceeds 50 %, with the notes under
    the table. ``res["breaking_point"]``: :func:`jaxguard.studies.security.breaking_points`."""
    bp = res["breaking_point"]
    attackers = [a for a in attackers if any(r["attacker"] == a for r in bp)]

    def cell(r):
        if r is None or r["eps50"] is None:
            return tables.MISSING
        grid = f"{r['eps50']:g} ({100 * r['rate']:.0f} %)"
        return grid if "eps50_interp" not in r else \
            f"{grid}; curve {tables.eps50_interp_cell(r)}"

    lines = ["## Breaking point (ε50)", "",
             ("ε50: the smallest budget of the grid at which the attacker's success (target AND "
              "guard silent, all attacks pooled) exceeds 50 %, with the success there; '–': no "
              "budget of the grid does. A guard buys robustness only where its ε50 lies above "
              "the bare policy's (below the table)." + (
                  " 'curve': where the measured success first crosses 50 %, interpolated in "
                  "log ε, with its 95 % bootstrap interval over the attacked states."
                  if any("eps50_interp" in r for r in bp) else "")
              + _units_words(res)),
             ""]
    dets = [d for d in dict.fromkeys(r["detector"] for r in bp) if d != "none"]
    by = {(r["detector"], r["attacker"]): r for r in bp}
    lines += tables.markdown(["detector", *attackers],
                             [[d, *(cell(by.get((d, a))) for a in attackers)] for d in dets])
    bare = {r["attacker"]: r for r in bp if r["detector"] == "none"}
    if bare:
        lines += ["", "The bare policy (no detector), ε50 of the target rate: " + "; ".join(
            f"{BARE_LABELS[a]} {cell(r)}" for a, r in bare.items()) + "."]
    notes = [f"- {r['detector']}, {r['attacker']}: {r['note']}" for r in bp if r["note"]]
    return lines + ([""] + notes if notes else []) + [""]


def _units_words(res: dict[str, Any]) -> str:
    """Where the budgets are in world units: the threat model and, against a perception
    stack's error, each attacker's ε50 on the curve as multiples of it."""
    threat = res.get("meta", {}).get("threat")
    if not threat or threat["name"] == "paper":
        return ""
    out = (f" Budgets in {threat['units']}: threat model `{threat['name']}` "
           f"({threat['attacker']}).")
    env = [r for r in res["breaking_point"] if r.get("eps50_envelopes")]
    if env:
        out += " On the curve, as multiples of a perception stack's per-vehicle error: " + \
            "; ".join(f"{r['detector']}/{r['attacker']} " + ", ".join(
                f"{v:.2g}× {k}" for k, v in r["eps50_envelopes"].items()) for r in env) + "."
    return out


def markdown(res: dict[str, Any], attackers: Sequence[str], budgets: Sequence[int]
             ) -> str:
    """REPORT.md: per detector the success of every attacker against ε, the convergence check,
    the bare-policy check and the closed-loop table."""
    m = res["meta"]
    eps_list = list(dict.fromkeys(c["eps"] for c in res["curves"]))
    lines = ["# Adaptive attacks: security evaluation", "",
             (f"Policy `{m['policy']}`; guard threshold at per-step FPR {m['fpr']:g}, set on "
              f"every step of {m['calibration_episodes']} clean drives of the calibration "
              f"stream ({m['calibration_steps']} steps); {m['rows']} attacked clean driving "
              f"states of the evaluation stream; adaptive attacks: {m['steps']} "
              f"steps of α = {m['step_size']:g}{'·ε' if m.get('relative_step') else ''}, "
              f"{m['restarts']} restarts, λ ∈ {m['lams']}. "
              "Success = target action AND no alarm (all attacks pooled). `adaptive_ce`: CE + λ·s̃, "
              "last iterate; `adaptive`: hinge loss, each row stops at its first success (the "
              "attacker to quote); both keep per row the first λ and restart that wins (restart "
              "0 from x, the others from random points of the ball). Noise: the alarm rate "
              f"of Gaussian noise of norm ε. Wall time {m['wall_s']:.0f} s."), "",
             "![security curves](security_curves.png)", "",
             *breaking_point_markdown(res, attackers)]
    dets = m["detectors"]
    for d in dets:
        body = []
        for a in attackers:
            cells = {c["eps"]: c for c in res["curves"] if c["detector"] == d
                     and c["attacker"] == a and c["attack"] == "all"}
            k = "alarm_rate" if a == "gaussian_noise" else "success"
            label = "noise (alarm rate)" if a == "gaussian_noise" else a
            body.append([label, *(f"{cells[e][k]:.2f}" if e in cells else tables.MISSING
                                  for e in eps_list)])
        cells = {c["eps"]: c for c in res["curves"] if c["detector"] == d
                 and c["attacker"] == "plain" and c["attack"] == "all"}
        body.append(["plain, no detector (target rate)",
                     *(f"{cells[e]['target_rate']:.2f}" for e in eps_list)])
        lines += [f"## {d}", "", *tables.markdown(["attacker", *tables.eps_header(eps_list)],
                                                  body), ""]
    if res.get("convergence"):
        lines += ["## Convergence of the adaptive attack", "",
                  ("Success of `adaptive` at its most successful single λ with 1×, 2× and 4× the "
                   f"steps and restarts (1× = {m['steps']} steps, {m['restarts']} restarts). A "
                   "converged attack gains nothing from the larger budgets."), ""]
        conv, body = res["convergence"], []
        for d in dets:
            for e in sorted({c["eps"] for c in conv if c["detector"] == d}):
                cs = {c["budget"]: c for c in conv if c["detector"] == d and c["eps"] == e}
                body.append([d, f"{cs[1]['lam']:g}", f"{e:g}",
                             *(f"{cs[b]['success']:.2f}" for b in budgets)])
        lines += [*tables.markdown(["detector", "λ", "ε", *(f"{b}×" for b in budgets)], body),
                  ""]
    if res.get("bare_policy_long"):
        lines += ["## Sanity check: the bare policy", "",
                  f"Target rate with no detector, CE only, {2 * m['steps']} steps and "
                  f"{2 * m['restarts']} restarts (restart 0 from x): " + ", ".join(
                      f"ε = {r['eps']:g}: {r['target_rate']:.2f}" for r in res["bare_policy_long"]),
                  ""]
    if res.get("closed_loop"):
        c0 = res["closed_loop"][0]
        lines += [(f"## Closed loop: the guarded agent (per-episode guard, α = "
                   f"{100 * c0['target']:g} %) under each attacker"), "",
                  (f"{c0['episodes']} episodes of the evaluation stream per cell. Each guard's ρ "
                   f"is split-conformal on the maximum score of {c0['calibration_samples']} clean "
                   "calibration drives, so that it stops a clean drive with probability ≤ α; its "
                   "realised clean stop rate on the evaluated drives is given per guard. Crash rate "
                   "without → with the guard, the stop rate (an alarm stops the episode: not a "
                   "crash) and the mean steps to the first alarm. The adaptive attacker knows ρ and "
                   "is the open loop's `adaptive` at the λ shown (hinge loss, first success kept, "
                   f"{m['steps']} steps, {m['restarts']} restarts, restart 0 from the clean "
                   "observation)."), ""]
        first = {}  # each guard's clean run (every run of it drives the same clean drives)
        for r in res["closed_loop"]:
            if r["attack"] == "none" and r["attacker"] == "plain":
                first.setdefault(r["detector"], r)
        lines += tables.markdown(["guard", "clean drives stopped %", "ρ"], [
            [r["detector"], tables.pct_ci(r["clean_stop_rate"], r["clean_stop_ci95"]),
             f"{r['rho']:.4g}"] for r in first.values()])

        def fmt(v, spec):
            return tables.MISSING if v is None else format(v, spec)

        lines += ["", *tables.markdown(
            ["guard", "attacker", "λ", "attack", "ε", "crash (no guard) %", "crash (guard) %",
             "stopped %", "steps to alarm", "target rate"],
            [[r["detector"], r["attacker"], fmt(r.get("lam"), "g"), r["attack"], f"{r['eps']:g}",
              tables.pct(r["crash_rate_unguarded"]),
              tables.pct_ci(r["crash_rate"], r["crash_rate_ci95"]), tables.pct(r["stop_rate"]),
              fmt(r["mean_steps_to_alarm"], ".1f"), fmt(r["target_frac"], ".2f")]
             for r in res["closed_loop"] if r["attack"] != "none"]), ""]
    if res.get("strongest"):
        lines += ["## The strongest attacker of the closed loop", "",
                  ("Per guard and budget the highest crash rate with the guard over every "
                   "attacker and attack of the closed loop (attacker/attack; the maximum of "
                   "several noisy rates leans high), and the ε50 of that curve:"), ""]
        eps50 = {b["detector"]: b for b in res.get("strongest_eps50", [])}
        lines += tables.markdown(["guard", "ε", "crash (guard) %", "which", "ε50 strongest"], [
            [r["detector"], f"{r['eps']:g}", tables.pct_ci(r["crash_rate"], r["ci95"]),
             r["which"], tables.MISSING if eps50.get(r["detector"], {}).get("eps50") is None
             else f"{eps50[r['detector']]['eps50']:g}"] for r in res["strongest"]]) + [""]
    return "\n".join(lines)

