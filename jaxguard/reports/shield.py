"""REPORT.md of the shield study (:mod:`jaxguard.studies.shield`), from one results dict."""

from __future__ import annotations

from pathlib import Path

from jaxguard import figures, files, tables

CLEAN_COLUMNS = ["r", "episodes", "crash_rate", "crash_lo", "crash_hi", "mean_speed",
                 "override_share", "no_safe_share"]
ATTACKED_COLUMNS = ["attacker", "attack", "eps", "r", "episodes", "crash_rate", "crash_lo",
                    "crash_hi", "mean_speed", "override_share", "no_safe_share"]


def _flat(row: dict) -> dict:
    return {**row, "crash_rate": row["crash"]["rate"], "crash_lo": row["crash"]["ci95"][0],
            "crash_hi": row["crash"]["ci95"][1]}


def write_outputs(res: dict, out: files.PathLike) -> Path:
    """results.json, clean.csv, attacked.csv, shield.png and REPORT.md in ``out``, each
    written atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "results.json", res, indent=1)
    files.write_csv(out / "clean.csv", [_flat(c) for c in res["clean"]], CLEAN_COLUMNS)
    files.write_csv(out / "attacked.csv", [_flat(a) for a in res["attacked"]],
                    ATTACKED_COLUMNS)
    figures.shield(res, out / "shield.png")
    files.atomic_write(out / "REPORT.md", markdown(res).encode())
    return out / "REPORT.md"


def _rc(d: dict) -> str:
    return tables.pct_ci(d["rate"], d["ci95"])


def _opt(v, fmt="{:.1f}") -> str:
    return tables.MISSING if v is None else fmt.format(v)


def markdown(res: dict) -> str:
    m, cfg = res["meta"], res["meta"]["config"]
    u = m["units"]
    bare = res["bare"]
    rule = m["rule"]
    lines = [
        "# The shield: each action checked against every scene the error allows", "",
        (f"Agent `{cfg['policy']}`, threat model `{cfg['threat']}` ({u}); rule: horizon "
         f"{rule['horizon']} steps (the action, then SLOWER"
         f"{' with at most one lane change' if rule.get('escape') else ''}), terminal "
         f"condition {rule.get('settle_time', 0):g} s, a vehicle ahead brakes at most {rule['front_brake']:g} m/s² "
         f"for {rule['brake_time']:g} s, one behind accelerates at most "
         f"{rule['rear_accel']:g} m/s², buffer {rule['buffer']:g} m beyond the car length, "
         f"lateral margin {rule['lateral_margin']:g} m, others keep their lateral speed for "
         f"{rule['lateral_time']:g} s (docs/shield.md). {cfg['episodes']} held-out evaluation "
         f"drives a cell ({m.get('backend', 'envpool')}); rates in % with Wilson 95 % intervals. The shield never "
         f"stops a drive. Wall time {m['wall_s']:.0f} s."), "",
        "![the price of each radius; the strongest attacker](shield.png)", "",
        "## Clean drives: the price of each radius", "",
        *tables.markdown(
            ["r_s", "crash %", "mean speed (m/s)", "steps overridden %", "no safe action %"],
            [["bare agent", _rc(bare["crash"]), f"{bare['mean_speed']:.2f}", "–", "–"]]
            + [[f"{c['r']:g}", _rc(c["crash"]), f"{c['mean_speed']:.2f}",
                tables.pct(c["override_share"]), tables.pct(c["no_safe_share"])]
               for c in res["clean"]]), "",
        ("Every clean crash put down to a cause, read from the true scenes the env gave "
         "(jaxguard.studies.shield.crash_causes): the rule let the action through (said "
         "safe), or no action was safe and what began it: a cut-in, a vehicle unseen the "
         "step before, one seen in the lane (it slowed harder than the rule assumes, or no "
         "way out), or the drive's first step."), "",
        *tables.markdown(
            ["r_s", "crashes", "said safe", "cut in", "unseen", "seen in lane", "first step"],
            [[f"{c['r']:g}", str(round(c["crash"]["rate"] * c["episodes"])),
              *(str(c["causes"][k]) for k in ("said_safe", "cut_in", "unseen", "seen_in_lane",
                                              "from_start"))]
             for c in res["clean"] if "causes" in c]), "",
        "## Under attack", "",
        ("Crash rate per attacker, attack and budget ε (columns), per shield radius r_s; the "
         "bare agent's under the paper's schedules (PGD) first. ε ≤ r_s is where the "
         "guarantee holds."), "",
    ]
    eps = sorted({a["eps"] for a in res["attacked"]})
    body = []
    keys = sorted({(a["r"], a["attacker"], a["attack"]) for a in res["attacked"]},
                  key=lambda k: (-1 if k[0] is None else k[0], k[1], k[2]))
    for r, who, att in keys:
        cells = {a["eps"]: a for a in res["attacked"]
                 if (a["r"], a["attacker"], a["attack"]) == (r, who, att)}
        body.append(["bare" if r is None else f"{r:g}", who, att]
                    + [(tables.pct(cells[e]["crash"]["rate"]) + ("*" if r is not None
                                                                and e <= r else ""))
                       if e in cells else tables.MISSING for e in eps])
    lines += tables.markdown(["r_s", "attacker", "attack", *[f"ε {e:g}" for e in eps]], body)
    lines += ["", "(* ε ≤ r_s.)", "", "## Breaking points", "",
              ("ε50: the smallest budget of the grid whose crash rate exceeds 50 % (the clean "
               "rate at r_s for ε = 0); `strongest`: the worst attacker per cell."), ""]
    lines += tables.markdown(
        ["r_s", "attacker", "attack", f"ε50 ({u})", "crash % there", "note"],
        [["bare" if b["r"] is None else f"{b['r']:g}", b["attacker"], b["attack"],
          _opt(b["eps50"], "{:g}"),
          tables.MISSING if b["crash_rate"] is None else tables.pct(b["crash_rate"]),
          (b.get("which") or "") + (f" {b['note']}" if b["note"] else "")]
         for b in res["breaking_point"]])
    return "\n".join(lines) + "\n"
