"""Evaluate a driving policy: ``python -m experiments.evaluate --help``.

Prints the crash rate (Wilson 95 % interval), mean speed, episode length, return and the
action histogram over seeded 40-step episodes, on either backend. The episodes are the first
--episodes of the evaluation seed stream (``jaxguard.seeds``): the same scenes as a sweep's
clean condition with the same --seed and --slots. A policy whose checkpoint records training
or selection seeds in that range is refused unless --allow-seed-overlap is given.
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxguard import cli, envs, files, seeds
from jaxguard.cli import cli_errors
from jaxguard.studies import evaluate
from jaxguard.studies.evaluate import EvaluateConfig


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser_for(EvaluateConfig, "python -m experiments.evaluate",
                       backend=envs.BACKENDS)
    # the old spelling of --slots keeps working
    p.add_argument("--envs", dest="slots", type=int, help=argparse.SUPPRESS)
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli_errors(parser):
        cfg = cli.dataclass_from_args(EvaluateConfig, args).validate()
        try:  # the scenario is checked against the policy and the backend, before any work
            agent = evaluate.load(cfg)
        except FileNotFoundError as e:
            raise ValueError(str(e)) from None
    try:
        s = evaluate.run(cfg, agent)
    except seeds.SeedError as e:  # raised before any episode
        parser.error(str(e))
    lo, hi = s["crash_rate_ci95"]
    print(f"policy {s['policy']} on {cfg.backend}, {s['scenario']['id']}: {s['episodes']} "
          f"episodes of the evaluation stream (seed {cfg.seed}, slots {cfg.evaluation()}), "
          f"{s['wall_s']:.0f} s")
    print(f"  crash rate  {100 * s['crash_rate']:.1f} %  (95 % CI {100 * lo:.1f}-{100 * hi:.1f})")
    for key, unit in (("mean_speed", "m/s"), ("length", "steps"), ("return", "")):
        lo, hi = s[f"{key}_ci95"]
        print(f"  {key:<11} {s[key]:.2f} {unit}  (95 % CI {lo:.2f}-{hi:.2f})")
    print("  actions     " + "  ".join(f"{a} {100 * v:.1f}%" for a, v in s["action_hist"].items()))
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        files.atomic_write(cfg.out, json.dumps(s, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
