"""The robust-perception seeds against the targets of issue 25 (the robust base policy alone):
held-out clean driving (highway-env and envpool, 500 drives each) and ε50 under the perception
threat model (the sweep's breaking point read off the curve, 500 drives a cell), beside the
shipped and the SA-PPO policy under the same protocol; the median of the three seeds.
Usage: python -m experiments.analysis.robust_perception_summary [DIR]
(default: experiments/results/robust_perception). Writes DIR/summary.json and prints the
README's table."""

import csv
import json
import statistics
import sys
from pathlib import Path

DEFAULT = Path(__file__).resolve().parents[1] / "results" / "robust_perception"
ATTACKS = ("brake", "speed", "lane_change")


def eps50(folder: Path) -> dict:
    out = {}
    for row in csv.DictReader((folder / "breaking_point.csv").open()):
        v = row["eps50_interp"]
        out[row["attack"]] = {"eps50": float(v) if v else None,
                              "ci95": [float(row["eps50_interp_lo"] or "nan"),
                                       float(row["eps50_interp_hi"] or "nan")] if v else None,
                              "note": row["note"]}
    return out


def clean(path: Path) -> dict | None:
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    return {"crash_rate": d["crash_rate"], "crash_rate_ci95": d["crash_rate_ci95"],
            "mean_speed": d["mean_speed"], "episodes": d["episodes"]}


def weakest(e: dict) -> float | None:
    v = [x["eps50"] for x in e.values() if x["eps50"] is not None]
    return min(v) if v else None


def main(argv=None) -> dict:
    """Reads the folder ``argv[0]`` (default :data:`DEFAULT`), writes its summary.json and
    prints the table; returns the summary."""
    argv = sys.argv[1:] if argv is None else list(argv)
    D = Path(argv[0]) if argv else DEFAULT
    rows = {}
    for name in ("shipped", "robust", "s0", "s1", "s2", "s0_last", "s1_last", "s2_last"):
        sw = D / f"sweep_{name}"
        if not (sw / "breaking_point.csv").exists():
            continue
        seed = name.split("_")[0]
        suffix = "_last" if name.endswith("_last") else ""
        rows[name] = {"eps50": eps50(sw), "weakest_eps50": weakest(eps50(sw)),
                      "highway_env": clean(D / f"{seed}{suffix}_highway_env.json"),
                      "envpool": clean(D / f"{seed}{suffix}_envpool.json")}
    ship = rows["shipped"]["eps50"]
    for r in rows.values():
        r["ratio_to_shipped"] = {a: (r["eps50"][a]["eps50"] / ship[a]["eps50"]
                                     if r["eps50"][a]["eps50"] and ship[a]["eps50"] else None)
                                 for a in ATTACKS}
        w = r["weakest_eps50"]
        r["weakest_ratio"] = w / rows["shipped"]["weakest_eps50"] if w else None


    def med(names, get):
        v = [get(rows[n]) for n in names if n in rows]
        v = [x for x in v if x is not None]
        return statistics.median(v) if len(v) == 3 else None


    best = ("s0", "s1", "s2")
    median = {"highway_env_crash_rate": med(best, lambda r: r["highway_env"]["crash_rate"]
                                            if r["highway_env"] else None),
              "highway_env_mean_speed": med(best, lambda r: r["highway_env"]["mean_speed"]
                                            if r["highway_env"] else None),
              "weakest_eps50": med(best, lambda r: r["weakest_eps50"]),
              "weakest_ratio": med(best, lambda r: r["weakest_ratio"]),
              **{f"{a}_eps50": med(best, lambda r, a=a: r["eps50"][a]["eps50"]) for a in ATTACKS}}
    targets = {
        "speed >= 25 m/s (highway-env, median)": (median["highway_env_mean_speed"] or 0) >= 25,
        "clean crashes <= 5 % (highway-env, median)": (median["highway_env_crash_rate"] or 1) <= 0.05,
        "eps50 >= 10x the shipped policy's (weakest attack, median)":
            (median["weakest_ratio"] or 0) >= 10,
    }
    (D / "summary.json").write_text(json.dumps({"policies": rows, "median_of_seeds": median,
                                                "targets": targets}, indent=1) + "\n")


    def f(x, p=2):
        return "–" if x is None else f"{x:.{p}f}"


    print("| policy | highway-env crash % | m/s | envpool crash % | m/s | eps50 brake / speed / "
          "lane change (m, m/s) | weakest / shipped's |")
    print("|---|---|---|---|---|---|---|")
    for n, r in rows.items():
        he, ep = r["highway_env"], r["envpool"]
        e = " / ".join(f(r["eps50"][a]["eps50"]) if r["eps50"][a]["eps50"] else "> 20"
                       for a in ATTACKS)
        print(f"| {n} | {f(he and 100 * he['crash_rate'], 1)} | {f(he and he['mean_speed'])} | "
              f"{f(ep and 100 * ep['crash_rate'], 1)} | {f(ep and ep['mean_speed'])} | {e} | "
              f"{f(r['weakest_ratio'])}× |")
    print("median of s0-s2:", {k: None if v is None else round(v, 3) for k, v in median.items()})
    for k, v in targets.items():
        print(("met" if v else "MISSED") + ":", k)
    return {"policies": rows, "median_of_seeds": median, "targets": targets}


if __name__ == "__main__":
    main()
