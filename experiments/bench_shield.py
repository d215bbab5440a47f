"""What the shield costs a sweep (not a test): ``python -m experiments.bench_shield --help``.

Runs the same sweep (``python -m experiments.sweep`` with ``--sweep-args``) without and with
``--shield R``, alternately (A B A B ...: a drift in the machine's speed falls on both), each
run in a fresh folder (nothing resumed) and in its own process (the compile time counted, as
a user's run pays it), and writes every run's wall time and the pairs' ratios to JSON, with
the medians: the issue's target is a ratio of at most 1.05.
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxguard import files

DEFAULT_ARGS = "--threat perception --episodes 200 --clean-episodes 200 --no-progress"
"""The sweep of the comparison: the world-unit grid, 200 drives a cell, its detectors and
guards as the defaults have them."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_shield", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep-args", default=DEFAULT_ARGS,
                   help=f"the sweep's arguments, one string (default: {DEFAULT_ARGS!r})")
    p.add_argument("--shield", type=float, default=1.09,
                   help="the shield's radius in the threat model's units (default: 1.09)")
    p.add_argument("--pairs", type=int, default=3, help="A/B pairs (default: 3)")
    p.add_argument("--out", type=Path, default=Path("experiments/results/bench_shield.json"))
    return p


def timed(args: list[str]) -> float:
    """Wall seconds of one sweep in a fresh folder, in its own process."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "experiments.sweep", *args, "--out",
                        str(Path(tmp) / "sweep")], check=True, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.pairs < 1:
        parser.error(f"--pairs must be >= 1, got {args.pairs}")
    if not args.shield >= 0:
        parser.error(f"--shield must be a radius >= 0, got {args.shield}")
    base = shlex.split(args.sweep_args)
    if "--shield" in base or "--out" in base:
        parser.error("--sweep-args must not hold --shield or --out (the benchmark sets them)")
    runs = []
    for i in range(args.pairs):
        a = timed(base)
        b = timed([*base, "--shield", f"{args.shield:g}"])
        runs.append({"pair": i, "bare_s": round(a, 2), "shielded_s": round(b, 2),
                     "ratio": round(b / a, 4)})
        print(f"pair {i}: bare {a:.1f} s, shielded {b:.1f} s, ratio {b / a:.3f}", flush=True)
        res = {"sweep_args": args.sweep_args, "shield": args.shield, "runs": runs,
               "median_bare_s": statistics.median(r["bare_s"] for r in runs),
               "median_shielded_s": statistics.median(r["shielded_s"] for r in runs),
               "median_ratio": statistics.median(r["ratio"] for r in runs),
               "versions": files.versions()}
        files.write_json(args.out, res, indent=1)  # after every pair: none is lost
    print(f"median ratio {res['median_ratio']:.3f} (bare {res['median_bare_s']:.1f} s, "
          f"shielded {res['median_shielded_s']:.1f} s); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
