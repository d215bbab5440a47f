"""Sweep folders made before results.json kept its large tables once:
``python -m experiments.compact_results FOLDER [FOLDER ...] [--check]``.

Every sweep results.json under the folders that still holds ``guarded`` or
``operating_curves`` as lists gets them written once, to ``guarded.csv`` and
``operating_curves.csv`` (every field, value for value), with a stub in their place
(:func:`jaxguard.files.write_results`). Each file is read back with
:func:`jaxguard.files.load_results` and compared with what it held before, value for value.
A file that would not read back the same is restored and named, and the command exits 1.
``--check`` only lists what it would rewrite (exit 1 if anything).
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from pathlib import Path

from jaxguard import cli, files
from jaxguard.reports.sweep import TABLES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.compact_results",
                                formatter_class=cli.HelpFormatter,
                                description=inspect.cleandoc(__doc__))
    p.add_argument("folders", nargs="+", type=Path, help="folders searched for results.json")
    p.add_argument("--check", action="store_true",
                   help="list the files that still hold their tables; write nothing")
    return p


def pending(path: Path) -> dict | None:
    """The results of ``path`` if it is a sweep's that still holds a table inline."""
    try:
        res = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not (isinstance(res, dict) and "breaking_point" in res):  # a sweep's results
        return None
    if any(isinstance(res.get(k), list) and files.table_schema(res[k]) for k in TABLES):
        return res
    return None


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for f in args.folders:
        if not f.is_dir():
            parser.error(f"{str(f)!r} is not a folder")
    todo = [(p, res) for f in args.folders for p in sorted(f.rglob("results.json"))
            if (res := pending(p)) is not None]
    bad = []
    for path, res in todo:
        if args.check:
            print(f"would compact {path}")
            continue
        before = path.read_bytes()
        old_csvs = {n: (path.parent / n).read_bytes() if (path.parent / n).exists() else None
                    for n in TABLES.values()}
        files.write_results(path.parent, res, TABLES)
        if files.load_results(path) != res:  # never lose a value: put everything back
            files.atomic_write(path, before)
            for n, data in old_csvs.items():
                if data is None:
                    (path.parent / n).unlink(missing_ok=True)
                else:
                    files.atomic_write(path.parent / n, data)
            bad.append(path)
            print(f"NOT compacted (would not read back the same): {path}", file=sys.stderr)
            continue
        print(f"compacted {path}: {len(before) // 1024} KB -> {path.stat().st_size // 1024} KB")
    if args.check:
        return 1 if todo else 0
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
