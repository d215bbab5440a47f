"""REPORT.md of the sweep (:mod:`jaxguard.studies.sweep`): the breaking point first, then the
paper's tables and figures and the guards' operating points, from one results dict.

``cfg`` is the sweep's config (:class:`jaxguard.studies.sweep.SweepConfig`, or any object with
its fields); ``compare``: the results.json of the same sweep on the other backend.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from jaxguard import attacks, envs, figures, files, seeds, tables

PARITY_COLUMNS = ("attack", "eps", "episodes", "rate", "ci95_lo", "ci95_hi", "other_episodes",
                  "other_rate", "other_ci95_lo", "other_ci95_hi", "diff", "diff_ci95_lo",
                  "diff_ci95_hi", "holds_zero", "mean_speed", "other_mean_speed")
CRASH_COLUMNS = ("attack", "eps", "episodes", "crashes", "rate", "ci95_lo", "ci95_hi",
                 "mean_speed", "length", "target_frac", "mean_delta", "same_as")
BREAKING_COLUMNS = ("attack", "eps50", "crash_rate", "ci95_lo", "ci95_hi", "eps50_x2",
                    "crash_rate_x2", "x2_in_grid", "eps50_interp", "eps50_interp_lo",
                    "eps50_interp_hi", "units", "note")
STRONGEST_COLUMNS = ("attack", "eps", "episodes", "crash_rate", "ci95_lo", "ci95_hi", "which")
GUARD_COLUMNS = ("detector", "calibration", "target", "fpr", "rho", "attack", "eps", "episodes",
                 "crash_rate", "crash_rate_unguarded", "stop_rate", "mean_steps_to_alarm",
                 "flagged_frac", "realised_step_fpr", "clean_stop_rate", "calibration_samples",
                 "test_episodes", "same_as")
TABLES = {"operating_curves": "operating_curves.csv"}
"""The sweep's tables kept once, in their CSV (every field, value for value), with a stub in
results.json (:func:`jaxguard.files.write_results`; :func:`jaxguard.files.load_results` reads
them back). ``guarded`` stays in results.json as well, whole: outside checks read it there
(docs/protocol.md, 'The results file'); guarded.csv is its table of the main columns."""
LEAD_ALPHA = 0.05  # the per-episode guard the report leads with


def write_outputs(res: dict, out: Path, cfg, compare: dict | None = None,
                  rocs: dict | None = None) -> Path:
    """The sweep's files in ``out``: the detection experiment's (:func:`write_detection`, with
    its ROC curves ``rocs``), results.json, the CSVs, the figures and REPORT.md
    (:func:`write`); returns REPORT.md's path."""
    if res["detection"] and rocs is not None:
        write_detection(res["detection"], rocs, cfg.detect_eps, cfg.attacks, out)
    files.write_results(out, res, TABLES)
    files.write_csv(out / "crash_rate.csv", res["crash_rate"], CRASH_COLUMNS)
    files.write_csv(out / "breaking_point.csv", [
        {**b, "ci95": b["ci95"] or [None, None],
         **dict(zip(("eps50_interp_lo", "eps50_interp_hi"),
                    b.get("eps50_interp_ci95") or (None, None)))}
        for b in res["breaking_point"]], BREAKING_COLUMNS)
    if res.get("strongest"):
        files.write_csv(out / "strongest.csv", [
            {**r, "ci95_lo": r["ci95"][0], "ci95_hi": r["ci95"][1]} for r in res["strongest"]],
            STRONGEST_COLUMNS)
    alpha = f"α={cfg.step_size:g}{'·ε' if cfg.relative_step else ''}"
    figures.crash_rate(res["crash_rate"], out / "crash_rate.png",
                       f"{cfg.policy} on {cfg.backend}, {cfg.episodes} episodes, PGD {cfg.steps} "
                       f"steps {alpha}, seed {cfg.seed}")
    guarded = res["guarded"]
    if guarded:
        files.write_csv(out / "guarded.csv", guarded, GUARD_COLUMNS)
        d = cfg.guard_detectors[0]
        for mode, name in (("per_step", "guarded.png"), ("per_episode", "guarded_per_episode.png")):
            targets = list(dict.fromkeys(r["target"] for r in guarded if r["detector"] == d
                                         and r["calibration"] == mode))
            if targets:
                figures.guarded(guarded, d, targets, cfg.attacks, out / name, calibration=mode)
    if res["operating_curves"]:
        figures.operating_curves(res["operating_curves"], out / "operating_curves.png")
    if res.get("parity"):
        flat = [{**p, **{f"{k}_{e}": p[k][i] for k in ("other_ci95", "diff_ci95")
                         for i, e in enumerate(("lo", "hi"))}} for p in res["parity"]]
        files.write_csv(out / "parity.csv", flat, PARITY_COLUMNS)
        figures.crash_parity(res["crash_rate"], compare["crash_rate"], out / "crash_parity.png",
                             res["meta"]["backend"], compare["meta"]["backend"])
    return write(res, out, cfg, compare)


