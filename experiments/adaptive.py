"""Security evaluation against adaptive attackers: ``python -m experiments.adaptive --help``.

Parses the flags of :class:`jaxguard.studies.security.SecurityConfig` (one per field, help from
the field docstrings), checks them and the policy (its training seeds included: a policy
trained or selected on the study's seed streams is refused unless --allow-seed-overlap) before
any work, runs the study (:func:`jaxguard.studies.security.run`) and writes results.json,
curves.csv, security_curves.png and REPORT.md to --out.
"""

from __future__ import annotations

import argparse
import sys

from jaxguard import cli, executors, seeds, threats
from jaxguard.studies import cache, pipeline, security


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser_for(security.SecurityConfig, "python -m experiments.adaptive",
                       threat=tuple(threats.THREATS))
    cli.add_quick_flag(p, security.SecurityConfig.QUICK, "a small run in under a minute")
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    cfg, _ = cli.config_from_argv(parser, security.SecurityConfig, argv,  # --quick's grid
                                  lambda a: security.SecurityConfig.quick(a.threat))
    policy, _ = cli.policy_or_exit(parser, cfg.policy)
    try:  # Ray missing or a cluster that cannot be reached: exit 2 before any work or file
        ex = executors.make(cfg.executor, cfg.workers, cfg.ray_address)
    except executors.ExecutorError as e:
        parser.error(str(e))
    try:
        cli.writable_or_exit(parser, cfg.out, "--out:")
        with cli.refused(parser, seeds.SeedError, cache.CacheMismatch):  # before any work
            res = security.run(cfg, policy, cfg.out, log=pipeline.log, executor=ex)
    finally:
        ex.close()
    print(f"wrote {cfg.out}/REPORT.md in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
