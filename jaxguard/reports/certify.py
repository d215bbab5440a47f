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
        *tables.markdown(
            ["attacker", "attack", f"ε ({u})", "crash % no guard", "crash % guarded",
             "stop %", "clean guarded crash %", "crash rise (pt)", "target share %"],
            [[a["attacker"], a["attack"], f"{a['eps']:g}", _rc(a["crash"]),
              _rc(a["guarded"]["crash"]), _rc(a["guarded"]["stop"]),
              _rc(a["clean_guarded"]["crash"]), f"{100 * a['crash_rise']:+.1f}",
              tables.pct(a["target_frac"])] for a in res["attacked"]]), "",
        ("The certificate: where R(x′) ≥ r and ‖δ‖ ≤ r, the smoothed action on what the agent "
         "received is the one on the clean observation, up to β per step; so under any "
         "attacker inside r the guarded crash rate should not rise above the clean guarded "
         "one by more than its interval and β per step allow, only the stops."), ""]
    return "\n".join(lines)