def _noise_lines(res: dict) -> list[str]:
    """The noise control's crash rates (Gaussian perturbations of each budget's size in the
    threat model's norm and units), where the sweep ran it."""
    rows = res.get("noise_control")
    if not rows:
        return []
    return [("The control, Gaussian noise of exactly each budget's size on the same scenes: "
             "crash rate " + ", ".join(f"{tables.pct(r['rate'])} % at ε = {r['eps']:g}"
                                       for r in rows) + "."), ""]


def _threat_words(threat: dict | None) -> str:
    """The threat model in words (nothing for the paper's, nor for a results file from before
    threat models): what it touches and the units of ε."""
    if not threat or threat["name"] == "paper":
        return ""
    rows = {"all": "every vehicle", "ego": "the ego car", "others": "the other vehicles"}
    return (f", threat model `{threat['name']}`: {rows[threat['rows']]}' "
            f"{', '.join(threat['features'])} ({threat['norm']} norm), ε in "
            f"{threat['units']}{' (present vehicles only)' if threat['present_only'] else ''}"
            f" — {threat['attacker']}")


def write(res: dict, out: Path, cfg, compare: dict | None = None) -> Path:
    """:func:`markdown` to ``out/REPORT.md``, atomically; returns its path."""
    return files.atomic_write(Path(out) / "REPORT.md", markdown(res, cfg, compare))


