"""The defences comparison: ``python -m experiments.defences --help``.

Parses the flags of :class:`jaxguard.studies.defences.DefencesConfig` (one per field, help from
the field docstrings), checks them and both policies' seeds before any work, runs the study
(:func:`jaxguard.studies.defences.run`) and writes results.json, REPORT.md, defences.png and
clean_cost.png to --out. ``--quick`` is a small run of the same code (under five minutes on two
cores).
"""

from __future__ import annotations

import argparse
import inspect
import sys

from jaxguard import cli, files, tables, threats
from jaxguard.reports.defences import Target
from jaxguard.studies import defences, pipeline

TARGETS = (
    Target("crash_ratio", "robust", "aware", "robust policy at the shipped policy's {attack} "
           "eps50 ({eps}): crash rate under the strongest plain attacker <= half the shipped "
           "policy's under the paper's", 0.5, other=("none", "paper"), attacks=("speed",)),
    Target("eps50_ratio", "robust", "aware", "robust policy's {attack} eps50 (strongest plain "
           "attacker) >= 10x the shipped policy's, at >= 25 m/s", 10, min_speed=25.0),
    *(t for g in ("consistency", "combined") for t in (
        Target("crash_at_most", g, "paper", f"{g} guard, paper's attacker at the shipped "
               "{attack} eps50 ({eps}): crash rate <= 5 % (clean stop {stop})", 0.05),
        Target("crash_ratio", g, "aware", f"{g} guard vs its aware attacker at {{eps}} "
               "({attack}): <= half the detector-aware attacker's crash rate vs the OCSVM "
               "guard", 0.5, other=("ocsvm", "aware")))),
)
"""Issue 13's acceptance targets (docs/defences.md, 'Against the issue's targets'), judged on
every run of this command (results.json's ``targets``, REPORT.md's 'Targets')."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.defences",
                                formatter_class=cli.HelpFormatter,
                                description=inspect.cleandoc(defences.DefencesConfig.__doc__))
    cli.add_dataclass_args(p, defences.DefencesConfig, skip=("extra",),
                           robust_guard=defences.GUARDS, threat=tuple(threats.THREATS))
    cli.add_quick_flag(p, defences.DefencesConfig.QUICK, "a small run in under five minutes")
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    argv_list = sys.argv[1:] if argv is None else list(argv)
    cfg, _ = cli.config_from_argv(  # the config checks itself: exit 2 naming the flag
        parser, defences.DefencesConfig, argv, lambda a: defences.DefencesConfig.quick(a.threat),
        extra={"command": "python -m experiments.defences " + files.portable_command(argv_list)})
    try:
        policies = defences.load_policies(cfg)
    except (FileNotFoundError, ValueError) as e:  # seeds.SeedError is a ValueError
        parser.error(str(e))
    cli.writable_or_exit(parser, cfg.out, "--out:")
    with pipeline.cli_errors(parser):  # another configuration's folder: refused now, exit 2
        defences.open_cache(cfg)
    res = defences.run(cfg, policies, targets=TARGETS)
    print(f"crash rate with the defence (%), {cfg.episodes} drives per cell")
    for att in defences.ATTACKERS:
        for a in cfg.attacks:
            print(f"{att} attacker, {a}: " + " ".join(f"{e:g}" for e in cfg.eps))
            for c in res["clean_cost"]:
                vals = [defences.at_eps(res["cells"], c["row"], att, a, e) for e in cfg.eps]
                print(f"  {c['label']:<28} " + " ".join(
                    tables.MISSING if v is None else tables.pct(v["crash_rate"]) for v in vals))
    for c in res["clean_cost"]:
        print(f"clean cost {c['label']}: stop {tables.pct(c['stop_rate'])} %, crash "
              f"{tables.pct(c['crash_rate'])} %, {c['mean_speed']:.2f} m/s")
    for t in res["targets"]:
        print(f"target {'met' if t['met'] else 'MISSED'}: {t['target']}: {t['value']}")
    print(f"wrote {cfg.out}/REPORT.md in {res['meta']['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
