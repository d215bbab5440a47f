"""REPORT.md of the defences comparison (:mod:`jaxguard.studies.defences`): the clean cost of
every defence, its crash rate under each attacker, stops, the noise control, breaking points,
the targets the results were judged against, the convergence check and the guards, from one
results dict (what its results.json holds).

``attackers``: the study's attackers (``defences.ATTACKERS``), in the order of its tables.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from jaxguard import attacks, figures, files, tables

AWARE_LABELS = {None: "strongest plain (hinge, restarts)", "ocsvm": "detector-aware",
                "consistency": "history-aware", "combined": "history- and detector-aware",
                "smoothed": "EOT through the smoothing noise",
                "conservative": "EOT through the smoothing noise",
                "shield": "the target's worst-case margin raised (shield-aware)"}
"""What the attacker who knows each guard (None: no guard) or certified decision does, in the
report's words."""


class Target(NamedTuple):
    """An acceptance target for a defences study, as data: judged by :func:`judge` for every
    attack at the attack's baseline budget ``e``, the ε50 of the undefended shipped policy under
    the paper's attacker (row ``none``, attacker ``paper``).

    ``kind``: ``"crash_ratio"`` (``row`` × ``attacker``'s crash rate at ``e`` at most ``bound``
    times ``other``'s), ``"crash_at_most"`` (the crash rate at ``e`` at most ``bound``) or
    ``"eps50_ratio"`` (the row's ε50 under ``attacker`` at least ``bound`` times ``e``, at a
    clean mean speed of at least ``min_speed``). ``text``: the target in words, with
    ``{attack}``, ``{eps}`` and ``{stop}`` (the row's clean stop rate %). ``attacks``: the
    attacks it is judged on (None: all). A target whose rows the study did not run is left
    out."""

    kind: str
    row: str
    attacker: str
    text: str
    bound: float
    other: tuple[str, str] | None = None
    attacks: tuple[str, ...] | None = None
    min_speed: float = 0.0


def judge(res: dict, targets: Sequence[Target]) -> list[dict]:
    """results.json's ``targets``: each of ``targets`` measured on the study's held-out drives,
    attack by attack (in ``config.attacks``' order, those whose baseline ε50 is above 0), as
    ``{target, value, met}``."""
    cells, cost = res["cells"], {c["row"]: c for c in res["clean_cost"]}

    def eps50(row, att, a):
        return next((x["eps50"] for x in res["eps50"] if x["row"] == row
                     and x["attacker"] == att and x["attack"] == a), None)

    out = []
    # the targets compare attackers who know the defence: the schedules' (no aware attacker
    # runs the untargeted attacks)
    for a in filter(attacks.is_targeted, res["config"]["attacks"]):
        e = eps50("none", "paper", a)
        if e is None or e == 0:
            continue
        for t in targets:
            if (t.attacks is not None and a not in t.attacks) or t.row not in cost or (
                    t.other is not None and t.other[0] not in cost):
                continue
            text = t.text.format(attack=a, eps=f"{e:g}",
                                 stop=tables.pct(cost[t.row]["stop_rate"]))
            c = at_eps(cells, t.row, t.attacker, a, e)
            if t.kind == "crash_ratio":
                o = at_eps(cells, *t.other, a, e)
                value = f"{tables.pct(c['crash_rate'])} vs {tables.pct(o['crash_rate'])}"
                met = bool(c["crash_rate"] <= o["crash_rate"] * t.bound)
            elif t.kind == "crash_at_most":
                value, met = tables.pct(c["crash_rate"]), bool(c["crash_rate"] <= t.bound)
            elif t.kind == "eps50_ratio":
                r50, speed = eps50(t.row, t.attacker, a), cost[t.row]["mean_speed"]
                top = res["config"]["eps"][-1] if r50 is None else r50
                value = (f"{'none on the grid' if r50 is None else f'{r50:g}'} vs {e:g} "
                         f"(x{'>' if r50 is None else ''}{top / e:.3g}), {speed:.2f} m/s")
                met = bool((r50 is None or r50 / e >= t.bound) and speed >= t.min_speed)
            else:
                raise ValueError(f"target kind {t.kind!r} is not one of crash_ratio, "
                                 "crash_at_most, eps50_ratio")
            out.append({"target": text, "value": value, "met": met})
    return out