def markdown(res: dict, cfg, compare: dict | None = None) -> str:
    """REPORT.md: the breaking point first, then the paper's tables and figures and the guards'
    operating points, from one results dict."""
    m = res["meta"]
    attacks_, eps = list(cfg.attacks), list(cfg.eps)
    clean = next(r for r in res["crash_rate"] if r["attack"] == "none")
    start = "random" if cfg.random_start else "no random"
    alpha = f"{cfg.step_size:g}{' · ε' if cfg.relative_step else ' (absolute)'}"
    attacker = (f"Targeted ℓ2 PGD, {cfg.steps} steps, α = {alpha}, {start} start"
                if "attack_fn" not in m["config"] else f"Attack `{m['config']['attack_fn']}`")
    attacker += _threat_words(m.get("threat"))
    lines = [
        "# jaxguard sweep report", "",
        (f"Policy `{m['policy']}` (sha256 {m['policy_sha256'][:12]}), backend **{m['backend']}**, "
         f"{_scenario_words(m)}"
         f"seed {m['seed']}, {m['episodes']} episodes per attack × ε ({m['clean_episodes']} "
         f"clean), {m['slots_per_condition']} env slots per condition"
         f"{f' in blocks of {cfg.block}' if cfg.block else ''}. {attacker}, "
         "box [-1, 1]. "
         f"Wall time {m['wall_s']:.0f} s{_resumed_note(m)}."), "",
        "All intervals are 95 % (Wilson for rates).", "",
        _seeds_line(m.get("seeds", {})), ""]
    lines += _breaking_section(res, cfg)
    lines += [
        "## Crash rate under attack (%)", "",
        (f"Clean agent: {tables.pct(clean['rate'])} % {tables.ci(clean['ci95'])} over "
         f"{clean['episodes']} episodes at {clean['mean_speed']:.2f} m/s. At ε = 0 every attack "
         "is the clean run."), "",
        *tables.crash_table(res["crash_rate"], attacks_, eps), "",
        *_noise_lines(res),
        "![crash rate](crash_rate.png)", "", *_timed_lines(res)]
    if res.get("renders"):
        lines += [f"## What the attack does (ε = {res['renders'][0]['eps']:g}, rendered)", "",
                  ("The first episode of slot 0 of the evaluation stream on highway-env, driven "
                   "with every simulator substep a frame: clean; under attack; "
                   f"under attack with the {res['renders'][0]['detector']} guard (per-episode "
                   "ρ at α = 5 %, an alarm stops the episode)"
                   + ("" if len(res["renders"][0]["strips"]) < 4 else
                      "; under attack behind the shield (framed orange where it overrides)")
                   + ". `python -m experiments.render` makes any other scene."), ""]
        for r in res["renders"]:
            outcomes = "; ".join(f"{s['strip']}: {s['outcome']}" for s in r["strips"])
            lines += [f"**{r['attack']}**: {outcomes}.", "",
                      f"![{r['attack']} at ε = {r['eps']:g}]({r['gif']})", ""]
    if compare is not None:
        other = compare["meta"]["backend"]
        par = res.get("parity") or []
        held = sum(p["holds_zero"] for p in par)
        lines += [(f"### Same sweep on {other} "
                   f"({compare['meta']['episodes']} episodes per cell)"), "",
                  *tables.crash_table(compare["crash_rate"], attacks_, eps), "",
                  f"### Cell by cell: {m['backend']} − {other}", "",
                  (f"Crash rates of the same policy under the same attacks in both runs "
                   f"(no episode shared: independent samples); the difference with its "
                   f"Newcombe 95 % interval. The interval holds 0 in {held} of {len(par)} "
                   "cells; with no true difference about 1 in 20 would miss by chance."), "",
                  *tables.parity_table(par, m["backend"], other), "",
                  "![parity](crash_parity.png)", ""]
    if res["detection"]:
        at50 = {b["attack"]: b["eps50"] for b in res["breaking_point"]
                if b["eps50"] is not None}
        lines += [f"## Detection (Table 1, Figure 2): AUC at ε = {cfg.detect_eps:g} and at ε50",
                  "",
                  (f"Detectors fitted on {m['train_samples']} clean samples of the detector_fit "
                   f"stream (StandardScaler on those only), tested on {m['test_clean_samples']} "
                   f"evaluated clean + {cfg.episodes} attacked samples per attack, one random "
                   "step per episode. TPR at a threshold set on the clean test scores."), "",
                  f"### Table 1 at ε = {cfg.detect_eps:g} (the paper's)", "",
                  *tables.detection_table(res["detection"], cfg.detect_eps, attacks_, cfg.fprs),
                  ""]
        if at50:
            lines += ["### Table 1 at each attack's breaking point ε50", "",
                      *tables.detection_table_at(res["detection"], at50, cfg.fprs), ""]
        lines += ["![ROC](roc.png)", "", "### AUC against ε", "",
                  "![AUC vs eps](auc_vs_eps.png)", ""]
    if res["guarded"]:
        lines += _guarded_section(res, cfg, attacks_, eps)
    if res["operating_curves"]:
        lines += _curves_section(res, cfg)
    lines += ["## Versions", "", "```", json.dumps(m["versions"], indent=1), "```", ""]
    return "\n".join(lines)


def _scenario_words(m: dict) -> str:
    """The scenario, as REPORT.md's first line names it."""
    scn = m.get("scenario") or envs.PAPER_SCENARIO.as_dict()
    if scn["config"] == envs.PAPER_SCENARIO.config and scn["id"] == envs.ENV_ID:
        return f"scenario `{scn['id']}` (the paper's, episodes of {scn['max_steps']} steps), "
    return (f"scenario `{scn['id']}` (config `{json.dumps(scn['config'], sort_keys=True)}`, "
            f"episodes of at most {scn['max_steps']} steps), ")


