"""The certified guard: ``python -m experiments.certify --help``.

Parses the flags of :class:`jaxguard.studies.certify.CertifyConfig` (one per field, help from
the field docstrings), checks them, the policy and its seeds before any work, runs the study
(:func:`jaxguard.studies.certify.run`) and writes results.json, certify.png and REPORT.md to
--out; finished runs are cached in OUT/cache (a killed study resumes). ``--quick`` runs every
run and attacker on fewer drives and draws (under three minutes on two cores).
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

from jaxguard import cli, seeds, tables, threats
from jaxguard.studies import certify, pipeline
from jaxguard.studies.cache import CacheMismatch


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.certify",
                                formatter_class=cli.HelpFormatter,
                                description=inspect.cleandoc(certify.__doc__))
    cli.add_dataclass_args(p, certify.CertifyConfig, threat=tuple(threats.THREATS))
    cli.add_quick_flag(p, certify.CertifyConfig.QUICK, "every run and attacker on fewer drives "
                       "and draws, in under three minutes")
    p.add_argument("--out", type=Path, default=Path("results/certify"), help="output folder")
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    cfg, args = cli.config_from_argv(parser, certify.CertifyConfig, argv,
                                     certify.CertifyConfig.QUICK)
    cli.writable_or_exit(parser, args.out)
    policy, sha = cli.policy_or_exit(parser, cfg.policy)
    with cli.refused(parser, CacheMismatch, seeds.SeedOverlap):
        res = certify.run(cfg, policy, args.out, policy_sha256=sha)
    u = res["meta"]["units"]
    sm = res["smoothed"]
    print(f"base: crash {tables.pct(res['base']['crash']['rate'])} %, "
          f"{res['base']['mean_speed']:.2f} m/s; smoothed (no guard): crash "
          f"{tables.pct(sm['crash']['rate'])} %, {sm['mean_speed']:.2f} m/s; steps abstaining "
          f"{100 * sm['radii']['abstain_share']:.1f} %")
    for c in res["clean_curve"]:
        print(f"r {c['r']:g} {u}: clean stop {tables.pct(c['stop']['rate'])} %, guarded crash "
              f"{tables.pct(c['crash']['rate'])} %")
    for a in res["attacked"]:
        print(f"{a['attacker']} {a['attack']} @ {a['eps']:g}: crash {tables.pct(a['crash']['rate'])}"
              f" % unguarded, guarded {tables.pct(a['guarded']['crash']['rate'])} % (clean "
              f"{tables.pct(a['clean_guarded']['crash']['rate'])}), stop "
              f"{tables.pct(a['guarded']['stop']['rate'])} %")
    for part in res.get("conservative") or ():
        for a in [{"attacker": "clean", "attack": "", **part["clean"]}, *part["attacked"]]:
            print(f"conservative r {part['r']:g}: {a['attacker']} {a['attack']}: crash "
                  f"{tables.pct(a['crash']['rate'])} %, {a['mean_speed']:.2f} m/s, cautious "
                  f"{tables.pct(a['cautious_share'])} % of steps")
    pipeline.log(f"wrote {args.out}/REPORT.md and results.json in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
