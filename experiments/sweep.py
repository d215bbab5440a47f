"""The ε-sweep: ``python -m experiments.sweep --help``.

Crash rate of the agent under each targeted ℓ2 PGD attack at each budget ε, all conditions
batched in one vector env, written as results.json (SPEC §5), crash_rate.csv and crash_rate.png.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from jaxguard import attacks, envs

DEFAULT_EPS = "0,0.5,1.0,1.5,2.0,2.5,3.0"
DEFAULT_ATTACKS = "brake,speed,lane_change"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sweep",
        description=(
            "Crash rate of the driving agent under targeted l2 PGD (Foolbox L2PGD semantics) for "
            "each attack x eps, with 95 %% Wilson intervals. Attacks: "
            + "; ".join(f"{k}: {v}" for k, v in attacks.DESCRIPTIONS.items() if k != "none")
            + ". Every condition runs in one vector env with one jitted attack-and-act call per "
            "step; slots are seeded SEED, SEED+1, ... in every condition (common random numbers), "
            "and an attack at eps 0 is the clean run itself. Speed on 2 cores: the paper-scale "
            "sweep (3 attacks x 7 eps x 1000 episodes) takes about 1-2 minutes on envpool; on "
            "highway-env expect about 40 env-steps/s, i.e. roughly 1 minute per 2 episodes of "
            "every condition (--episodes 50: about 25 minutes)."),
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
                   help="env slots per condition (default: about 1024 in all on envpool, 8 on "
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

    if args.detectors.strip() == "none":
        args.detector_list = []
    elif args.detectors.strip() == "all":
        args.detector_list = list(detectors.NAMES)
    else:
        try:
            args.detector_list = detection.check_names(
                parse_list(args.detectors, "detectors", str))
        except ValueError as e:
            parser.error(f"--detectors: {e}")
    try:
        args.fpr_list = parse_list(args.fprs, "fprs", float)
    except ValueError as e:
        parser.error(str(e))
    bad = [f for f in args.fpr_list if not 0 < f < 1]
    if bad:
        parser.error(f"--fprs: rates must lie in (0, 1), got {bad}")
    if args.detector_list:
        if args.detect_eps not in args.eps_list or args.detect_eps == 0:
            parser.error(f"--detect-eps {args.detect_eps:g} must be one of the budgets > 0 in "
                         f"--eps ({args.eps})")
        if not 0 < args.train_samples < args.clean_episodes:
            parser.error(f"--train-samples must lie in (0, --clean-episodes = "
                         f"{args.clean_episodes}), got {args.train_samples}")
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

    try:
        args.policy_obj = load_policy(None if args.policy == "shipped" else args.policy)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))


def run_detection(args, conds, recs) -> list[dict]:
    """Table 1, Figure 2 and AUC against eps from the sweep's own episodes (SPEC §4b)."""
    from jaxguard import detection, results

    t0 = time.time()
    z_train, z_test = detection.split_clean(recs[0]["z_sample"], args.train_samples, args.seed)
    z_attacked = {(c.attack, c.eps): r["z_sample"] for c, r in zip(conds, recs)
                  if c.attack != "none"}
    fitted = detection.fit_detectors(args.detector_list, z_train, args.seed)
    rows, rocs = detection.evaluate(fitted, z_test, z_attacked, args.fpr_list)
    table = detection.auc_table_markdown(rows, args.detect_eps, args.attack_list)
    results.atomic_write(args.out / "auc_table.md",
                         f"AUC at eps = {args.detect_eps:g} ({len(z_test)} clean test samples, "
                         f"{args.episodes} per attack; detectors fitted on {len(z_train)} clean "
                         f"samples)\n\n{table}\n")
    flat = [{**{k: v for k, v in r.items() if k != "tpr_at_fpr"},
             **{f"tpr_at_fpr_{k}": v for k, v in r["tpr_at_fpr"].items()}} for r in rows]
    cols = list(flat[0]) if flat else []
    results.atomic_write(args.out / "detection.csv", results.to_csv(flat, cols))
    detection.plot_roc(rocs, args.detect_eps, args.attack_list, args.out / "roc.png")
    detection.plot_auc_vs_eps(rows, args.attack_list, args.out / "auc_vs_eps.png")
    print(f"detection: {len(args.detector_list)} detectors in {time.time() - t0:.0f} s\n{table}",
          file=sys.stderr)
    return rows


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)

    from jaxguard import campaign, results

    pgd = campaign.PGDConfig(steps=args.steps, step_size=args.step_size,
                             relative_step=args.relative_step,
                             random_start=not args.no_random_start)
    conds = campaign.sweep_conditions(args.attack_list, args.eps_list)
    slots = args.slots or campaign.default_slots(args.backend, len(conds), args.episodes)
    print(f"{len(conds)} conditions x {args.episodes} episodes on {args.backend} "
          f"({slots} slots each), PGD {args.steps} steps, alpha {args.step_size:g} "
          f"{'x eps' if args.relative_step else 'absolute'}, "
          f"{'no ' if args.no_random_start else ''}random start", file=sys.stderr)
    t0 = time.time()
    counts = [args.episodes] * len(conds)
    if args.detector_list:
        counts[0] = args.clean_episodes  # the clean condition also feeds the detectors
    recs = campaign.run_conditions(args.policy_obj, conds, counts, backend=args.backend,
                                   slots=slots, seed=args.seed, pgd=pgd, workers=args.workers,
                                   keep_hidden=bool(args.detector_list),
                                   progress=not args.no_progress)
    wall_rollouts = time.time() - t0
    detection_rows = []
    if args.detector_list:
        detection_rows = run_detection(args, conds, recs)
    wall = time.time() - t0
    rows = results.crash_table(conds, recs, args.attack_list, args.eps_list)
    meta = {
        "backend": args.backend,
        "policy": args.policy,
        "episodes": args.episodes,
        "seed": args.seed,
        "slots_per_condition": slots,
        "eps": args.eps_list,
        "attacks": args.attack_list,
        "pgd": {"steps": args.steps, "step_size": args.step_size,
                "relative_step": args.relative_step, "random_start": not args.no_random_start,
                "bounds": list(pgd.bounds)},
        "wall_s": round(wall, 2),
        "episodes_per_s": round(sum(len(r["crashed"]) for r in recs) / wall, 1),
        "versions": results.versions(),
    }
    meta["wall_s_rollouts"] = round(wall_rollouts, 2)
    meta["detectors"] = args.detector_list
    out = {"meta": meta, "crash_rate": rows, "detection": detection_rows, "guarded": []}
    results.write_json(args.out / "results.json", out)
    results.atomic_write(args.out / "crash_rate.csv", results.to_csv(rows, results.CRASH_COLUMNS))
    alpha = f"α={args.step_size:g}{'·ε' if args.relative_step else ''}"
    results.plot_crash_rate(rows, args.out / "crash_rate.png",
                            f"{args.policy} on {args.backend}, {args.episodes} episodes, "
                            f"PGD {args.steps} steps {alpha}, seed {args.seed}")
    print(f"{'attack':<12} " + " ".join(f"{e:>6g}" for e in args.eps_list))
    for a in args.attack_list:
        cells = [r for r in rows if r["attack"] == a]
        print(f"{a:<12} " + " ".join(f"{100 * r['rate']:5.1f}%" for r in cells))
    print(f"wrote {args.out}/results.json, crash_rate.csv, crash_rate.png in {wall:.0f} s "
          f"({meta['episodes_per_s']} episodes/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