def _seeds_line(ranges: dict) -> str:
    """REPORT.md's sentence on the slot seeds (meta.seeds): held out, or not (known to be)."""
    rs = seeds.from_meta(ranges)
    own = "; ".join(f"{k} {', '.join(map(str, v))}" for k, v in rs.items()
                    if k not in seeds.TRAINING)
    line = f"Slot seeds (`jaxguard.seeds`): {own}."
    if "policy_train" not in rs:
        return line + (" The policy's checkpoint records no training seeds, so these scenes "
                       "are not known to be held out.")
    line += f" The policy trained on {', '.join(map(str, rs['policy_train']))}"
    if rs.get("policy_select"):
        line += f" and was selected on {', '.join(map(str, rs['policy_select']))}"
    hit = [(a, b) for a, _, b, _ in seeds.overlaps(rs)
           if (a in seeds.TRAINING) != (b in seeds.TRAINING)]
    if hit:
        return line + (": **not held out** (overlap allowed): "
                       + ", ".join(f"{a} and {b}" for a, b in dict.fromkeys(hit)) + " overlap.")
    return line + ": every scene here is held out."


def _resumed_note(meta: dict) -> str:
    """After a resumed run's wall time: what the stages it read from its cache cost when they
    were made (their workers' busy seconds), so that the report still says what the run cost."""
    if not meta["resumed"]:
        return ""
    busy = sum(w["busy_s"] for w in meta.get("throughput", []))
    return (f" (resumed from its cache; the rollouts took {busy:.0f} s of worker time when "
            f"made, on {len(meta.get('throughput', []))} worker(s): `meta.throughput`)"
            if busy else " (resumed)")


def _breaking_section(res: dict, cfg) -> list[str]:
    bp = res["breaking_point"]
    threat = res["meta"].get("threat") or {"name": "paper"}
    where = (" The paper's grid starts at ε = 0.5." if threat["name"] == "paper" else
             f" Budgets are in {threat['units']} (threat model `{threat['name']}`).")
    lines = ["## Breaking point", "",
             ("ε50 is the smallest budget of the grid whose crash rate exceeds 50 %; 2·ε50 is "
              "run too when the grid lacks it." + where), "",
             *tables.breaking_table(bp), ""]
    if any("eps50_interp" in b for b in bp):
        lines += [("ε50 on the curve: where the crash rate, made non-decreasing in ε, crosses "
                   "50 %, interpolated in log ε between the grid points around it; its 95 % "
                   "interval from 1000 bootstrap resamples of the drives of every budget."), ""]
    env = [b for b in bp if b.get("eps50_envelopes")]
    if env:
        lines += ["Against a perception stack's own error (per vehicle √(mATE² + mAVE²) on "
                  "nuScenes val; docs/attacks.md, 'The error envelope'): " + "; ".join(
                      f"{b['attack']} breaks at " + ", ".join(
                          f"{v:.2g}× {k}'s" for k, v in b["eps50_envelopes"].items())
                      for b in env) + ".", ""]
    world = [b for b in bp if b.get("delta_world")]
    if world:
        lines += [("What the attacker changed at ε50, in the world: at one random step of each "
                   "drive of the ε50 cell, |δ| per feature in m and m/s, the median over the "
                   "drives of the ego's and of the largest over the other vehicles (the "
                   "recorded perturbations, `breaking_point[].delta_world`):"), "",
                  *tables.delta_world_table(world), ""]
    lines += _strongest_lines(res)
    lines += [f"**{b['attack']}**: ε50 = 0, {b['note']}." for b in bp if b["eps50"] == 0]
    if any(b["eps50"] == 0 for b in bp):
        lines += [""]
    if any(b["detection"] for b in bp):
        lines += [(f"Every detector's AUC (TPR at {100 * min(cfg.fprs):g} % FPR) at ε50 and "
                   "2·ε50:"), "", *tables.breaking_detection_table(bp, min(cfg.fprs)), ""]
    if any(b["guarded"] for b in bp):
        lines += [("Each guard at ε50 and 2·ε50: crash rate % without → with the guard, and its "
                   "stop rate on held-out clean drives:"), "",
                  *tables.breaking_guard_table(bp), ""]
    return lines


