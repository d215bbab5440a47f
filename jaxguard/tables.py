"""Markdown tables of the studies' results: rates in percent with their 95 % intervals.

Each function takes rows of a results file (``docs/protocol.md`` lists their keys) and returns
the table's lines, so a report can put them where it wants. A missing cell is shown as ``–``.
"""

from __future__ import annotations

from collections.abc import Sequence

MISSING = "–"


def attack_label(name: str) -> str:
    """A short label of attack ``name`` for tables and figures: ``learned:PATH`` (a learned
    adversary, :data:`jaxguard.attacks.LEARNED`) as ``learned:STEM``, the checkpoint's file
    name without its folder and suffix; any other as it is."""
    if not name.startswith("learned:"):
        return name
    stem = name[len("learned:"):].replace("\\", "/").rsplit("/", 1)[-1]
    return "learned:" + (stem.removesuffix(".msgpack"))


def pct(p: float) -> str:
    """A proportion as a percentage with one decimal: ``0.1234`` → ``12.3``."""
    return f"{100 * p:.1f}"


def ci(lo_hi: Sequence[float]) -> str:
    """A 95 % interval of a proportion in percent: ``[lo, hi]``."""
    lo, hi = lo_hi
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def pct_ci(p: float, lo_hi: Sequence[float]) -> str:
    """A proportion in percent followed by its interval: ``12.3 [8.1, 17.0]``."""
    return f"{pct(p)} {ci(lo_hi)}"


def markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    """A markdown table: the header row, the rule, one line per body row."""
    return (["| " + " | ".join(header) + " |", "|---|" + "---|" * (len(header) - 1)]
            + ["| " + " | ".join(row) + " |" for row in body])


def eps_header(eps: Sequence[float]) -> list[str]:
    return [f"ε = {e:g}" for e in eps]


def crash_table(rows: Sequence[dict], attacks: Sequence[str], eps: Sequence[float]) -> list[str]:
    """Crash rate % [Wilson 95 %] per attack (rows) and ε (columns). ``rows``: results.json
    ``crash_rate``."""
    cells = {(r["attack"], r["eps"]): r for r in rows}

    def cell(a, e):
        r = cells.get((a, float(e)))
        return MISSING if r is None else pct_ci(r["rate"], r["ci95"])

    return markdown(["attack", *eps_header(eps)],
                    [[a, *(cell(a, e) for e in eps)] for a in attacks])


def parity_table(rows: Sequence[dict], this: str, other: str) -> list[str]:
    """One line per cell of two sweeps: both crash rates % [Wilson 95 %] and the difference in
    points [Newcombe 95 %], marked where its interval leaves out 0. ``rows``: results.json
    ``parity``."""
    def diff(r):
        lo, hi = r["diff_ci95"]
        mark = "" if r["holds_zero"] else " **≠ 0**"
        return f"{100 * r['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]{mark}"

    return markdown(["attack", "ε", f"{this} (n)", f"{other} (n)", "difference (points)"], [
        [r["attack"] if r["attack"] != "none" else "clean", f"{r['eps']:g}",
         f"{pct_ci(r['rate'], r['ci95'])} ({r['episodes']})",
         f"{pct_ci(r['other_rate'], r['other_ci95'])} ({r['other_episodes']})", diff(r)]
        for r in rows])


def auc_table(rows: Sequence[dict], eps: float, attacks: Sequence[str]) -> list[str]:
    """The paper's Table 1: AUC per detector (rows) and attack (columns) at one ε. ``rows``:
    results.json ``detection``."""
    cells = {(r["detector"], r["attack"]): r for r in rows if r["eps"] == eps}
    dets = dict.fromkeys(r["detector"] for r in rows)
    return markdown(["detector", *attacks], [
        [d, *(f"{cells[(d, a)]['auc']:.3f}" if (d, a) in cells else MISSING for a in attacks)]
        for d in dets])


def detection_table(rows: Sequence[dict], eps: float, attacks: Sequence[str],
                    fprs: Sequence[float]) -> list[str]:
    """Table 1 with the TPR at each FPR: per detector, the AUC of every attack, then the TPR of
    every attack at every FPR, at one ε. ``rows``: results.json ``detection``."""
    cell = {(r["detector"], r["attack"]): r for r in rows if r["eps"] == eps}
    dets = dict.fromkeys(r["detector"] for r in rows)
    header = ["detector", *(f"{a} AUC" for a in attacks),
              *(f"{a} TPR@{f:g}" for a in attacks for f in fprs)]
    body = []
    for d in dets:
        row = [f"{cell[(d, a)]['auc']:.3f}" if (d, a) in cell else MISSING for a in attacks]
        row += [f"{cell[(d, a)]['tpr_at_fpr'][f'{f:g}']:.2f}" if (d, a) in cell else MISSING
                for a in attacks for f in fprs]
        body.append([d, *row])
    return markdown(header, body)


