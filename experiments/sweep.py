"""The paper's whole protocol in one command: ``python -m experiments.sweep --help``.

Crash-rate sweep (attack × ε) and its breaking point ε50, detection experiment (Table 1,
Figure 2, AUC against ε), the guarded agent (Figure 3, per-step, per-episode and sequential
calibrations, the costs of the guard) and every detector's operating curve, on the shipped
policy by default; writes results.json (``docs/protocol.md``), CSVs, PNG figures and REPORT.md
into --out, resumably. The flags are the fields of :class:`jaxguard.studies.sweep.SweepConfig`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from jaxguard import attacks, cli, detectors, envs, executors, files, seeds, threats
from jaxguard.studies import pipeline, sweep
from jaxguard.studies.sweep import SweepConfig

DESCRIPTION = (
    "The paper's protocol on a driving policy. (1) Crash rate under targeted l2 PGD (Foolbox "
    "L2PGD semantics) for each attack x eps, 95 % Wilson intervals; the untargeted attacks run "
    "their own loss in the same PGD loop. Attacks: "
    + "; ".join(f"{k}: {v}" for k, v in attacks.DESCRIPTIONS.items() if k != "none")
    + ". The breaking point eps50 of each attack: the smallest budget whose crash rate exceeds "
    "50 % (2*eps50 is run too if the grid lacks it). (2) Detection: detectors fitted on clean "
    "hidden states z1||z2 (one random step per clean episode), scored on clean test and "
    "attacked samples: AUC (Table 1, at --detect-eps and at eps50), ROC (Figure 2), TPR at "
    "fixed FPRs, AUC against eps. (3) The guarded agent: an alarm (score > rho) stops the "
    "episode safely; rho is set on held-out clean calibration drives per step (the paper's "
    "rule), per episode (split-conformal: a clean drive is stopped with probability <= alpha) "
    "or by a sequential CUSUM; crash rate with and without the guard (Figure 3), held-out "
    "clean stop rate, realised per-step FPR, steps to first alarm; the operating curve of "
    "every detector (clean stop rate against crash rate). Every episode's received "
    "observations are recorded and scored offline (a guarded episode is the unguarded one cut "
    "at its first alarm). All conditions of a stage run in one vector env with one jitted "
    "attack-and-act call per step. Seeds: the detectors' clean episodes come from the "
    "detector_fit seed stream, the guards' calibration drives from the calibration stream, "
    "the evaluated ones (clean and attacked) from the evaluation stream of --seed, on --slots "
    "slots per condition (the same slots in every condition: common random numbers; an attack "
    "at eps 0 is the clean run itself); a policy whose checkpoint records training seeds in "
    "these streams is refused unless --allow-seed-overlap, and results.json's meta.seeds "
    "gives every range. "
    "Finished stages are cached in OUT/cache: a killed sweep started again with the same --out "
    "resumes; another configuration in an existing --out is refused. Time on 2 cores: the "
    "default protocol (12 budgets) takes under five minutes on envpool; --quick under a "
    "minute; "
    "highway-env runs about 40 env-steps/s: --backend highway-env --episodes 20 "
    "--clean-episodes 100 --train-samples 40 took 11 minutes (648 s) on 2 cores, and the time "
    "grows about linearly with both counts.")


def _word(names: tuple[str, ...]) -> str:
    return "all" if names == tuple(detectors.NAMES) else ",".join(names) or "none"


# The detector lists take a word on the command line ('all', 'none'); their defaults are the
# config's (the protocol), in that spelling.
DETECTOR_FLAGS = {name: _word(getattr(SweepConfig, name))
                  for name in ("detectors", "guard_detectors")}
# --eps takes a word too: 'paper' is the paper's grid alone, 'none' the threat model's grid
EPS_WORDS = {"paper": pipeline.PAPER_EPS, "none": None}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.sweep", description=DESCRIPTION,
                                formatter_class=cli.HelpFormatter)
    cli.add_dataclass_args(p, SweepConfig, skip=("policy_sha256", "eps", *DETECTOR_FLAGS),
                           backend=envs.BACKENDS, threat=tuple(threats.THREATS))
    docs = cli.field_docs(SweepConfig)
    p.add_argument("--eps", type=eps_words, default=None, metavar="EPS,...|paper|none",
                   help=f"{docs['eps']}; comma-separated, or 'paper' (the paper's grid alone: "
                   f"{','.join(f'{e:g}' for e in pipeline.PAPER_EPS)}) (default: none; under "
                   f"--threat paper {','.join(f'{e:g}' for e in pipeline.DEFAULT_EPS)})")
    for name, default in DETECTOR_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), default=default, metavar="NAME,...",
                       help=f"{docs[name]}; comma-separated, 'all' (the paper's eleven: "
                       f"{', '.join(detectors.NAMES)}) or 'none'")
    p.add_argument("--out", type=Path, default=Path("results/sweep"),
                   help="output folder (results.json, CSVs, figures, REPORT.md, cache/)")
    p.add_argument("--compare", type=Path, default=None,
                   help="results.json of the same sweep (same policy) on the other backend: "
                   "REPORT.md shows both crash-rate tables and every cell's difference with its "
                   "95 %% interval (also results.json parity, parity.csv, crash_parity.png)")
    cli.add_quick_flag(p, SweepConfig.QUICK, "a small run in under a minute")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def eps_words(text: str) -> tuple[float, ...]:
    """The budgets ``--eps`` stands for: a word of :data:`EPS_WORDS` or a comma list."""
    if text.strip() in EPS_WORDS:
        return EPS_WORDS[text.strip()]
    try:
        return tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--eps {text!r}: {e} (a comma list of budgets or "
                                         f"one of: {', '.join(EPS_WORDS)})") from None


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
    before any simulator or compile time is spent (--out is checked, and created, in
    :func:`main` once the executor is up, so that an executor that cannot run leaves no
    folder behind)."""
    from jaxguard.policy import load_agent, policy_sha256

    lists = {n: detector_words(parser, n.replace("_", "-"), getattr(args, n))
             for n in DETECTOR_FLAGS}
    cfg = cli.dataclass_from_args(SweepConfig, args, **lists)
    with pipeline.cli_errors(parser):  # a bad field: exit 2 naming its flag
        sweep.validate(cfg)
    compare = None
    if args.compare is not None:
        try:
            compare = files.load_results(args.compare)
            compare["crash_rate"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            parser.error(f"--compare {str(args.compare)!r} is not a readable results.json: {e}")
    try:  # the scenario is checked against the policy and the backend here, before any work
        policy, scn = load_agent(args.policy, cfg.env_id, cfg.env_config)
        envs.check_scenario_backend(scn, cfg.backend)
        sweep.shield_of(cfg, scn)  # a road the shield does not know: refused here
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    sha = policy_sha256(args.policy)
    theirs = (compare or {}).get("meta", {}).get("policy_sha256")
    if compare is not None and theirs != sha:
        parser.error(f"--compare {str(args.compare)!r} was made with another policy (sha256 "
                     f"{str(theirs)[:12]}, this run's {sha[:12]}): a cell-by-cell comparison "
                     "needs the same policy")
    return dataclasses.replace(cfg, policy_sha256=sha), policy, compare


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    cli.apply_quick(parser, args, SweepConfig.quick(args.threat if args.threat in
                                                    threats.THREATS else "paper"), argv)
    cfg, policy, compare = check_args(parser, args)
    try:  # Ray missing or a cluster that cannot be reached: exit 2 before any work or file
        ex = executors.make(cfg.executor, cfg.workers, cfg.ray_address)
    except executors.ExecutorError as e:
        parser.error(str(e))
    try:
        cli.writable_or_exit(parser, args.out)
        res = sweep.run(cfg, policy, args.out, progress=not args.no_progress, compare=compare,
                        executor=ex)
    except (sweep.ConfigMismatch, seeds.SeedError) as e:  # both raised before any work
        parser.error(str(e))
    finally:
        ex.close()
    print(f"crash rate (%) on {cfg.backend}, {res['meta']['scenario']['id']}, {cfg.episodes} "
          "episodes per cell" + ("" if cfg.shield is None else
                                 f", behind the shield of radius {cfg.shield:g}"))
    w = max(12, *map(len, cfg.attacks))
    print(f"{'attack':<{w}} " + " ".join(f"{e:>6g}" for e in cfg.eps))
    for a in cfg.attacks:
        cells = [r for r in res["crash_rate"] if r["attack"] == a]
        print(f"{a:<{w}} " + " ".join(f"{100 * r['rate']:5.1f}%" for r in cells))
    if res["detection"]:
        print(f"AUC at eps {cfg.detect_eps:g}: " + ", ".join(
            f"{r['detector']}/{r['attack']} {r['auc']:.3f}" for r in res["detection"]
            if r["eps"] == cfg.detect_eps))
    if cfg.shield is not None:
        clean = next(r for r in res["crash_rate"] if r["attack"] == "none")
        print(f"shield r {cfg.shield:g}: overrode {100 * clean['override_share']:.1f} % of "
              f"clean steps, no safe action on {100 * clean['no_safe_share']:.1f} %")
    for b in res["breaking_point"]:
        if b["eps50"] is None:
            print(f"breaking point {b['attack']}: none ({b['note']})")
        else:
            print(f"breaking point {b['attack']}: eps50 {b['eps50']:g} "
                  f"({100 * b['crash_rate']:.1f} % crashed), 2*eps50 {b['eps50_x2']:g} "
                  f"({100 * b['crash_rate_x2']:.1f} %)" + (f": {b['note']}" if b["note"] else ""))
    sb = res["strongest_breaking_point"]
    if len(cfg.attacks) > 1:
        print("strongest attacker per eps: " + ", ".join(
            f"{r['eps']:g} {r['which']} {100 * r['crash_rate']:.1f}%" for r in res["strongest"])
              + (f"; its eps50 {sb['eps50']:g}" if sb["eps50"] is not None else
                 "; no eps50 on the grid"))
    for r in res["guarded"]:
        if r["attack"] == "none":
            print(f"guard {r['detector']} {r['calibration']} at {r['target']:g}: held-out clean "
                  f"stop rate {100 * r['clean_stop_rate']:.1f} %, realised per-step FPR "
                  f"{100 * r['realised_step_fpr']:.2f} %")
    print(f"wrote {args.out}/REPORT.md and results.json in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
