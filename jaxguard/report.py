"""REPORT.md: the paper's tables and figures from one results.json, at a glance."""

from __future__ import annotations

import json
from pathlib import Path


def _pct(p: float) -> str:
    return f"{100 * p:.1f}"


def _ci(lo_hi) -> str:
    lo, hi = lo_hi
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def crash_table(res: dict, attacks, eps) -> list[str]:
    cells = {(r["attack"], r["eps"]): r for r in res["crash_rate"]}
    lines = ["| attack | " + " | ".join(f"ε = {e:g}" for e in eps) + " |",
             "|---|" + "---|" * len(eps)]
    for a in attacks:
        lines.append(f"| {a} | " + " | ".join(
            f"{_pct(cells[(a, float(e))]['rate'])} {_ci(cells[(a, float(e))]['ci95'])}"
            if (a, float(e)) in cells else "–" for e in eps) + " |")
    return lines


def render(res: dict, cfg, out: Path, compare: dict | None = None) -> str:
    m = res["meta"]
    attacks, eps = list(cfg.attacks), list(cfg.eps)
    clean = next(r for r in res["crash_rate"] if r["attack"] == "none")
    lines = [
        "# jaxguard sweep report", "",
        (f"Policy `{m['policy']}` (sha256 {m['policy_sha256'][:12]}), backend **{m['backend']}**, "
        f"seed {m['seed']}, {m['episodes']} episodes per attack × ε ({m['clean_episodes']} "
        f"clean), {m['slots_per_condition']} env slots per condition. Targeted ℓ2 PGD, "
        f"{cfg.steps} steps, α = {cfg.step_size:g}{' · ε' if cfg.relative_step else ' (absolute)'}"
        f", {'random' if cfg.random_start else 'no random'} start, box [-1, 1]. "
        f"Wall time {m['wall_s']:.0f} s{' (resumed)' if m['resumed'] else ''}."), "",
        "All intervals are 95 % (Wilson for rates).", "",
        "## Crash rate under attack (%)", "",
        (f"Clean agent: {_pct(clean['rate'])} % {_ci(clean['ci95'])} over {clean['episodes']} "
        f"episodes at {clean['mean_speed']:.2f} m/s. At ε = 0 every attack is the clean run."), "",
        *crash_table(res, attacks, eps), "", "![crash rate](crash_rate.png)", ""]
    if compare is not None:
        lines += [(f"### Same sweep on {compare['meta']['backend']} "
                  f"({compare['meta']['episodes']} episodes per cell)"), "",
                  *crash_table(compare, attacks, eps), ""]
    if res["detection"]:
        at = [r for r in res["detection"] if r["eps"] == cfg.detect_eps]
        dets = list(dict.fromkeys(r["detector"] for r in res["detection"]))
        cell = {(r["detector"], r["attack"]): r for r in at}
        lines += [f"## Detection (Table 1, Figure 2): AUC at ε = {cfg.detect_eps:g}", "",
                  (f"Detectors fitted on {m['train_samples']} clean samples (StandardScaler on "
                  f"those only), tested on {m['test_clean_samples']} clean + {cfg.episodes} "
                  "attacked samples per attack, one random step per episode. TPR at a "
                  "threshold set on the clean test scores."), "",
                  "| detector | " + " | ".join(f"{a} AUC" for a in attacks) + " | "
                  + " | ".join(f"{a} TPR@{f:g}" for a in attacks for f in cfg.fprs) + " |",
                  "|---|" + "---|" * (len(attacks) * (1 + len(cfg.fprs)))]
        for d in dets:
            row = [f"{cell[(d, a)]['auc']:.3f}" if (d, a) in cell else "–" for a in attacks]
            row += [f"{cell[(d, a)]['tpr_at_fpr'][f'{f:g}']:.2f}" if (d, a) in cell else "–"
                    for a in attacks for f in cfg.fprs]
            lines.append(f"| {d} | " + " | ".join(row) + " |")
        lines += ["", "![ROC](roc.png)", "", "### AUC against ε", "", "![AUC vs eps](auc_vs_eps.png)",
                  ""]
    if res["guarded"]:
        lines += ["## The guarded agent (Figure 3)", "",
                  ("An alarm (score > ρ, ρ at a per-step FPR on clean test data) stops the episode "
                  "(failsafe: pull over); a stop is not a crash. Crash rate % without → with the "
                  "guard; clean stop rate = fraction of clean episodes stopped by a false alarm."),
                  ""]
        for d in cfg.guard_detectors:
            for f in cfg.guard_fprs:
                sel = [r for r in res["guarded"] if r["detector"] == d and r["fpr"] == f]
                c = next(r for r in sel if r["attack"] == "none")
                lines += [(f"### {d}, per-step FPR {100 * f:g} % (ρ = {c['rho']:.4g}): clean stop "
                          f"rate {_pct(c['stop_rate'])} % {_ci(c['stop_rate_ci95'])}"), "",
                          "| attack | " + " | ".join(f"ε = {e:g}" for e in eps) + " |",
                          "|---|" + "---|" * len(eps)]
                cells = {(r["attack"], r["eps"]): r for r in sel}
                for a in attacks:
                    lines.append(f"| {a} | " + " | ".join(
                        f"{_pct(cells[(a, float(e))]['crash_rate_unguarded'])} → "
                        f"{_pct(cells[(a, float(e))]['crash_rate'])}" for e in eps) + " |")
                lines.append("")
                big = [r for r in sel if r["attack"] != "none" and r["eps"] == max(eps)]
                lines += [", ".join(
                    f"{r['attack']} at ε = {r['eps']:g}: stopped {_pct(r['stop_rate'])} %, first "
                    f"alarm at step {r['mean_steps_to_alarm'] or float('nan'):.1f} on average, "
                    f"{_pct(r['flagged_frac'])} % of steps flagged" for r in big), ""]
        lines += ["![guarded](guarded.png)", ""]
    lines += ["## Versions", "", "```", json.dumps(m["versions"], indent=1), "```", ""]
    return "\n".join(lines)