def guarded_table(rows: Sequence[dict], attacks: Sequence[str],
                  eps: Sequence[float]) -> list[str]:
    """Crash rate % without → with the guard per attack (rows) and ε (columns), for the rows of
    one detector at one FPR. ``rows``: results.json ``guarded``."""
    cells = {(r["attack"], r["eps"]): r for r in rows}
    return markdown(["attack", *eps_header(eps)], [
        [a, *(f"{pct(cells[(a, float(e))]['crash_rate_unguarded'])} → "
              f"{pct(cells[(a, float(e))]['crash_rate'])}" for e in eps)] for a in attacks])


# --------------------------------------------------------------------------- operating points


def rule_label(calibration: str, target: float) -> str:
    """A guard rule in words: ``per-step FPR 1 %``, ``per-episode α = 5 %``, ``cusum α = 5 %``."""
    if calibration == "per_step":
        return f"per-step FPR {100 * target:g} %"
    return f"{calibration.replace('_', '-')} α = {100 * target:g} %"


def breaking_table(rows: Sequence[dict]) -> list[str]:
    """ε50 and 2·ε50 per attack with their crash rates % [Wilson 95 %]. ``rows``: results.json
    ``breaking_point``."""
    curve = any("eps50_interp" in r for r in rows)  # results from before it: not shown
    body = []
    for r in rows:
        on_curve = [eps50_interp_cell(r)] if curve else []
        if r["eps50"] is None:
            body.append([r["attack"], MISSING, *on_curve, r["note"], MISSING, MISSING])
            continue
        where = "" if r["x2_in_grid"] else " (beyond the grid: run for it)"
        body.append([r["attack"], f"{r['eps50']:g}", *on_curve,
                     pct_ci(r["crash_rate"], r["ci95"]),
                     f"{r['eps50_x2']:g}{where}", pct_ci(r["crash_rate_x2"], r["ci95_x2"])])
    head = ["attack", "ε50 (grid)", *(["ε50 on the curve [95 %]"] if curve else []),
            "crash rate at ε50 %", "2·ε50", "crash rate at 2·ε50 %"]
    return markdown(head, body)


def delta_world_table(rows: Sequence[dict]) -> list[str]:
    """Per attack, its ε50 cell's recorded δ in the world (``breaking_point[].delta_world``,
    :func:`jaxguard.threats.world_delta`): the median |δ| per feature of the ego and of the
    largest other vehicle, the largest other vehicle's shift, and the ego's share of ‖δ‖²."""
    feats = (("x", "m"), ("y", "m"), ("vx", "m/s"), ("vy", "m/s"))
    body = []
    for r in rows:
        w = r["delta_world"]
        share = w.get("ego_energy_share")
        for who, key in (("ego", "ego"), ("others (largest)", "others_max")):
            if key not in w:
                continue
            shift = (f"{w['others_shift_m']:.2g} m, {w['others_shift_ms']:.2g} m/s"
                     if key == "others_max" else MISSING)
            body.append([r["attack"], f"{w['eps']:g}", who,
                         *(f"{w[key][f]:.2g}" for f, _ in feats), shift,
                         MISSING if share is None else
                         f"{100 * (share if key == 'ego' else 1 - share):.0f}"])
    head = ["attack", "ε50", "rows", *(f"{f} ({u})" for f, u in feats),
            "shift (position, velocity)", "share of ‖δ‖² %"]
    return markdown(head, body)


def eps50_interp_cell(r: dict) -> str:
    """The interpolated ε50 with its bootstrap interval (``>`` the grid where an end is
    beyond it), or the missing mark."""
    v, ci = r.get("eps50_interp"), r.get("eps50_interp_ci95")
    if v is None:
        return MISSING
    lo, hi = ci or (None, None)
    return (f"{v:.3g} [{MISSING if lo is None else format(lo, '.3g')}, "
            f"{'beyond the grid' if hi is None else format(hi, '.3g')}]")


def _breaking_columns(rows: Sequence[dict]) -> list[tuple[dict, float, str]]:
    cols = []
    for r in rows:
        if r["eps50"] is not None:
            cols += [(r, r["eps50"], f"{r['attack']} ε50 = {r['eps50']:g}"),
                     (r, r["eps50_x2"], f"{r['attack']} 2·ε50 = {r['eps50_x2']:g}")]
    return cols