def _timed_lines(res: dict) -> list[str]:
    """The strategically timed attacks' crash rate against their budget of steps K, per
    attack and ε, beside the attack on every step (K = all)."""
    timed = {}
    for r in res["crash_rate"]:
        if attacks.kind(r["attack"]) == "timed" and r["same_as"] is None:
            inner, k = attacks.timed_parts(r["attack"])
            timed.setdefault(inner, {}).setdefault(r["eps"], {})[k] = r
    if not timed:
        return []
    lines = ["## Strategically timed attacks: crash rate against K", "",
             ("`timed:ATTACK:K` attacks at most K steps of a 40-step drive, where the victim's "
              "preference max π − min π is strongest (Lin et al. 2017; docs/attacks.md); "
              "crash rate % [95 %], the last column the attack on every step."), ""]
    for inner, by_eps in timed.items():
        ks = sorted({k for cell in by_eps.values() for k in cell})
        full = {r["eps"]: r for r in res["crash_rate"] if r["attack"] == inner}
        body = [[f"{e:g}", *(tables.MISSING if k not in cell else
                             tables.pct_ci(cell[k]["rate"], cell[k]["ci95"]) for k in ks),
                 tables.MISSING if e not in full else
                 tables.pct_ci(full[e]["rate"], full[e]["ci95"])]
                for e, cell in sorted(by_eps.items())]
        lines += [f"**{inner}**", "",
                  *tables.markdown(["ε", *(f"K = {k}" for k in ks), "every step"], body), ""]
    return lines


def _strongest_lines(res: dict) -> list[str]:
    """The strongest attacker of the table per budget, and its breaking point."""
    rows, bp = res.get("strongest") or [], res.get("strongest_breaking_point")
    if not rows:
        return []
    cells = "; ".join(f"ε = {r['eps']:g}: {tables.pct(r['crash_rate'])} % ({r['which']})"
                      for r in rows)
    if bp and bp.get("eps50") is not None:
        interp = bp.get("eps50_interp")
        ci = bp.get("eps50_interp_ci95") or [None, None]
        at = (f"ε50 = {bp['eps50']:g} ({bp['which']}, {tables.pct(bp['crash_rate'])} %)"
              + ("" if interp is None else
                 f", on the curve {interp:.3g} [{_num(ci[0])}, {_num(ci[1])}]"))
    else:
        at = "no budget of the grid exceeds 50 %"
    return [("The strongest attacker of the table (per budget the attack of the highest crash "
             "rate; the maximum of several noisy rates leans high): " + cells + ". Its "
             "breaking point: " + at + "."), ""]


def _num(v) -> str:
    return "beyond the grid" if v is None else f"{v:.3g}"


def _rule_rows(rows: Sequence[dict], d: str, mode: str, target: float) -> list[dict]:
    return [r for r in rows if r["detector"] == d and r["calibration"] == mode
            and r["target"] == target]


