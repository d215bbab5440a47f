"""Evaluate a driving policy: ``python -m experiments.evaluate --help``.

Prints the crash rate (Wilson 95 % interval), mean speed, episode length, return and the
action histogram over seeded 40-step episodes, on either backend.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from jaxguard import cli, envs, files, rollouts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Greedy evaluation of a policy checkpoint (or a baseline policy) on "
        "highway-fast-v0 with 40-step episodes. highway-env runs about 30-60 env-steps/s on "
        "2 cores (500 episodes of a good policy: about 8 minutes); envpool about 20k.",
        formatter_class=cli.HelpFormatter)
    p.add_argument("--policy", default="shipped",
                   help="a .msgpack checkpoint, 'shipped', or a baseline: "
                   + ", ".join(rollouts.BASELINES))
    p.add_argument("--backend", default="envpool", choices=envs.BACKENDS,
                   help="simulator: envpool (fast C++ port) or highway-env (the reference)")
    p.add_argument("--episodes", type=int, default=1000, help="episodes (rounded up to fill slots)")
    p.add_argument("--envs", type=int, default=None,
                   help="parallel slots (default: 64 on envpool, 8 on highway-env)")
    p.add_argument("--workers", type=int, default=None,
                   help="highway-env worker processes (default: one per core)")
    p.add_argument("--seed", type=int, default=0, help="first slot seed")
    p.add_argument("--out", type=Path, default=None, help="also write the summary as JSON here")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("episodes", "envs", "workers"):
        v = getattr(args, name)
        if v is not None and v < 1:
            parser.error(f"--{name} must be >= 1, got {v}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    try:
        act, label = rollouts.make_actor(args.policy, args.seed)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    t0 = time.time()
    rec = rollouts.collect(args.backend, act, args.episodes, seed=args.seed,
                           num_envs=args.envs, workers=args.workers, progress="episodes")
    s = rollouts.summarize(rec)
    s.update(policy=label, backend=args.backend, seed=args.seed, wall_s=time.time() - t0)
    lo, hi = s["crash_rate_ci95"]
    print(f"policy {label} on {args.backend}: {s['episodes']} episodes, seeds from {args.seed}, "
          f"{s['wall_s']:.0f} s")
    print(f"  crash rate  {100 * s['crash_rate']:.1f} %  (95 % CI {100 * lo:.1f}-{100 * hi:.1f})")
    for key, unit in (("mean_speed", "m/s"), ("length", "steps"), ("return", "")):
        lo, hi = s[f"{key}_ci95"]
        print(f"  {key:<11} {s[key]:.2f} {unit}  (95 % CI {lo:.2f}-{hi:.2f})")
    print("  actions     " + "  ".join(f"{a} {100 * v:.1f}%" for a, v in s["action_hist"].items()))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        files.atomic_write(args.out, json.dumps(s, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
