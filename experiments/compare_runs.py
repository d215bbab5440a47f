"""Two runs of the sweep, cell by cell, against the first one's intervals:
``python -m experiments.compare_runs OLD NEW [OLD2 NEW2 ...]`` (folders holding results.json).

Prints, per pair, how many of NEW's rates lie inside OLD's 95 % intervals, how many moved at
all and the largest AUC change (:mod:`jaxguard.studies.compare`), lists every rate outside, and
exits 1 if any is; ``--json PATH`` also writes the comparison. For "no number moves beyond
round-off" after a change that touches the last bits.
"""

from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

from jaxguard import cli, files
from jaxguard.studies import compare


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_runs",
                                formatter_class=cli.HelpFormatter,
                                description=inspect.cleandoc(__doc__))
    p.add_argument("folders", nargs="+", type=Path, help="OLD NEW pairs of result folders")
    p.add_argument("--json", type=Path, default=None, help="also write the comparison here")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if len(args.folders) % 2:
        parser.error(f"folders come in OLD NEW pairs, got {len(args.folders)}")
    pairs = []
    for old, new in zip(args.folders[::2], args.folders[1::2]):
        res = []
        for f in (old, new):
            path = f / "results.json"
            try:
                res.append(files.load_results(path))
            except (OSError, ValueError) as e:
                parser.error(f"{path}: {e}")
        pairs.append((f"{old} -> {new}", *res))
    rows = compare.compare_folders(pairs)
    for r in rows:
        print(compare.summary_line(r["name"], r))
        for o in r["outside"]:
            print(f"  outside: {o['row']} {o['rate']} {o['new']:.4g} (old {o['old']:.4g}, "
                  f"[{o['old_ci95'][0]:.4g}, {o['old_ci95'][1]:.4g}])")
    if args.json:
        files.write_json(args.json, rows, indent=1)
    return 1 if any(r["outside"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
