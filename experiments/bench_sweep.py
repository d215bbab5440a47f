"""Where the default sweep's time goes (not a test): ``python -m experiments.bench_sweep --help``.

Runs the default protocol (``python -m experiments.sweep``: every attack × ε, 11 detectors, the
three guards, offline scoring) at three sizes along each of its axes — episodes per cell, the
number of budgets in the grid, PGD steps — one axis at a time, the others at their defaults,
each run in a fresh folder (nothing resumed), and writes every run's stage wall times
(``meta.stage_wall_s``) and its whole wall time to JSON, so that docs/batching.md can say how
each stage's cost grows, measured rather than assumed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

from jaxguard import cli, files

AXES = {
    "episodes": (250, 500, 1000),
    # every grid keeps 0.5 and 3 (the operating curves' budgets) and 3 (the detection budget)
    "eps": ((0.0, 0.02, 0.5, 3.0), (0.0, 0.01, 0.02, 0.05, 0.1, 0.5, 1.0, 3.0), None),
    "steps": (5, 10, 20),
}
"""The sizes of each axis (None: the default grid, twelve budgets)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--axes", default="episodes,eps,steps",
                   help="comma list of the axes to measure (episodes, eps, steps)")
    p.add_argument("--out", type=Path, default=Path("experiments/results/bench_sweep.json"))
    return p


def main(argv=None) -> int:
    cli.compilation_cache()
    args = build_parser().parse_args(argv)
    axes = [a.strip() for a in args.axes.split(",") if a.strip()]
    bad = [a for a in axes if a not in AXES]
    if bad or not axes:
        build_parser().error(f"--axes must name some of {', '.join(AXES)}, got {args.axes!r}")
    import jaxguard
    from jaxguard.policy import SHIPPED_POLICY
    from jaxguard.studies import sweep

    policy = jaxguard.load_policy()
    base = sweep.SweepConfig(policy_sha256=files.sha256(SHIPPED_POLICY))
    runs, done = [], {}
    for axis in axes:
        for size in AXES[axis]:
            value = {"episodes": size, "steps": size, "eps": size}[axis]
            cfg = base if value is None else dataclasses.replace(base, **{axis: value})
            key = json.dumps(cfg.identity(), sort_keys=True)
            if key in done:  # the default config, already run on another axis: not again
                runs.append({**done[key], "axis": axis, "same_run_as": done[key]["axis"]})
                continue
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                res = sweep.run(cfg, policy, Path(tmp), progress=False)
                wall = time.perf_counter() - t0
            runs.append({"axis": axis, "episodes": cfg.episodes, "eps_count": len(cfg.eps),
                         "steps": cfg.steps, "wall_s": round(wall, 2),
                         "stage_wall_s": res["meta"]["stage_wall_s"]})
            done[key] = runs[-1]
            print(f"{axis} = {len(cfg.eps) if axis == 'eps' else value}: {wall:.0f} s",
                  file=sys.stderr, flush=True)
    files.write_json(args.out, {"runs": runs, "versions": files.versions()}, indent=1)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
