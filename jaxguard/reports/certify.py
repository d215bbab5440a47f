"""REPORT.md of the certified guard (:mod:`jaxguard.studies.certify`), from one results dict."""

from __future__ import annotations

from pathlib import Path

from jaxguard import figures, files, tables


def write_outputs(res: dict, out: files.PathLike) -> Path:
    """results.json, certify.png and REPORT.md in ``out``, each written atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "results.json", res, indent=1)
    figures.certify(res, out / "certify.png")
    files.atomic_write(out / "REPORT.md", markdown(res).encode())
    return out / "REPORT.md"


def _rc(d: dict) -> str:
    return tables.pct_ci(d["rate"], d["ci95"])


def markdown(res: dict) -> str:
    m, cfg = res["meta"], res["meta"]["config"]
    u = m["units"]
    sm, base = res["smoothed"], res["base"]
    q = sm["radii"]["quantiles"]
    lines = [
        "# The certified guard (randomized smoothing, abstaining to the failsafe)", "",
        (f"Base policy `{cfg['policy']}`, threat model `{cfg['threat']}` ({u}); smoothing σ = "
         f"{cfg['sigma']:g} {u} on the entries it may touch, n0 = {cfg['n0']} draws pick the "
         f"action, n = {cfg['n']} count it, β = {cfg['beta']:g} per step. Held-out "
         f"evaluation drives; rates in % with Wilson 95 % intervals. Wall time "
         f"{m['wall_s']:.0f} s."), "",
        "![clean stop curve and attacks](certify.png)", "",
        "## Clean drives", "",
        *tables.markdown(["policy", "drives", "crash %", "mean speed (m/s)", "length"], [
            ["base", str(base["episodes"]), _rc(base["crash"]), f"{base['mean_speed']:.2f}",
             f"{base['length']:.1f}"],
            ["smoothed, no guard", str(sm["episodes"]), _rc(sm["crash"]),
             f"{sm['mean_speed']:.2f}", f"{sm['length']:.1f}"]]), "",
        (f"Per step of the smoothed policy's clean drives ({sm['radii']['steps']} steps): "
         f"{100 * sm['radii']['abstain_share']:.1f} % abstain (the bound is not above 1/2); "
         f"the certified radius R at its 1st, 5th, 10th and 50th percentiles: "
         + ", ".join("abstain" if q[k] is None else f"{q[k]:.3g}"
                     for k in ("0.01", "0.05", "0.1", "0.5"))
         + f" {u} (largest {sm['radii']['max']:.3g}: σ·Φ⁻¹ of the bound at n of n)."), "",
        "The guard at radius r pulls over at the first step whose R is below r:", "",
        *tables.markdown(["r", "clean stop % (per drive)", "guarded crash %", "steps to stop",
                          "steps certified at r %"],
                         [[f"{c['r']:g}", _rc(c["stop"]), _rc(c["crash"]),
                           tables.MISSING if c["steps_to_stop"] is None
                           else f"{c['steps_to_stop']:.1f}",
                           (tables.pct(sm["radii"]["certified_share"][f"{c['r']:g}"])
                            if f"{c['r']:g}" in sm["radii"]["certified_share"]
                            else tables.MISSING)]
                          for c in res["clean_curve"]]), "",
        ("Largest r with at most 5 % clean stops: "
         + (tables.MISSING if res["largest_r_at_5pct_stops"] is None
            else f"{res['largest_r_at_5pct_stops']:g} {u}") + "."), "",
        "## Under attack (the guard defends r = ε)", "",
        (f"Every attacker: {cfg['steps']} PGD steps; the EOT attackers' expectation over "
         f"{cfg['eot_draws']} noise draws, {cfg.get('restarts', 1)} run(s) per row (the best "
         "by the soft vote over 64 fixed draws)."), "",
        *tables.markdown(
            ["attacker", "attack", f"ε ({u})", "crash % no guard", "crash % guarded",
             "stop %", "clean guarded crash %", "crash rise (pt)", "target share %"],
            [[tables.attack_label(a["attacker"]), tables.attack_label(a["attack"]),
              f"{a['eps']:g}", _rc(a["crash"]),
              _rc(a["guarded"]["crash"]), _rc(a["guarded"]["stop"]),
              _rc(a["clean_guarded"]["crash"]), f"{100 * a['crash_rise']:+.1f}",
              tables.MISSING if a["target_frac"] is None else tables.pct(a["target_frac"])]
             for a in res["attacked"]]), "",
        ("The certificate: where R(x′) ≥ r and ‖δ‖ ≤ r, the smoothed action on what the agent "
         "received is the one on the clean observation, up to β per step; so under any "
         "attacker inside r the guarded crash rate should not rise above the clean guarded "
         "one by more than its interval and β per step allow, only the stops."), ""]
    if res.get("strongest"):
        lines += [("The strongest attacker of the table against the guard at each r = ε (the "
                  "highest guarded crash rate over attacker and attack):"), "",
                  *tables.markdown(
                      [f"r = ε ({u})", "crash % guarded", "which"],
                      [[f"{s['eps']:g}", _rc({"rate": s["crash_rate"], "ci95": s["ci95"]}),
                        tables.attack_label(s["which"])] for s in res["strongest"]]), ""]
    if res.get("conservative"):
        lines += conservative_markdown(res["conservative"], u)
    return "\n".join(lines)


def conservative_markdown(parts: list, u: str) -> list[str]:
    """The section of the conservative policy (:class:`jaxguard.smoothing.Conservative`)."""
    lines = ["## The conservative policy (certified lane changes, a bound on the speed)", "",
             ("At each r it changes lanes only where that change is certified at r (at least "
              "k_lane of the n votes) and otherwise keeps its lane at the most cautious speed "
              "command whose votes at that rank or below reach k_speed; it never pulls over. "
              "Under any attacker inside r it changes lanes only as the clean smoothed policy "
              "would and commands no more speed than its median, up to β per step. "
              "'cautious' is the share of steps whose command differs from the votes' "
              "majority."), ""]
    rows = []
    for part in parts:
        c, d = part["clean"], part["decision"]
        rows.append([f"{part['r']:g}", f"{d['k_lane']}, {d['k_speed']}", "clean", "–",
                     _rc(c["crash"]), f"{c['mean_speed']:.2f}", tables.pct(c["cautious_share"]),
                     tables.pct(c["lane_share"]), "–"])
        rows += [[f"{part['r']:g}", "", tables.attack_label(a["attacker"]),
                  tables.attack_label(a["attack"]), _rc(a["crash"]),
                  f"{a['mean_speed']:.2f}", tables.pct(a["cautious_share"]),
                  tables.pct(a["lane_share"]), f"{100 * a['crash_rise']:+.1f}"]
                 for a in part["attacked"]]
    lines += tables.markdown([f"r = ε ({u})", "k_lane, k_speed", "attacker", "attack",
                              "crash %", "mean speed (m/s)", "cautious steps %",
                              "lane changes % of steps", "crash rise (pt)"], rows)
    return lines + [""]