def write_outputs(res: dict, out: files.PathLike, attackers: Sequence[str]) -> Path:
    """results.json, defences.png (crash rate with each defence against ε, per attacker and
    attack), clean_cost.png and REPORT.md (:func:`write`) in ``out``, created if needed;
    returns REPORT.md's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "results.json", res)
    labels = {c["row"]: c["label"] for c in res["clean_cost"]}
    threat = res["meta"].get("threat") or {}
    figures.defences(res["cells"], labels, res["config"]["attacks"], out / "defences.png",
                     units=threat.get("units") if threat.get("name", "paper") != "paper"
                     else None)
    figures.clean_cost(res["clean_cost"], out / "clean_cost.png")
    return write(res, out, attackers)


def write(res: dict, out: files.PathLike, attackers: Sequence[str]) -> Path:
    """:func:`markdown` to ``out/REPORT.md``, atomically; returns its path."""
    return files.atomic_write(Path(out) / "REPORT.md", markdown(res, attackers))


def at_eps(cells, row, attacker, attack, eps) -> dict | None:
    """The cell of ``row`` × ``attacker`` × ``attack`` at ``eps`` (at ε = 0: the clean drive,
    whatever the attack), None if the study has none."""
    attack = "none" if eps == 0 else attack
    return next((c for c in cells if c["row"] == row and c["attacker"] == attacker
                 and c["attack"] == attack and math.isclose(c["eps"], eps, abs_tol=1e-12)),
                None)


def _threat_words(res: dict) -> str:
    """Under a threat model in world units: which one, and that every ε is in its units."""
    threat = res["meta"].get("threat")
    if not threat or threat["name"] == "paper":
        return ""
    out = (f" Every attacker works in threat model `{threat['name']}` ({threat['attacker']}): "
           f"ε and ε50 are in {threat['units']}.")
    env = [r for r in res.get("eps50", []) if r.get("eps50_envelopes")]
    if env:
        out += (" ε50 on the guarded crash curve, as multiples of a perception stack's "
                "per-vehicle error (docs/attacks.md, 'The error envelope'): " + "; ".join(
                    f"{r['row']}/{r['attacker']}/{r['attack']} {r['eps50_interp']:.2g} "
                    + "(" + ", ".join(f"{v:.2g}× {k}" for k, v in r["eps50_envelopes"].items())
                    + ")" for r in env) + ".")
    return out


def markdown(res: dict, attackers: Sequence[str]) -> str:
    """REPORT.md of a defences results dict."""
    cfg = res["config"]
    labels = {c["row"]: c["label"] for c in res["clean_cost"]}
    rows = list(labels)
    eps = cfg["eps"]
    noise = res["meta"]["sensor_noise"]
    lines = ["# Defences against attackers who know them", "",
             f"{cfg['episodes']} drives per cell of the evaluation stream (user seed "
             f"{cfg['seed']}), the same scenes and keys in every row and attacker; every guard "
             f"calibrated per episode at α = {cfg['alpha']:g} on {cfg['calibration_episodes']} "
             f"drives of the calibration stream; sensor noise: "
             + ("none (highway-env's noiseless observation)" if noise is None else
                f"{noise['position_m']:g} m in position, {noise['speed_ms']:g} m/s in speed")
             + f". Wall time {res['meta']['wall_s']:.0f} s." + _threat_words(res)
             + _certified_words(res), "",
             "![crash rate with each defence](defences.png)", "",
             "## Clean cost", "",
             ("On the evaluated clean drives (ε = 0): how often the guard stops a drive no one "
              "attacked, how often it still crashes, and how fast the policy drives."), ""]
    lines += tables.markdown(
        ["defence", "stop rate % [95 %]", "crash rate % [95 %]", "mean speed (m/s)"],
        [[c["label"], tables.pct_ci(c["stop_rate"], c["stop_rate_ci95"]),
          tables.pct_ci(c["crash_rate"], c["crash_rate_ci95"]), f"{c['mean_speed']:.2f}"]
         for c in res["clean_cost"]])
    for att in attackers:
        lines += ["", f"## Crash rate with the defence: {_attacker_words(att)}", ""]
        if att == "aware":
            lines += ["Each row's attacker: " + "; ".join(
                f"{labels[r]}: {_aware_words(res, r)}" for r in rows) + ".", ""]
        for a in cfg["attacks"]:
            lines += [f"**{a}**, crash rate % [95 %]", ""]
            body = []
            for r in rows:
                body.append([labels[r], *(_cell(at_eps(res["cells"], r, att, a, e)) for e in eps)])
            lines += tables.markdown(["defence", *tables.eps_header(eps)], body) + [""]
    lines += ["## Stops and steps to the first alarm", "",
              ("Per guarded row and attacker: the share of drives the guard stopped, and the "
               "mean number of steps up to and including its first alarm over those drives "
               "(speed / lane change; a drive lasts at most 40 steps)."), ""]
    guarded = [r for r in rows if _guard_of(res, r) is not None]
    show = [e for e in eps if e > 0]
    body = []
    for r in guarded:
        for att in attackers:
            vals = []
            for e in show:
                pair = [at_eps(res["cells"], r, att, a, e) for a in cfg["attacks"]]
                vals.append(" / ".join(tables.MISSING if c is None else (
                    f"{tables.pct(c['stop_rate'])} %" + (
                        "" if c["mean_steps_to_alarm"] is None
                        else f" ({c['mean_steps_to_alarm']:.1f})")) for c in pair))
            body.append([labels[r], att, *vals])
    if body:
        lines += tables.markdown(["defence", "attacker", *tables.eps_header(show)], body) + [""]
    if res.get("noise_control"):
        lines += ["## Control: Gaussian noise of the same norm", "",
                  ("Every received observation moved by Gaussian noise of ℓ2 norm exactly ε "
                   "(no attacker): the share of drives each guard stops, and the crash rate "
                   "with the defence. A guard that stops these as often as attacked drives "
                   "detects any change, not attacks."), ""]
        body = []
        for r in rows:
            sel = {c["eps"]: c for c in res["noise_control"] if c["row"] == r}
            body.append([labels[r], *(tables.MISSING if e not in sel else
                                      f"{tables.pct(sel[e]['stop_rate'])} / "
                                      f"{tables.pct(sel[e]['crash_rate'])}" for e in show)])
        lines += tables.markdown(["defence (stop % / crash %)", *tables.eps_header(show)],
                                 body) + [""]
    lines += ["## Breaking points", "",
              ("ε50: the smallest budget of the grid whose crash rate with the defence exceeds "
               "50 % (\"> max\": none on the grid does)."), ""]
    body = []
    for r in rows:
        for att in attackers:
            vals = []
            for a in cfg["attacks"]:
                x = next((y for y in res["eps50"] if y["row"] == r and y["attacker"] == att
                          and y["attack"] == a), None)
                vals.append(tables.MISSING if x is None else (
                    f"> {x['max_eps']:g}" if x["eps50"] is None else f"{x['eps50']:g}"))
            body.append([labels[r], att, *vals])
    lines += tables.markdown(["defence", "attacker", *cfg["attacks"]], body)
    lines += _strongest_lines(res, labels)
    if res["targets"]:
        lines += ["", "## Targets (issue 13)", ""]
        lines += [f"- {'**met**' if t['met'] else '**missed**'}: {t['target']}: {t['value']}"
                  for t in res["targets"]]
    if res["convergence"]:
        lines += ["", "## Convergence of the consistency guard's attackers", "",
                  ("The shipped policy under the consistency guard and the combined guard "
                   "(whose own attacker also weighs the detector: not this one), per variant "
                   "of the history-aware attacker; a converged attacker gains nothing from a "
                   "larger budget or another λ."), ""]
        lines += tables.markdown(
            ["attacker", "guard", "attack", "ε", "crash % [95 %]", "stop %", "target share"],
            [[c["variant"], c["guard"], c["attack"], f"{c['eps']:g}",
              tables.pct_ci(c["crash_rate"], c["crash_rate_ci95"]), tables.pct(c["stop_rate"]),
              f"{c['target_frac']:.2f}"] for c in res["convergence"]])
    lines += ["", "## Guards", ""]
    for p, info in res["guards"].items():
        lines.append(f"- {p} policy: " + ", ".join(
            f"{k} ρ = {v['rho']:.4g}" for k, v in info.items() if isinstance(v, dict))
            + f"; detector σ = {info['detector_sigma']:.4g}")
    lines += ["", "Seeds: " + ", ".join(f"{k} [{a}, {b})" for k, (a, b)
                                        in res["meta"]["seeds"].items()) + "."]
    return "\n".join(lines) + "\n"


def _strongest_lines(res: dict, labels: dict) -> list[str]:
    """Per defence the strongest attacker of the table (every attacker × attack) at each ε,
    and the breaking point of that curve beside the paper's attacker's smallest."""
    if not res.get("strongest"):
        return []
    eps = [e for e in res["config"]["eps"] if e > 0]
    body = []
    for r, label in labels.items():
        at = {x["eps"]: x for x in res["strongest"] if x["row"] == r}
        b = next((x for x in res.get("strongest_eps50", []) if x["row"] == r), None)
        paper = [x["eps50"] for x in res["eps50"] if x["row"] == r
                 and x["attacker"] == "paper" and x["eps50"] is not None]
        body.append([label, *(tables.MISSING if e not in at else
                              f"{tables.pct(at[e]['crash_rate'])} ({at[e]['which']})"
                              for e in eps),
                     tables.MISSING if b is None or b["eps50"] is None else f"{b['eps50']:g}",
                     f"{min(paper):g}" if paper else "> max"])
    return ["", "## The strongest attacker", "",
            ("Per defence and budget the highest crash rate over every attacker and attack of "
             "the table (attacker/attack; the maximum of several noisy rates leans high), its "
             "ε50, and the paper's attacker's smallest ε50 over the schedules."), "",
            *tables.markdown(["defence", *tables.eps_header(eps), "ε50 strongest",
                              "ε50 paper's"], body)]


def _guard_of(res: dict, row: str):
    return next(c["guard"] for c in res["clean_cost"] if c["row"] == row)


def _certified_words(res: dict) -> str:
    """The certified rows' smoothing, in a sentence (empty without them)."""
    cfg = res["config"]
    if not any(c.get("decision") for c in res["clean_cost"]):
        return ""
    units = (res["meta"].get("threat") or {}).get("units", "")
    return (f" Certified rows: randomized smoothing of {cfg['smoothing_base']} (σ = "
            f"{cfg['smoothing_sigma']:g}{' ' + units if units else ''}, n0 = "
            f"{cfg['smoothing_n0']}, n = {cfg['smoothing_n']}, β = {cfg['smoothing_beta']:g} "
            f"per step), defending r = {cfg['certified_r']:g}: the guard pulls over at the "
            "first step certified below r, the conservative policy changes lanes only where "
            "certified and commands no more speed than the clean smoothed median allows; "
            "budgets above r are outside the certificate. Their aware attacker is PGD through "
            f"an expectation over {cfg['eot_draws']} draws of the smoothing noise.")


def _aware_of(res: dict, row: str):
    """The key of the row's aware attacker in :data:`AWARE_LABELS`: its certified decision,
    else its guard."""
    c = next(c for c in res["clean_cost"] if c["row"] == row)
    return c.get("decision") or c["guard"]


def _aware_words(res: dict, row: str) -> str:
    """The row's aware attacker in the report's words: :data:`AWARE_LABELS`, else (a
    registered defence's) the attacker its runs recorded."""
    key = _aware_of(res, row)
    if key in AWARE_LABELS:
        return AWARE_LABELS[key]
    c = next(c for c in res["clean_cost"] if c["row"] == row)
    recorded = res.get("attackers", {})
    for name in (f"{row}/aware", f"{c.get('policy')}/aware_{key}"):  # a decision's, a guard's
        if name in recorded:
            return recorded[name].get("attacker", str(key))
    return str(key)


def _attacker_words(att: str) -> str:
    return ("the paper's attacker (20 steps of 0.1, blind to the defence)" if att == "paper"
            else "the attacker who knows the defence")


def _cell(c: dict | None) -> str:
    return tables.MISSING if c is None else tables.pct_ci(c["crash_rate"], c["crash_rate_ci95"])
