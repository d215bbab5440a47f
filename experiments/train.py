"""Train the driving agent with PPO: ``python -m experiments.train --help``.

The shipped policy was made with:
    python -m experiments.train --run-dir runs/ship --export jaxguard/assets/policy.msgpack
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jaxguard import cli, envs, files, ppo, threats


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description="Train the PPO driving agent (actor 2×256 tanh, separate critic) on "
        "highway-fast-v0 with 40-step episodes. Writes RUN_DIR/{best,last}.msgpack policies "
        "(+ .json configs), every evaluated policy in RUN_DIR/evals/, a resumable "
        "train_state.msgpack and log.jsonl. The best policy is the fastest greedy evaluation "
        "with mean speed >= --select-min-speed and crash rate <= --select-max-crash (or the "
        "nearest to both). Speed on 2 cores: about 3k env-steps/s on envpool (3M steps: about "
        "17 minutes), about 40 on highway-env. --sa-coef > 0 adds SA-PPO's smoothness regulariser (robust "
        "training against ℓ2 observation attacks of budget --sa-eps): with 10 inner PGD steps "
        "about 2.7× slower per env-step on envpool; --sa-threat perception puts its inner PGD in that "
        "threat model's geometry (--sa-eps in m and m/s). --noise-coef > 0 adds the "
        "noise-stability regulariser for a randomized-smoothing base policy (python -m "
        "experiments.certify): KL(π(x) ‖ π(x + η)) over --noise-draws draws of the smoothing "
        "noise η (σ = --noise-sigma in --noise-threat's units, on its entries only).",
        formatter_class=cli.HelpFormatter,
    )
    cli.add_dataclass_args(p, ppo.PPOConfig, backend=list(envs.BACKENDS),
                           sa_threat=list(threats.THREATS), noise_threat=list(threats.THREATS))
    p.add_argument("--run-dir", type=Path, default=Path("runs/ppo"),
                   help="output folder of the run")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --run-dir from its last checkpoint (same flags; "
                   "with --no-anneal-lr, --total-steps may grow to extend a finished run)")
    p.add_argument("--export", type=Path, default=None,
                   help="after training, copy the best policy to this .msgpack path (+ .json)")
    p.add_argument("--export-which", choices=("best", "last"), default="best",
                   help="which policy --export copies: the selected best or the final one")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = cli.dataclass_from_args(ppo.PPOConfig, args).validate()
    except ValueError as e:
        parser.error(str(e))
    if args.export is not None and args.export.suffix != ".msgpack":
        parser.error(f"--export must end in .msgpack, got {str(args.export)!r}")
    try:
        _, history = ppo.train(cfg, args.run_dir, resume=args.resume,
                               progress=not args.no_progress)
    except (FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    best = args.run_dir / f"{args.export_which}.msgpack"
    if not best.exists():
        best = args.run_dir / "last.msgpack"
    last = history[-1] if history else {}
    print(f"trained {last.get('steps', 0)} steps in {last.get('wall_s', 0):.0f} s; "
          f"policy: {best}")
    if args.export is not None:
        args.export.parent.mkdir(parents=True, exist_ok=True)
        # atomically, weights first: a kill leaves the old pair or a new .msgpack beside the
        # old .json, never a half-written file
        files.atomic_write(args.export, best.read_bytes())
        files.atomic_write(args.export.with_suffix(".json"), best.with_suffix(".json").read_bytes())
        print(f"exported {best} -> {args.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
