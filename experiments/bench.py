"""Throughput benchmark (not a test): ``python -m experiments.bench --help``.

Measures, in one run, environment steps/s of raw highway-env (the peer: a single
``gym.make`` env), our highway-env ``VecEnv`` (1 slot, and N slots over one worker per core),
envpool at 1 and many slots, and PPO training steps/s (rollout + update, after compilation).
Reports medians of ``--repeats`` runs and the ratios, and writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from jaxguard import cli


def _env_rate(make, steps: int, repeats: int, seed: int = 0) -> list[float]:
    rates = []
    rng = np.random.default_rng(seed)
    for _ in range(repeats):
        env = make()
        env.reset()
        acts = rng.integers(0, 5, (steps, env.num_envs))
        t0 = time.perf_counter()
        for a in acts:
            env.step(a)
        rates.append(steps * env.num_envs / (time.perf_counter() - t0))
        env.close()
    return rates


class _RawGym:
    """The peer: highway-env's own env, stepped by hand with its own reset on episode end."""

    num_envs = 1

    def __init__(self):
        import gymnasium as gym
        import highway_env  # noqa: F401

        from jaxguard import envs

        self.env = gym.make(envs.ENV_ID, config=envs.HIGHWAY_CONFIG)

    def reset(self):
        self.env.reset(seed=0)

    def step(self, a):
        _, _, te, tr, _ = self.env.step(int(a[0]))
        if te or tr:
            self.env.reset()

    def close(self):
        self.env.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__,
                                formatter_class=cli.HelpFormatter)
    p.add_argument("--repeats", type=int, default=3, help="runs per measurement (median quoted)")
    p.add_argument("--highway-steps", type=int, default=150,
                   help="vector steps per highway-env measurement")
    p.add_argument("--envpool-steps", type=int, default=2000,
                   help="vector steps per envpool measurement")
    p.add_argument("--ppo-updates", type=int, default=15,
                   help="PPO updates timed (32 envs × 64 steps each), after one warm-up update")
    p.add_argument("--out", type=Path, default=Path("experiments/results/bench.json"),
                   help="JSON output path")
    args = p.parse_args(argv)
    for name in ("repeats", "highway_steps", "envpool_steps", "ppo_updates"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        p.error(f"--out {str(args.out)!r}: {e}")

    from jaxguard import envs, files

    res = {"meta": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "machine": platform.machine()}, "env_steps_per_s": {}}
    cases = [
        ("highway-env raw gym.make, 1 env", _RawGym, args.highway_steps),
        ("highway-env VecEnv, 1 slot", lambda: envs.make_vec_env("highway-env", 1, 0),
         args.highway_steps),
        ("highway-env VecEnv, 8 slots / 2 workers",
         lambda: envs.make_vec_env("highway-env", 8, 0, workers=2), args.highway_steps // 4),
        ("envpool VecEnv, 1 slot", lambda: envs.make_vec_env("envpool", 1, 0), args.envpool_steps),
        ("envpool VecEnv, 16 slots", lambda: envs.make_vec_env("envpool", 16, 0),
         args.envpool_steps // 4),
        ("envpool VecEnv, 64 slots", lambda: envs.make_vec_env("envpool", 64, 0),
         args.envpool_steps // 8),
    ]
    for name, make, steps in cases:
        rates = _env_rate(make, max(steps, 1), args.repeats)
        res["env_steps_per_s"][name] = {"median": float(np.median(rates)), "runs": rates}
        print(f"{name:<42} {np.median(rates):>10.1f} steps/s")
    r = res["env_steps_per_s"]
    raw = r["highway-env raw gym.make, 1 env"]["median"]
    res["ratios"] = {
        "envpool 1 slot / highway-env raw": r["envpool VecEnv, 1 slot"]["median"] / raw,
        "envpool 64 slots / highway-env 8 slots 2 workers":
            r["envpool VecEnv, 64 slots"]["median"]
            / r["highway-env VecEnv, 8 slots / 2 workers"]["median"],
        "highway-env VecEnv 1 slot / raw": r["highway-env VecEnv, 1 slot"]["median"] / raw,
    }

    from jaxguard import ppo

    rates = []
    for rep in range(args.repeats):
        cfg = ppo.PPOConfig(total_steps=32 * 64 * (args.ppo_updates + 1), eval_every=0,
                            seed=rep)
        _, hist = ppo.train(cfg, progress=False)
        span = hist[-1]["wall_s"] - hist[0]["wall_s"]  # excludes the compiling first update
        rates.append(cfg.batch_size * (len(hist) - 1) / span)
    res["ppo_train_steps_per_s"] = {"median": float(np.median(rates)), "runs": rates,
                                    "config": "envpool, 32 envs x 64 steps, 10 epochs x 4 "
                                              "minibatches, 2x256 actor + 2x256 critic"}
    print(f"{'PPO training (envpool, rollout + update)':<42} {np.median(rates):>10.1f} steps/s")
    for k, v in res["ratios"].items():
        print(f"ratio {k}: {v:.1f}")
    files.atomic_write(args.out, json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
