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
import time
from pathlib import Path

from jaxguard import cli, envs, files, rollouts, seeds


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Greedy evaluation of a policy checkpoint (or a baseline policy) on "
        "highway-fast-v0 with 40-step episodes. highway-env runs about 30-60 env-steps/s on "
        "2 cores (500 episodes of a good policy: about 8 minutes); envpool about 20k.",
        formatter_class=cli.HelpFormatter)
    p.add_argument("--policy", default="shipped",
                   help="a .msgpack checkpoint, 'shipped', 'robust', sb3:PATH.zip (a Stable-Baselines3 "
                   "agent), or a baseline: "
                   + ", ".join(rollouts.BASELINES))
    p.add_argument("--backend", default="envpool", choices=envs.BACKENDS,
                   help="simulator: envpool (fast C++ port) or highway-env (the reference)")
    cli.add_scenario_flags(p)
    p.add_argument("--episodes", type=int, default=1000,
                   help="episodes: the first ones of the evaluation seed stream")
    p.add_argument("--slots", "--envs", dest="slots", type=int, default=seeds.WIDTH,
                   help="the seed stream's width W: slot j is seeded first + j and keeps "
                   "episodes j, j + W, ... of the stream; the same on both backends. Like "
                   "--seed, it changes which episodes are evaluated (--envs: its old name)")
    p.add_argument("--workers", type=int, default=None,
                   help="highway-env worker processes (default: one per core); changes no "
                   "number")
    p.add_argument("--seed", type=int, default=0,
                   help=f"user seed s of the evaluation stream: slots seeded "
                   f"{seeds.STREAMS['evaluation']:_} + s * {seeds.SPAN:_} + j (jaxguard.seeds)")
    p.add_argument(seeds.FLAG, action="store_true",
                   help="evaluate even if the policy's checkpoint says it was trained or "
                   "selected on these slot seeds (its scenes are then not held out)")
    p.add_argument("--out", type=Path, default=None, help="also write the summary as JSON here")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("episodes", "slots", "workers"):
        v = getattr(args, name)
        if v is not None and v < 1:
            parser.error(f"--{name} must be >= 1, got {v}")
    try:
        evaluation = seeds.stream_range("evaluation", args.seed, args.slots)
    except ValueError as e:
        parser.error(f"--seed / --slots: {e}")
    config = None
    try:  # the scenario is checked against the policy and the backend here, before any work
        if args.policy in rollouts.BASELINES:
            act, label = rollouts.make_actor(args.policy, args.seed)
            scn = envs.scenario(args.env_id, envs.parse_overrides(args.env_config))
        else:
            from jaxguard.policy import load_agent

            policy, scn = load_agent(args.policy, args.env_id, args.env_config)
            act, label, config = rollouts.greedy_policy(policy), args.policy, policy.config
        envs.check_scenario_backend(scn, args.backend)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    used = {"evaluation": evaluation}
    if config is None:  # a fixed rule: it was trained on nothing
        seed_meta = {k: r.as_list() for k, r in used.items()}
    else:
        try:
            seed_meta = seeds.check_policy(config, used, allow=args.allow_seed_overlap)
        except seeds.SeedOverlap as e:
            parser.error(str(e))
    t0 = time.time()
    rec = rollouts.stream_episodes(args.backend, act, args.episodes, seed=evaluation.first,
                                   slots=args.slots, workers=args.workers, progress="episodes",
                                   scenario=scn)
    s = rollouts.summarize(rec)
    s.update(policy=label, backend=args.backend, scenario=scn.as_dict(), seed=args.seed,
             slots=args.slots,
             seeds=seed_meta, wall_s=time.time() - t0)
    lo, hi = s["crash_rate_ci95"]
    print(f"policy {label} on {args.backend}, {scn.id}: {s['episodes']} episodes of the "
          "evaluation "
          f"stream (seed {args.seed}, slots {evaluation}), {s['wall_s']:.0f} s")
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
