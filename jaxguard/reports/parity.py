"""PARITY.md of the backend parity study (:mod:`jaxguard.studies.parity`): the per-policy
statistics of both backends and their differences, the wall times and the reset-observation
features, from one results dict (what its parity.json holds)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from jaxguard import envs, figures, files, tables


def write_outputs(res: dict[str, Any], out: files.PathLike) -> Path:
    """parity.json, PARITY.md (:func:`write_markdown`) and parity.png of the study's results in
    the folder ``out`` (created if needed), each written atomically; returns PARITY.md's
    path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "parity.json", res, indent=2)
    write_markdown(res, out / "PARITY.md")
    figures.parity(res, out / "parity.png")
    return out / "PARITY.md"


def markdown(res: dict[str, Any]) -> str:
    """PARITY.md: the per-policy statistics of both backends and their differences, the wall
    times, and the reset-observation features."""
    m = res["meta"]
    scn = m.get("scenario") or envs.PAPER_SCENARIO.as_dict()
    lines = [f"# Backend parity: envpool {scn['envpool']} vs highway-env {scn['id']}", "",
             (f"Same slot seeds from {m['seed']}; envpool {m['episodes']['envpool']} episodes "
              f"per policy, highway-env {m['episodes']['highway-env']}; agent = "
              f"`{m['agent']}`. Differences are envpool − highway-env with 95 % intervals "
              "(crash rate: Newcombe; means: Welch). ✓ = the interval contains 0."), "",
             "| policy | statistic | envpool | highway-env | difference [95 % CI] | |",
             "|---|---|---|---|---|---|"]
    for name, c in res["policies"].items():
        for key, scale, fmt in (("crash_rate", 100, "{:.1f} %"), ("mean_speed", 1, "{:.2f}"),
                                ("length", 1, "{:.2f}"), ("return", 1, "{:.2f}")):
            s = c[key]
            lo, hi = s["ci95"]
            lines.append(f"| {name} | {key} | {fmt.format(scale * s['fast'])} | "
                         f"{fmt.format(scale * s['ref'])} | {scale * s['diff']:+.2f} "
                         f"[{scale * lo:+.2f}, {scale * hi:+.2f}] | {'✓' if s['agree'] else '✗'} |")
    lines += ["", "Wall time (s): " + ", ".join(f"{k} {v}" for k, v in m["wall_s"].items()), "",
              "## Observation features at reset (each seeded scene once)", "",
              *tables.markdown(
                  ["row", "feature", "envpool mean", "highway-env mean", "difference [95 % CI]",
                   "KS", "KS p"],
                  [[str(r["row"]), r["feature"], f"{r['fast_mean']:.4f}", f"{r['ref_mean']:.4f}",
                    f"{r['diff']:+.4f} [{r['ci95'][0]:+.4f}, {r['ci95'][1]:+.4f}]",
                    f"{r['ks']:.3f}", f"{r['ks_p']:.3g}"] for r in res["reset_obs"]])]
    n_bad = sum(not r["agree"] for r in res["reset_obs"])
    lines += ["", (f"{n_bad} of {len(res['reset_obs'])} reset features have a mean-difference "
                   "interval excluding 0 (about 1 is expected by chance at 95 %).")]
    return "\n".join(lines) + "\n"


def write_markdown(res: dict[str, Any], path: files.PathLike) -> Path:
    """:func:`markdown` to ``path``, atomically."""
    return files.atomic_write(path, markdown(res))
