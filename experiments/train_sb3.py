"""Train a small Stable-Baselines3 PPO agent on jaxguard's highway-fast: ``python -m
experiments.train_sb3 --help``.

The agent a researcher would bring: SB3's PPO ``MlpPolicy`` on ``highway-fast-v0`` with
jaxguard's observation (Kinematics x, y, vx, vy of 5 vehicles, ``jaxguard.envs.HIGHWAY_CONFIG``)
and highway-env's own training recipe for it (its ``scripts/sb3_highway_ppo.py``: two layers of
256, γ = 0.8, lr 5e-4, batches of 64, 10 epochs), saved as SB3 saves it. Then
``python -m experiments.sweep --policy sb3:OUT.zip --quick`` attacks and guards it
(``docs/sb3.md``). Needs the extra: ``pip install -e ".[sb3]"``.

SB3 seeds env i of its vector env with ``seed + i`` once and lets its RNG run on, so the agent
trains on the scenes of slot seeds ``[seed, seed + envs)``: with the default seed 0 they lie
below every jaxguard evaluation stream (``jaxguard.seeds``; the first starts at 10 000 000).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jaxguard import cli, envs, seeds


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train_sb3", description=(
        "Train SB3 PPO (MlpPolicy) on highway-fast-v0 with jaxguard's observation and save "
        "the model zip, for --policy sb3:OUT.zip on every jaxguard command."),
        formatter_class=cli.HelpFormatter)
    p.add_argument("--timesteps", type=int, default=20_000,
                   help="environment steps of training (about 3 minutes per 10 000 on one core)")
    p.add_argument("--envs", type=int, default=4,
                   help="envs of SB3's vector env, each in its own process when more than one")
    p.add_argument("--seed", type=int, default=0,
                   help="SB3's seed: env i trains on the scenes of slot seed SEED + i; must "
                   "keep them below the first jaxguard stream")
    p.add_argument("--layers", default="256,256",
                   help="widths of the policy's and the value function's hidden layers")
    p.add_argument("--out", type=Path, default=Path("results/sb3_ppo.zip"),
                   help="where to write the model zip (SB3's format)")
    return p


def _layers(parser, text: str) -> list[int]:
    try:
        widths = [int(w) for w in text.split(",") if w.strip()]
    except ValueError:
        widths = []
    if not widths or min(widths) < 1:
        parser.error(f"--layers must be a comma list of widths >= 1, got {text!r}")
    return widths


def make_env():
    """highway-fast-v0 with jaxguard's observation (module level: the env processes import it)."""
    import gymnasium as gym
    import highway_env  # noqa: F401 (registers highway-fast-v0)

    return gym.make(envs.ENV_ID, config=envs.HIGHWAY_CONFIG)


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        parser.error(f"--timesteps must be >= 1, got {args.timesteps}")
    if args.envs < 1:
        parser.error(f"--envs must be >= 1, got {args.envs}")
    top = min(seeds.stream_start(s, 0) for s in seeds.STREAMS)
    if not 0 <= args.seed or args.seed + args.envs > top:
        parser.error(f"--seed must lie in [0, {top - args.envs}] (the training scenes must "
                     f"stay below the first jaxguard stream at {top}), got {args.seed}")
    layers = _layers(parser, args.layers)
    if args.out.suffix != ".zip":
        parser.error(f"--out must end in .zip (SB3 appends it otherwise), got {args.out}")
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
    except ImportError:
        parser.error('training an SB3 agent needs the extra: pip install -e ".[sb3]"')
    cli.writable_or_exit(parser, args.out.parent)

    vec = make_vec_env(make_env, n_envs=args.envs, seed=args.seed,
                       vec_env_cls=SubprocVecEnv if args.envs > 1 else DummyVecEnv,
                       vec_env_kwargs={"start_method": "forkserver"} if args.envs > 1 else None)
    model = PPO("MlpPolicy", vec, policy_kwargs={"net_arch": {"pi": layers, "vf": layers}},
                n_steps=512 // args.envs, batch_size=64, n_epochs=10, learning_rate=5e-4,
                gamma=0.8, seed=args.seed, device="cpu", verbose=0)
    t0 = time.time()
    model.learn(total_timesteps=args.timesteps, progress_bar=False)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)  # written whole at the end: an interrupted run leaves no zip
    vec.close()
    print(f"wrote {args.out} ({args.timesteps} steps in {time.time() - t0:.0f} s); attack it: "
          f"python -m experiments.sweep --policy sb3:{args.out} --quick", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
