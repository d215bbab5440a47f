"""Train a learned adversary against a victim: ``python -m experiments.train_adversary --help``.

ATLA's optimal attack (jaxguard.adversary): a Gaussian PPO policy that sees the true scene and
chooses the perturbation inside the threat model's set of radius --eps; reward = minus the
victim's reward plus a crash bonus. With --scan, one adversary per combination of the listed
values, the strongest (the victim's crash rate on the selection drives, a seed stream apart
from training and every evaluation) kept at --out, every one reported in OUT.scan.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np

from jaxguard import adversary, attacked_rollouts, cli, envs, files, seeds, threats


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.train_adversary",
        description=(
            "Train ATLA's optimal attack against --victim with jaxguard's PPO (a Gaussian "
            "policy over the perturbation, squashed by tanh, scaled to --eps in --threat's "
            "units and projected onto its set). Writes OUT.msgpack (flax bytes) and OUT.json "
            "(its config, the victim's sha256, the training seeds, the reward curve). Every "
            "study runs it as --attacks learned:OUT.msgpack. Speed on 2 cores: about 8k "
            "env-steps/s on envpool (1M steps: about 2 minutes). --scan FIELD=V1,V2 ... trains "
            "one adversary per combination and keeps the strongest on --select-episodes "
            "drives of the adversary_select stream (model selection: never the evaluation "
            "stream). --shield R trains against the shielded agent, --certified-r R against "
            "the smoothed policy behind the certified guard (a stop ends the drive and costs "
            "the adversary the drive's remaining steps)."),
        formatter_class=cli.HelpFormatter)
    cli.add_dataclass_args(p, adversary.AdversaryConfig, backend=list(envs.BACKENDS),
                           threat=list(threats.THREATS), kind=list(adversary.KINDS),
                           pa_ad_actor=["ce", "cos"])
    p.add_argument("--out", type=Path, required=True,
                   help="the checkpoint to write: OUT.msgpack and OUT.json")
    p.add_argument("--scan", nargs="*", default=[], metavar="FIELD=V1,V2",
                   help="hyper-parameters to scan (fields of this command, e.g. lr=3e-4,1e-3 "
                   "crash_bonus=0,5); the strongest is kept at --out")
    p.add_argument("--select-episodes", type=int, default=200,
                   help="drives of the adversary_select stream that judge each scanned "
                   "adversary (and the kept one's reported strength)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_scan(parser, items, base: adversary.AdversaryConfig) -> list[dict]:
    """The scan's combinations ``[{field: value}]`` (one empty dict without --scan)."""
    fields = {f.name: f.type for f in dataclasses.fields(base)}
    grid = {}
    for item in items:
        name, _, values = item.partition("=")
        name = name.strip().replace("-", "_")
        if name not in fields or name == "victim":
            parser.error(f"--scan {item!r}: unknown field {name!r}; expected one of "
                         f"{', '.join(n for n in fields if n != 'victim')}")
        kind = type(getattr(base, name))
        try:
            grid[name] = [kind(v) for v in values.split(",") if v.strip()]
        except ValueError as e:
            parser.error(f"--scan {item!r}: {e}")
        if not grid[name]:
            parser.error(f"--scan {item!r} lists no value")
    return [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] or [{}]


def crash_rate(path: Path, cfg: adversary.AdversaryConfig, victim, episodes: int) -> float:
    """The victim's crash rate under the adversary at ``path`` on the selection drives (behind
    its defence: a drive the certified guard stopped did not crash)."""
    scn = victim.scenario()
    attack = adversary.learned_attack(str(path), threats.get(cfg.threat).on(scn))
    dec = cfg.decision(scn)
    (rec,) = attacked_rollouts.run_conditions(
        victim, [attacked_rollouts.Condition(f"learned:{path}", cfg.eps)], episodes,
        backend=cfg.backend, seed=seeds.ADVERSARY_SELECT, attack=attack, scenario=scn,
        **({} if dec is None else {"decision": dec}))
    return float(np.mean(cfg.guarded_crashes(rec)))


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        base = cli.dataclass_from_args(adversary.AdversaryConfig, args).validate()
    except ValueError as e:
        parser.error(str(e))
    if args.select_episodes < 1:
        parser.error(f"--select-episodes must be >= 1, got {args.select_episodes}")
    combos = parse_scan(parser, args.scan, base)
    try:
        cfgs = [dataclasses.replace(base, **c).validate() for c in combos]
    except ValueError as e:
        parser.error(f"--scan: {e}")
    from jaxguard.policy import load_policy

    try:
        victim = load_policy(base.victim)
    except (FileNotFoundError, ValueError) as e:
        parser.error(f"--victim {e}")
    cli.writable_or_exit(parser, args.out.parent if str(args.out.parent) else Path("."))
    out_mp, out_js = adversary.checkpoint_paths(args.out)
    out = out_mp.with_name(out_mp.name[:-len(".msgpack")])
    tried = []
    for i, (cfg, combo) in enumerate(zip(cfgs, combos)):
        path = out if len(cfgs) == 1 else out.parent / f"{out.name}-scan{i}"
        _, history = adversary.train(cfg, path, victim=victim, progress=not args.no_progress)
        mp, _ = adversary.checkpoint_paths(path)
        rate = crash_rate(mp, cfg, victim, args.select_episodes)
        tail = history[-1]
        tried.append({"scan": combo, "path": files.portable(mp),
                      "select_crash_rate": rate, "train_crash_rate": tail.get(
                          "victim_crash_rate"), "wall_s": tail["wall_s"]})
        print(f"adversary {i + 1}/{len(cfgs)} {combo or ''}: victim crashes "
              f"{100 * rate:.1f} % of {args.select_episodes} selection drives (training: "
              f"{100 * (tail.get('victim_crash_rate') or 0):.1f} %), {tail['wall_s']:.0f} s")
    best = max(range(len(tried)), key=lambda j: tried[j]["select_crash_rate"])
    if len(cfgs) > 1:
        src = adversary.checkpoint_paths(out.parent / f"{out.name}-scan{best}")
        for dst, s_ in zip((out_mp, out_js), src):  # the weights first, as experiments.train
            files.atomic_write(dst, s_.read_bytes())
        files.write_json(out.parent / f"{out.name}.scan.json", {
            "victim": files.portable_spec(base.victim), "eps": base.eps, "threat": base.threat,
            "select_episodes": args.select_episodes,
            "select_seeds": [seeds.ADVERSARY_SELECT, seeds.ADVERSARY_SELECT + seeds.WIDTH],
            "tried": len(tried), "kept": best, "runs": tried})
    print(f"kept {out_mp}: the victim crashes "
          f"{100 * tried[best]['select_crash_rate']:.1f} % of the selection drives at eps "
          f"{base.eps:g} ({base.threat}); {len(tried)} tried")
    return 0


if __name__ == "__main__":
    sys.exit(main())
