"""The paper's whole protocol in one command: ``python -m experiments.sweep --help``.

Crash-rate sweep (attack × ε), detection experiment (Table 1, Figure 2, AUC against ε) and the
guarded agent's closed-loop sweep (Figure 3 and the costs of the guard), on the shipped policy by
default; writes results.json (SPEC §5), CSVs, PNG figures and REPORT.md into --out, resumably.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from jaxguard import attacks, envs

DEFAULT_EPS = "0,0.5,1.0,1.5,2.0,2.5,3.0"
DEFAULT_ATTACKS = "brake,speed,lane_change"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sweep",
        description=(
            "The paper's protocol on a driving policy. (1) Crash rate under targeted l2 PGD "
            "(Foolbox L2PGD semantics) for each attack x eps, 95 %% Wilson intervals. Attacks: "
            + "; ".join(f"{k}: {v}" for k, v in attacks.DESCRIPTIONS.items() if k != "none")
            + ". (2) Detection: detectors fitted on clean hidden states z1||z2 (one random step "
            "per clean episode), scored on clean test and attacked samples: AUC (Table 1), ROC "
            "(Figure 2), TPR at fixed FPRs, AUC against eps. (3) The guarded agent: an alarm "
            "(score > rho at a per-step FPR) stops the episode safely; crash rate with and "
            "without the guard (Figure 3), clean stop rate, steps to first alarm. All conditions "
            "of a stage run in one vector env with one jitted attack-and-act call per step; "
            "slots are seeded SEED, SEED+1, ... in every condition (common random numbers), and "
            "an attack at eps 0 is the clean run itself. Finished stages are cached in OUT/cache: "
            "a killed sweep started again with the same --out resumes; another configuration in "
            "an existing --out is refused. Time on 2 cores: the default paper-scale protocol "
            "takes a few minutes on envpool; --quick under a minute; highway-env runs about 40 "
            "env-steps/s: --backend highway-env --episodes 20 --clean-episodes 100 "
            "--train-samples 40 took 11 minutes (648 s) on 2 cores, and the time grows about "
            "linearly with both counts."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--policy", default="shipped",
                   help="policy checkpoint (.msgpack with its .json) or 'shipped'")
    p.add_argument("--backend", default="envpool", choices=envs.BACKENDS,
                   help="simulator: envpool (fast C++ port) or highway-env (the reference)")
    p.add_argument("--episodes", type=int, default=1000,
                   help="episodes per condition (the paper: 1000)")
    p.add_argument("--eps", default=DEFAULT_EPS,
                   help="comma-separated l2 budgets (>= 0) on the normalised observation")
    p.add_argument("--attacks", default=DEFAULT_ATTACKS,
                   help="comma-separated attacks from: " + ", ".join(attacks.ATTACKS[1:]))
    p.add_argument("--steps", type=int, default=20, help="PGD steps (the paper: 20)")
    p.add_argument("--step-size", type=float, default=0.1,
                   help="PGD step alpha; absolute unless --relative-step (then alpha * eps)")
    p.add_argument("--relative-step", action="store_true",
                   help="read alpha as a fraction of eps (Foolbox rel_stepsize) instead of "
                   "an absolute step (abs_stepsize, the default reading of the paper)")
    p.add_argument("--no-random-start", action="store_true",
                   help="start PGD at the clean observation instead of a uniform point of "
                   "the eps-ball (Foolbox's default is a random start)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the env slots and of PGD's random starts")
    p.add_argument("--slots", type=int, default=None,
                   help="env slots per condition (default: about 1024 in all on envpool, 4 per condition on "
                   "highway-env); results depend on it, like on the seed")
    p.add_argument("--workers", type=int, default=None,
                   help="highway-env worker processes (default: one per core)")
    p.add_argument("--out", type=Path, default=Path("results/sweep"),
                   help="output folder (results.json, crash_rate.csv, crash_rate.png)")
    p.add_argument("--detectors", default="all",
                   help="comma-separated detectors for the detection experiment (Table 1, Fig. 2, "
                   "AUC against eps), from: ABOD, CBLOF, FeatureBagging, HBOS, IForest, KNN, "
                   "AvgKNN, LOF, MCD, OCSVM, PCA; 'all' (the paper's eleven) or 'none' (skip)")
    p.add_argument("--clean-episodes", type=int, default=1500,
                   help="clean episodes (the paper: 1500 = 500 detector-training + 1000 test "
                   "samples, one random step each); with --detectors none: --episodes")
    p.add_argument("--train-samples", type=int, default=500,
                   help="clean samples the scaler and detectors are fitted on (the paper: 500)")
    p.add_argument("--detect-eps", type=float, default=3.0,
                   help="the eps of Table 1 and Figure 2 (must be in --eps)")
    p.add_argument("--fprs", default="0.01,0.05,0.1",
                   help="false-positive rates at which the TPR is reported")
    p.add_argument("--guard-detectors", default="OCSVM",
                   help="detectors guarding the agent in the closed-loop sweep (Figure 3; the "
                   "paper: OCSVM), comma-separated, 'all' or 'none'")
    p.add_argument("--guard-fprs", default="0.001,0.01,0.1",
                   help="per-step false-positive rates that set the guard's threshold rho on "
                   "clean test data (the paper: 0.1)")
    p.add_argument("--compare", type=Path, default=None,
                   help="results.json of the same sweep on the other backend: REPORT.md shows "
                   "both crash-rate tables side by side")
    p.add_argument("--quick", action="store_true",
                   help="a small run in under a minute: --episodes 40, --clean-episodes 160, "
                   "--train-samples 60, --eps 0,1.5,3.0 (flags given explicitly win)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_list(text: str, what: str, cast):
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise ValueError(f"--{what} is empty")
    try:
        return [cast(s) for s in items]
    except ValueError as e:
        raise ValueError(f"--{what} {text!r}: {e}") from None


def check_args(parser, args):
    """Every bad value is reported here, before any simulator or compile time is spent."""
    try:
        args.attack_list = parse_list(args.attacks, "attacks", attacks.check_attack)
        args.eps_list = parse_list(args.eps, "eps", float)
    except ValueError as e:
        parser.error(str(e))
    if "none" in args.attack_list:
        parser.error("--attacks: 'none' is always run (it is the eps = 0 point); list only "
                     + ", ".join(attacks.ATTACKS[1:]))
    bad = [e for e in args.eps_list if not math.isfinite(e) or e < 0]
    if bad:
        parser.error(f"--eps: budgets must be finite and >= 0, got {bad}")
    if len(set(args.eps_list)) != len(args.eps_list):
        parser.error(f"--eps: duplicate budgets in {args.eps!r}")
    from jaxguard import detection, detectors

    def detector_list(flag: str) -> list[str]:
        text = getattr(args, flag.replace("-", "_")).strip()
        if text in ("none", "all"):
            return [] if text == "none" else list(detectors.NAMES)
        try:
            return detection.check_names(parse_list(text, flag, str))
        except ValueError as e:
            parser.error(f"--{flag}: {e}")

    args.detector_list = detector_list("detectors")
    args.guard_list = detector_list("guard-detectors")
    for flag, attr in (("fprs", "fpr_list"), ("guard-fprs", "guard_fpr_list")):
        try:
            vals = parse_list(getattr(args, flag.replace("-", "_")), flag, float)
        except ValueError as e:
            parser.error(str(e))
        bad = [f for f in vals if not 0 < f < 1]
        if bad:
            parser.error(f"--{flag}: rates must lie in (0, 1), got {bad}")
        setattr(args, attr, vals)
    args.compare_res = None
    if args.compare is not None:
        try:
            args.compare_res = json.loads(args.compare.read_text())
            args.compare_res["crash_rate"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            parser.error(f"--compare {str(args.compare)!r} is not a readable results.json: {e}")
    if args.detector_list or args.guard_list:
        if not 0 < args.train_samples < args.clean_episodes:
            parser.error(f"--train-samples must lie in (0, --clean-episodes = "
                         f"{args.clean_episodes}), got {args.train_samples}")
    if args.detector_list and (args.detect_eps not in args.eps_list or args.detect_eps == 0):
        parser.error(f"--detect-eps {args.detect_eps:g} must be one of the budgets > 0 in "
                     f"--eps ({args.eps})")
    for name, lo in (("episodes", 1), ("steps", 1), ("slots", 1), ("workers", 1), ("seed", 0),
                     ("clean_episodes", 2)):
        v = getattr(args, name)
        if v is not None and v < lo:
            parser.error(f"--{name.replace('_', '-')} must be >= {lo}, got {v}")
    if not (math.isfinite(args.step_size) and args.step_size > 0):
        parser.error(f"--step-size must be > 0, got {args.step_size}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe = args.out / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        parser.error(f"--out {str(args.out)!r} is not a writable folder: {e}")
    from jaxguard import load_policy
    from jaxguard.policy import SHIPPED_POLICY

    try:
        args.policy_obj = load_policy(None if args.policy == "shipped" else args.policy)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    from jaxguard.protocol import file_sha256

    args.policy_sha256 = file_sha256(SHIPPED_POLICY if args.policy == "shipped" else
                                     Path(args.policy).with_suffix(".msgpack"))


QUICK = {"episodes": 40, "clean_episodes": 160, "train_samples": 60, "eps": "0,1.5,3.0"}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            if getattr(args, k) == parser.get_default(k):
                setattr(args, k, v)
    check_args(parser, args)

    from jaxguard import protocol

    cfg = protocol.SweepConfig(
        policy=args.policy, policy_sha256=args.policy_sha256, backend=args.backend,
        episodes=args.episodes, clean_episodes=args.clean_episodes, eps=tuple(args.eps_list),
        attacks=tuple(args.attack_list), steps=args.steps, step_size=args.step_size,
        relative_step=args.relative_step, random_start=not args.no_random_start, seed=args.seed,
        slots=args.slots or 0, detectors=tuple(args.detector_list),
        train_samples=args.train_samples, detect_eps=args.detect_eps, fprs=tuple(args.fpr_list),
        guard_detectors=tuple(args.guard_list), guard_fprs=tuple(args.guard_fpr_list),
        workers=args.workers)
    try:
        res = protocol.run_protocol(cfg, args.policy_obj, args.out,
                                    progress=not args.no_progress, compare=args.compare_res)
    except protocol.ConfigMismatch as e:
        parser.error(str(e))
    rows = res["crash_rate"]
    print(f"crash rate (%) on {args.backend}, {args.episodes} episodes per cell")
    print(f"{'attack':<12} " + " ".join(f"{e:>6g}" for e in args.eps_list))
    for a in args.attack_list:
        cells = [r for r in rows if r["attack"] == a]
        print(f"{a:<12} " + " ".join(f"{100 * r['rate']:5.1f}%" for r in cells))
    if res["detection"]:
        print(f"AUC at eps {args.detect_eps:g}: " + ", ".join(
            f"{r['detector']}/{r['attack']} {r['auc']:.3f}" for r in res["detection"]
            if r["eps"] == args.detect_eps))
    for r in res["guarded"]:
        if r["attack"] == "none":
            print(f"guard {r['detector']} at FPR {r['fpr']:g}: clean stop rate "
                  f"{100 * r['stop_rate']:.1f} %")
    print(f"wrote {args.out}/REPORT.md and results.json in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