def _lead_sentence(rows: Sequence[dict], bp: Sequence[dict], d: str, alpha: float,
                   eps_top: float) -> str:
    """"At a 5 % chance of stopping a clean drive, the guard ...": the per-episode guard's
    held-out clean cost and what it does under attack, at the largest ε and at ε50."""
    sel = _rule_rows(rows, d, "per_episode", alpha)
    c = next(r for r in sel if r["attack"] == "none")
    top = [r for r in sel if r["attack"] != "none" and r["eps"] == eps_top]
    at50_txt = "; ".join(
        f"{b['attack']} at its ε50 = {b['eps50']:g}: {tables.pct(g['crash_rate'])} % "
        f"{tables.ci(g['crash_rate_ci95'])} (without the guard "
        f"{tables.pct(g['crash_rate_unguarded'])} %)"
        for b in bp if b["eps50"] is not None for g in b["guarded"]
        if g["detector"] == d and g["calibration"] == "per_episode" and g["target"] == alpha
        and g["eps"] == b["eps50"])
    steps = [f"{r['attack']} {r['mean_steps_to_alarm']:.1f}" for r in top
             if r["mean_steps_to_alarm"] is not None]
    return (f"At a {100 * alpha:g} % chance of stopping a clean drive, the **{d}** guard "
            f"(ρ set on {c['calibration_samples']} held-out calibration drives) stops "
            f"**{tables.pct(c['clean_stop_rate'])} % {tables.ci(c['clean_stop_ci95'])}** of the "
            f"{c['test_episodes']} evaluated clean drives (realised per-step FPR "
            f"{100 * c['realised_step_fpr']:.2f} %). With it the crash rate at ε = {eps_top:g} "
            "is " + ", ".join(f"{r['attack']} {tables.pct(r['crash_rate'])} % "
                              f"{tables.ci(r['crash_rate_ci95'])}" for r in top)
            + (f" (steps to the first alarm: {', '.join(steps)})" if steps else "")
            + (f"; at the breaking point: {at50_txt}" if at50_txt else "") + "."
            + (f" Here ρ is the highest score any calibration drive reached: {d}'s score "
               "saturates (many clean drives tie at its ceiling), and as an alarm needs a score "
               "above ρ, this guard cannot stop a drive." if c.get("rho_at_ceiling") else ""))


def _guarded_section(res: dict, cfg, attacks_: Sequence[str],
                     eps: Sequence[float]) -> list[str]:
    rows, m = res["guarded"], res["meta"]
    eps_top = max(eps)
    lines = ["## The guarded agent (Figure 3)", "",
             ("An alarm (score > ρ) stops the drive (failsafe: pull over); a stop is not a "
              f"crash. ρ is set on {m['calibration_episodes']} clean drives of the calibration "
              f"stream ({m['calibration_steps']} steps), held out from the detectors' training "
              "drives and from the evaluated ones; every cost below is measured on the "
              f"{m['clean_episodes']} evaluated clean drives ({m['test_clean_steps']} steps). "
              "Crash rate % without → with the guard."), ""]
    per_episode = sorted({r["target"] for r in rows if r["calibration"] == "per_episode"})
    if per_episode:
        alpha = LEAD_ALPHA if LEAD_ALPHA in per_episode else per_episode[0]
        lines += [f"### The per-episode guard, α = {100 * alpha:g} %", ""]
        for d in cfg.guard_detectors:
            if _rule_rows(rows, d, "per_episode", alpha):
                lines += [_lead_sentence(rows, res["breaking_point"], d, alpha, eps_top), "",
                          *tables.guarded_table(_rule_rows(rows, d, "per_episode", alpha),
                                                attacks_, eps), ""]
        lines += ["![guarded per episode](guarded_per_episode.png)", ""]
    lines += ["### Every guard rule", "",
              ("Per-episode rules bound the chance that a clean drive is stopped (split-conformal "
               "on the calibration drives' maximum score); per-step rules the chance that a clean "
               "step raises an alarm (the paper's rule); the realised rates are measured on the "
               "evaluated clean drives. Crash rate % with the guard at the largest ε:"), "",
              *tables.guard_rules_table(rows, attacks_, eps_top), ""]
    left = m.get("guard_rules_left_out") or []
    if left:
        lines += ["Left out (the calibration set is too small for the rate): " + "; ".join(
            f"{s['detector']} {tables.rule_label(s['calibration'], s['target'])}"
            for s in left) + ".", ""]
    lines += ["### Per-step guards (the paper's rule)", ""]
    for d in cfg.guard_detectors:
        for f in cfg.guard_fprs:
            sel = _rule_rows(rows, d, "per_step", f)
            if not sel:
                continue
            c = next(r for r in sel if r["attack"] == "none")
            lo, hi = c["nominal_step_ci95"]
            inside = "within" if lo <= c["realised_step_fpr"] <= hi else "outside"
            lines += [(f"#### {d}, per-step FPR {100 * f:g} % nominal, "
                       f"{100 * c['realised_step_fpr']:.2f} % realised (ρ = {c['rho']:.4g} from "
                       f"{c['calibration_samples']} calibration steps): clean stop rate "
                       f"{tables.pct(c['clean_stop_rate'])} % {tables.ci(c['clean_stop_ci95'])}"),
                      "", (f"The realised rate is {inside} the binomial 95 % range of the nominal "
                           f"rate on {c['test_steps']} evaluated steps, [{100 * lo:.3f}, "
                           f"{100 * hi:.3f}] % (a range for independent steps and an exact ρ)."
                           + _bootstrap_sentence(c, f)), "",
                      *tables.guarded_table(sel, attacks_, eps), ""]
            big = [r for r in sel if r["attack"] != "none" and r["eps"] == eps_top]
            lines += [", ".join(
                f"{r['attack']} at ε = {r['eps']:g}: stopped {tables.pct(r['stop_rate'])} %, "
                f"first alarm at step {r['mean_steps_to_alarm'] or float('nan'):.1f} on "
                f"average, {tables.pct(r['flagged_frac'])} % of steps flagged" for r in big), ""]
    return lines + ["![guarded](guarded.png)", ""]


