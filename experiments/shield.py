"""The shield study: ``python -m experiments.shield --help``.

Parses the flags of :class:`jaxguard.studies.shield.ShieldConfig` (one per field, help from the
field docstrings), checks them, the policy, its scenario and its seeds before any work, runs
the study (:func:`jaxguard.studies.shield.run`) and writes results.json, clean.csv,
attacked.csv, shield.png and REPORT.md to --out; finished runs are cached in OUT/cache (a
killed study resumes). ``--quick`` runs every attacker on fewer drives, radii and budgets.
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

from jaxguard import cli, seeds, tables, threats
from jaxguard.studies import pipeline
from jaxguard.studies import shield as study
from jaxguard.studies.cache import CacheMismatch


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.shield",
                                formatter_class=cli.HelpFormatter,
                                description=inspect.cleandoc(study.__doc__))
    cli.add_dataclass_args(p, study.ShieldConfig, threat=tuple(threats.THREATS))
    cli.add_quick_flag(p, study.ShieldConfig.QUICK, "every attacker on fewer drives, radii "
                       "and budgets")
    p.add_argument("--out", type=Path, default=Path("results/shield"), help="output folder")
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    cfg, args = cli.config_from_argv(parser, study.ShieldConfig, argv, study.ShieldConfig.QUICK)
    cli.writable_or_exit(parser, args.out)
    policy, sha = cli.policy_or_exit(parser, cfg.policy)
    from jaxguard import shield

    try:
        shield.road_of(policy.scenario())
    except ValueError as e:
        parser.error(f"--policy: {e}")
    with cli.refused(parser, CacheMismatch, seeds.SeedOverlap):
        res = study.run(cfg, policy, args.out, policy_sha256=sha)
    u = res["meta"]["units"]
    b = res["bare"]
    print(f"bare agent: crash {tables.pct(b['crash']['rate'])} %, {b['mean_speed']:.2f} m/s")
    for c in res["clean"]:
        print(f"shield r_s {c['r']:g} {u}: crash {tables.pct(c['crash']['rate'])} % "
              f"{tables.ci(c['crash']['ci95'])}, {c['mean_speed']:.2f} m/s, overridden "
              f"{tables.pct(c['override_share'])} % of steps, no safe action "
              f"{tables.pct(c['no_safe_share'])} %")
    for bp in res["breaking_point"]:
        if bp["attacker"] == "strongest":
            print(f"strongest attacker, {bp['attack']}, r_s {bp['r']:g}: eps50 "
                  f"{'none' if bp['eps50'] is None else format(bp['eps50'], 'g')} {u}"
                  + (f" ({bp['which']})" if bp.get("which") else "")
                  + (f" — {bp['note']}" if bp["note"] else ""))
    pipeline.log(f"wrote {args.out}/REPORT.md and results.json in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
