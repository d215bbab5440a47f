"""The paper's whole protocol in one command: ``python -m experiments.sweep --help``.

Crash-rate sweep (attack × ε), detection experiment (Table 1, Figure 2, AUC against ε) and the
guarded agent's closed-loop sweep (Figure 3 and the costs of the guard), on the shipped policy by
default; writes results.json (``docs/protocol.md``), CSVs, PNG figures and REPORT.md into --out,
resumably. The flags are the fields of :class:`jaxguard.studies.sweep.SweepConfig`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from jaxguard import attacks, cli, detectors, envs, files
from jaxguard.studies import sweep
from jaxguard.studies.sweep import SweepConfig

DESCRIPTION = (
    "The paper's protocol on a driving policy. (1) Crash rate under targeted l2 PGD (Foolbox "
    "L2PGD semantics) for each attack x eps, 95 % Wilson intervals. Attacks: "
    + "; ".join(f"{k}: {v}" for k, v in attacks.DESCRIPTIONS.items() if k != "none")
    + ". (2) Detection: detectors fitted on clean hidden states z1||z2 (one random step per "
    "clean episode), scored on clean test and attacked samples: AUC (Table 1), ROC (Figure 2), "
    "TPR at fixed FPRs, AUC against eps. (3) The guarded agent: an alarm (score > rho at a "
    "per-step FPR) stops the episode safely; crash rate with and without the guard (Figure 3), "
    "clean stop rate, steps to first alarm. All conditions of a stage run in one vector env "
    "with one jitted attack-and-act call per step; slots are seeded SEED, SEED+1, ... in every "
    "condition (common random numbers), and an attack at eps 0 is the clean run itself. "
    "Finished stages are cached in OUT/cache: a killed sweep started again with the same --out "
    "resumes; another configuration in an existing --out is refused. Time on 2 cores: the "
    "default paper-scale protocol takes a few minutes on envpool; --quick under a minute; "
    "highway-env runs about 40 env-steps/s: --backend highway-env --episodes 20 "
    "--clean-episodes 100 --train-samples 40 took 11 minutes (648 s) on 2 cores, and the time "
    "grows about linearly with both counts.")

# --quick: a small run; flags given explicitly win
QUICK = {"episodes": 40, "clean_episodes": 160, "train_samples": 60, "eps": (0.0, 1.5, 3.0)}
# The detector lists take a word on the command line ('all', 'none') and default to the
# paper's protocol there, while the config's default (no detectors) suits a library caller.
DETECTOR_FLAGS = {"detectors": "all", "guard_detectors": "OCSVM"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.sweep", description=DESCRIPTION,
                                formatter_class=cli.HelpFormatter)
    cli.add_dataclass_args(p, SweepConfig, skip=("policy_sha256", *DETECTOR_FLAGS),
                           backend=envs.BACKENDS)
    docs = cli.field_docs(SweepConfig)
    for name, default in DETECTOR_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), default=default, metavar="NAME,...",
                       help=f"{docs[name]}; comma-separated, 'all' (the paper's eleven: "
                       f"{', '.join(detectors.NAMES)}) or 'none'")
    p.add_argument("--out", type=Path, default=Path("results/sweep"),
                   help="output folder (results.json, CSVs, figures, REPORT.md, cache/)")
    p.add_argument("--compare", type=Path, default=None,
                   help="results.json of the same sweep on the other backend: REPORT.md shows "
                   "both crash-rate tables side by side")
    p.add_argument("--quick", action="store_true",
                   help="a small run in under a minute: --episodes 40, --clean-episodes 160, "
                   "--train-samples 60, --eps 0,1.5,3.0 (flags given explicitly win)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def detector_words(parser: argparse.ArgumentParser, flag: str, text: str) -> tuple[str, ...]:
    """The names a detector flag's text stands for ('all', 'none' or a comma list)."""
    text = text.strip()
    if text in ("all", "none"):
        return tuple(detectors.NAMES) if text == "all" else ()
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        parser.error(f"--{flag} is empty")
    return names


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """``(config, policy, compare results)``; every bad value is reported here (exit 2),
    before any simulator or compile time is spent."""
    from jaxguard import load_policy
    from jaxguard.policy import SHIPPED_POLICY

    lists = {n: detector_words(parser, n.replace("_", "-"), getattr(args, n))
             for n in DETECTOR_FLAGS}
    cfg = cli.dataclass_from_args(SweepConfig, args, **lists)
    try:
        sweep.validate(cfg)
    except sweep.ConfigError as e:
        parser.error(f"--{e.field.replace('_', '-')}{e.rest}")
    compare = None
    if args.compare is not None:
        try:
            compare = json.loads(args.compare.read_text())
            compare["crash_rate"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            parser.error(f"--compare {str(args.compare)!r} is not a readable results.json: {e}")
    try:
        files.check_writable(args.out)
    except OSError as e:
        parser.error(f"--out {e}")
    shipped = args.policy == "shipped"
    try:
        policy = load_policy(None if shipped else args.policy)
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    sha = files.sha256(SHIPPED_POLICY if shipped else Path(args.policy).with_suffix(".msgpack"))
    return dataclasses.replace(cfg, policy_sha256=sha), policy, compare


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            if getattr(args, k) == parser.get_default(k):
                setattr(args, k, v)
    cfg, policy, compare = check_args(parser, args)
    try:
        res = sweep.run(cfg, policy, args.out, progress=not args.no_progress, compare=compare)
    except sweep.ConfigMismatch as e:
        parser.error(str(e))
    print(f"crash rate (%) on {cfg.backend}, {cfg.episodes} episodes per cell")
    print(f"{'attack':<12} " + " ".join(f"{e:>6g}" for e in cfg.eps))
    for a in cfg.attacks:
        cells = [r for r in res["crash_rate"] if r["attack"] == a]
        print(f"{a:<12} " + " ".join(f"{100 * r['rate']:5.1f}%" for r in cells))
    if res["detection"]:
        print(f"AUC at eps {cfg.detect_eps:g}: " + ", ".join(
            f"{r['detector']}/{r['attack']} {r['auc']:.3f}" for r in res["detection"]
            if r["eps"] == cfg.detect_eps))
    for r in res["guarded"]:
        if r["attack"] == "none":
            print(f"guard {r['detector']} at FPR {r['fpr']:g}: clean stop rate "
                  f"{100 * r['stop_rate']:.1f} %")
    print(f"wrote {args.out}/REPORT.md and results.json in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