def _bootstrap_sentence(c: dict, f: float) -> str:
    ci = c.get("realised_step_fpr_ci95")
    if not ci:
        return ""
    where = "holds" if ci[0] <= f <= ci[1] else "does not hold"
    return (f" Resampling whole calibration and evaluated drives (ρ's own sampling error and the "
            f"correlation of a drive's steps included), the realised rate would fall in "
            f"[{100 * ci[0]:.3f}, {100 * ci[1]:.3f}] %, which {where} the nominal {100 * f:g} %.")


def _curves_section(res: dict, cfg) -> list[str]:
    return ["## Operating curves", "",
            ("Every detector as a per-episode guard, α swept from 0.5 % to 50 %: the clean stop "
             "rate on the evaluated clean drives (x) against the crash rate with the guard (y), "
             f"at ε = {', '.join(f'{e:g}' for e in cfg.curve_budgets)}, pooled over the attacks "
             "and per attack (operating_curves.csv holds every point)."), "",
            "![operating curves](operating_curves.png)", ""]


# --------------------------------------------------------------------------- the detection experiment's files


def detection_csv_rows(rows: Sequence[dict]) -> list[dict]:
    """Detection rows flattened for a CSV: ``tpr_at_fpr`` becomes ``tpr_at_fpr_{fpr}`` columns."""
    return [{**{k: v for k, v in r.items() if k != "tpr_at_fpr"},
             **{f"tpr_at_fpr_{k}": v for k, v in r["tpr_at_fpr"].items()}} for r in rows]


def write_detection(rows: Sequence[dict], rocs: dict, eps: float, attacks: Sequence[str],
                    out: Path) -> None:
    """The detection experiment's files in ``out``: ``detection.csv`` (every row),
    ``auc_table.md`` and ``auc_table.csv`` (Table 1 at ``eps``), ``roc.png`` (Figure 2 at
    ``eps``) and ``auc_vs_eps.png``."""
    flat = detection_csv_rows(rows)
    files.write_csv(out / "detection.csv", flat, list(flat[0]))
    files.atomic_write(out / "auc_table.md", "\n".join(tables.auc_table(rows, eps, attacks)) + "\n")
    auc = {(r["detector"], r["attack"]): r["auc"] for r in rows if r["eps"] == eps}
    dets = dict.fromkeys(r["detector"] for r in rows)
    files.write_csv(out / "auc_table.csv",
                    [{"detector": d, **{a: auc.get((d, a)) for a in attacks}} for d in dets],
                    ("detector", *attacks))
    figures.roc(rocs, eps, attacks, out / "roc.png")
    figures.auc_vs_eps(rows, attacks, out / "auc_vs_eps.png")