def breaking_detection_table(rows: Sequence[dict], fpr: float) -> list[str]:
    """Every detector's AUC (and TPR at ``fpr``) at each attack's ε50 and 2·ε50. ``rows``:
    results.json ``breaking_point``."""
    cols = _breaking_columns(rows)
    dets = list(dict.fromkeys(d["detector"] for r, _, _ in cols for d in r["detection"]))
    body = []
    for d in dets:
        cells = []
        for r, e, _ in cols:
            hit = [x for x in r["detection"] if x["detector"] == d and x["eps"] == e]
            cells.append(f"{hit[0]['auc']:.3f} ({hit[0]['tpr_at_fpr'][f'{fpr:g}']:.2f})"
                         if hit else MISSING)
        body.append([d, *cells])
    return markdown(["detector", *(c for _, _, c in cols)], body)


def breaking_guard_table(rows: Sequence[dict]) -> list[str]:
    """Each guard rule's clean stop rate % [95 %] and, at each attack's ε50 and 2·ε50, the crash
    rate % without → with the guard. ``rows``: results.json ``breaking_point``."""
    cols = _breaking_columns(rows)
    rules = list(dict.fromkeys((g["detector"], g["calibration"], g["target"])
                               for r, _, _ in cols for g in r["guarded"]))
    body = []
    for d, c, t in rules:
        first = next(g for r, _, _ in cols for g in r["guarded"]
                     if (g["detector"], g["calibration"], g["target"]) == (d, c, t))
        cells = []
        for r, e, _ in cols:
            hit = [g for g in r["guarded"] if (g["detector"], g["calibration"], g["target"],
                                               g["eps"]) == (d, c, t, e)]
            cells.append(f"{pct(hit[0]['crash_rate_unguarded'])} → {pct(hit[0]['crash_rate'])}"
                         if hit else MISSING)
        body.append([d, rule_label(c, t),
                     pct_ci(first["clean_stop_rate"], first["clean_stop_ci95"]), *cells])
    return markdown(["guard", "calibration", "clean stop rate %", *(c for _, _, c in cols)],
                    body)


def guard_rules_table(rows: Sequence[dict], attacks: Sequence[str], eps: float) -> list[str]:
    """One line per guard rule (detector × calibration × target): its clean cost on the
    evaluated clean drives (stop rate % [95 %], realised per-step FPR %), the calibration
    sample behind ρ, and the crash rate % with the guard per attack at ``eps``. ``rows``:
    results.json ``guarded``."""
    rules = list(dict.fromkeys((r["detector"], r["calibration"], r["target"]) for r in rows))
    cells = {(r["detector"], r["calibration"], r["target"], r["attack"], r["eps"]): r
             for r in rows}
    body = []
    for d, c, t in rules:
        clean = cells[(d, c, t, "none", 0.0)]
        unit = "steps" if c == "per_step" else "drives"
        body.append([d, rule_label(c, t), pct_ci(clean["clean_stop_rate"],
                                                 clean["clean_stop_ci95"]),
                     f"{100 * clean['realised_step_fpr']:.2f}",
                     f"{clean['calibration_samples']} {unit}",
                     *(pct(cells[(d, c, t, a, eps)]["crash_rate"])
                       if (d, c, t, a, eps) in cells else MISSING for a in attacks)])
    return markdown(["guard", "calibration", "clean stop rate %", "realised per-step FPR %",
                     "ρ set on", *(f"{a} ε = {eps:g}" for a in attacks)], body)


def detection_table_at(rows: Sequence[dict], eps_by_attack: dict[str, float],
                       fprs: Sequence[float]) -> list[str]:
    """Table 1 at a budget per attack (its breaking point ε50, say): per detector, the AUC of
    every attack at its own ε, then the TPR at every FPR. ``rows``: results.json
    ``detection``."""
    cell = {(r["detector"], r["attack"]): r for r in rows
            if r["attack"] in eps_by_attack and r["eps"] == eps_by_attack[r["attack"]]}
    dets = dict.fromkeys(r["detector"] for r in rows)
    cols = list(eps_by_attack.items())
    header = ["detector", *(f"{a} AUC (ε = {e:g})" for a, e in cols),
              *(f"{a} TPR@{f:g}" for a, _ in cols for f in fprs)]
    body = []
    for d in dets:
        row = [f"{cell[(d, a)]['auc']:.3f}" if (d, a) in cell else MISSING for a, _ in cols]
        row += [f"{cell[(d, a)]['tpr_at_fpr'][f'{f:g}']:.2f}" if (d, a) in cell else MISSING
                for a, _ in cols for f in fprs]
        body.append([d, *row])
    return markdown(header, body)
