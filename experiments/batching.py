"""Attack batching as a study: ``python -m experiments.batching --help``.

Parses the flags of :class:`jaxguard.studies.batching.BatchingConfig` (one per field, help from
the field docstrings), checks them and that every contender asked for is installed before any
work, runs the study (:func:`jaxguard.studies.batching.run`) and writes results.json,
batching.png and REPORT.md to --out. ``--quick`` asks the same questions on fewer points (under
two minutes on two cores).
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

from jaxguard import cli, files
from jaxguard.studies import batching, pipeline


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.batching",
                                formatter_class=cli.HelpFormatter,
                                description=inspect.cleandoc(batching.__doc__))
    cli.add_dataclass_args(p, batching.BatchingConfig)
    cli.add_quick_flag(p, batching.BatchingConfig.QUICK, "the same questions on fewer points, "
                       "in under two minutes")
    p.add_argument("--out", type=Path, default=Path("results/batching"), help="output folder")
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    cfg, args = cli.config_from_argv(parser, batching.BatchingConfig, argv,
                                     batching.BatchingConfig.QUICK)
    with pipeline.cli_errors(parser):  # a bad field or a missing contender: exit 2, named
        batching.validate(cfg)
        missing = batching.missing_contenders(cfg.contenders)
        if missing:
            raise pipeline.ConfigError("contenders", " not installed: " + "; ".join(
                f"{n}: {how}" for n, how in missing.items()))
    cli.writable_or_exit(parser, args.out)
    import jaxguard
    from jaxguard.policy import SHIPPED_POLICY

    res = batching.run(cfg, jaxguard.load_policy(), args.out,
                       policy_sha256=files.sha256(SHIPPED_POLICY))
    pipeline.log(f"wrote {args.out}/REPORT.md and results.json in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
