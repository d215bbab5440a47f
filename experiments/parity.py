"""Backend parity study, envpool vs highway-env: ``python -m experiments.parity --help``.

Parses the flags of :class:`jaxguard.studies.parity.ParityConfig`, checks them (and the agent's
checkpoint) before any work, runs the same policies on the same slot seeds on both backends
(:func:`jaxguard.studies.parity.run`, finished runs cached in OUT/cache) and writes
parity.json, PARITY.md and parity.png to --out.
"""

from __future__ import annotations

import argparse
import sys

from jaxguard import cli, rollouts
from jaxguard.studies import parity


def build_parser() -> argparse.ArgumentParser:
    return cli.parser_for(parity.ParityConfig, "python -m experiments.parity")


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = cli.dataclass_from_args(parity.ParityConfig, args)
        if "agent" in cfg.policies:
            rollouts.make_actor(cfg.policy)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    cli.writable_or_exit(parser, cfg.out, "--out:")
    res = parity.run(cfg, cache_dir=cfg.out / "cache")
    print(parity.write_report(res, cfg.out).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
