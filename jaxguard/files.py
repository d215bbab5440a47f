"""Files: every write is atomic and durable, every cache is plain arrays, never pickles.

A result a run took minutes to make must survive a kill at any instant, so each file is written
to a temporary name in the same folder, flushed and fsynced, then renamed over the target (a
rename within a folder is atomic on POSIX): a reader sees the old file or the new one, never half
of one. Caches are ``.npz`` archives of per-condition record dicts (``np.load(allow_pickle=False)``
reads them back); JSON is written with ``allow_nan=False`` so a NaN never slips into a results
file that other tools parse.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import platform
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

PathLike = str | os.PathLike

# the packages whose versions a results file records (what its numbers depend on)
VERSIONED = ("jax", "flax", "optax", "numpy", "highway-env", "gymnasium", "envpool",
             "scikit-learn", "jaxguard")


def atomic_write(path: PathLike, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably (temporary file, fsync, rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_json(path: PathLike, obj: Any, *, indent: int = 1) -> Path:
    """``obj`` as JSON (no NaN or infinity allowed), atomically."""
    return atomic_write(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")


def to_csv(rows: Iterable[dict], columns: Sequence[str]) -> str:
    """CSV text of ``rows`` restricted to ``columns``; a ``ci95`` pair becomes ``ci95_lo``,
    ``ci95_hi`` and None an empty cell."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        flat = dict(r)
        if "ci95" in flat:
            flat["ci95_lo"], flat["ci95_hi"] = flat.pop("ci95")
        w.writerow(["" if flat.get(c) is None else flat.get(c) for c in columns])
    return buf.getvalue()


def write_csv(path: PathLike, rows: Iterable[dict], columns: Sequence[str]) -> Path:
    return atomic_write(path, to_csv(rows, columns))


# --------------------------------------------------------------------------- results and tables
# A results file holds a study's tables once: a table of flat rows (one key set) lives in a CSV
# beside results.json, and results.json keeps its place with a stub naming the file, the row
# count and each column's codec (:func:`write_results`); :func:`load_results` puts the rows
# back, value for value (a float is written as its repr, which reads back to the same bits).

TABLE = "$table"
"""The key of a table stub in results.json: ``{"$table": "guarded.csv", "rows": N,
"columns": [[key, codec], ...]}``."""

CODECS = ("bool", "int", "float", "str", "pair", "json")
"""How a column's cells are written: None is an empty cell in every codec but ``json``
(``null``); ``pair`` is a ``[lo, hi]`` of floats (an interval) as two columns ``KEY_lo``,
``KEY_hi``; ``json`` is each cell's JSON text (lists, dicts, mixed types)."""


def _codec(values: list) -> str:
    vals = [v for v in values if v is not None]
    if all(isinstance(v, bool) for v in vals):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return "int"
    if all(isinstance(v, float) for v in vals):
        return "float"
    if all(isinstance(v, str) and v != "" for v in vals):
        return "str"
    if all(isinstance(v, list) and len(v) == 2 and all(type(x) is float for x in v)
           for v in vals):
        return "pair"
    return "json"


def table_schema(rows: Sequence[dict]) -> list[list[str]] | None:
    """Each key of ``rows`` with its codec (:data:`CODECS`), or None when the rows are no table
    (none, not all dicts, or not one key set in one order)."""
    if not rows or not all(isinstance(r, dict) for r in rows):
        return None
    keys = list(rows[0])
    if any(list(r) != keys for r in rows):
        return None
    schema = [[k, _codec([r[k] for r in rows])] for k in keys]
    header = _header(schema)
    return schema if len(set(header)) == len(header) else None


def _header(schema) -> list[str]:
    return [h for k, c in schema for h in ((f"{k}_lo", f"{k}_hi") if c == "pair" else (k,))]


def _cells(v, codec: str) -> list[str]:
    if codec == "json":
        return [json.dumps(v, allow_nan=False)]
    if codec == "pair":
        return ["", ""] if v is None else [repr(float(v[0])), repr(float(v[1]))]
    if v is None:
        return [""]
    return [repr(v) if codec == "float" else str(v)]


def _value(cells: list[str], codec: str):
    if codec == "json":
        return json.loads(cells[0])
    if codec == "pair":
        return None if cells == ["", ""] else [float(cells[0]), float(cells[1])]
    (c,) = cells
    if c == "":
        return None
    return {"bool": lambda x: x == "True", "int": int, "float": float, "str": str}[codec](c)


def table_csv(rows: Sequence[dict], schema) -> str:
    """The CSV text of ``rows`` under ``schema`` (:func:`table_schema`)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_header(schema))
    for r in rows:
        w.writerow([c for k, codec in schema for c in _cells(r[k], codec)])
    return buf.getvalue()


def read_table(path: PathLike, schema, rows: int | None = None) -> list[dict]:
    """The rows :func:`table_csv` wrote to ``path``; a header or a row count that is not the
    stub's is refused by name (the CSV was edited or belongs to another run)."""
    with open(path, newline="", encoding="utf-8") as f:
        lines = list(csv.reader(f))
    if not lines or lines[0] != _header(schema):
        raise ValueError(f"{path}: its header is not the one results.json records")
    widths = [2 if c == "pair" else 1 for _, c in schema]
    out = []
    for cells in lines[1:]:
        row, i = {}, 0
        for (k, codec), n in zip(schema, widths, strict=True):
            row[k] = _value(cells[i:i + n], codec)
            i += n
        out.append(row)
    if rows is not None and len(out) != rows:
        raise ValueError(f"{path}: {len(out)} rows, results.json records {rows}")
    return out


def write_results(folder: PathLike, res: dict, tables: dict[str, str]) -> Path:
    """``res`` as ``folder/results.json``, each of its ``tables`` (``{key: "name.csv"}``) that
    is a table (:func:`table_schema`) written once, to its CSV, with a stub in its place; the
    CSVs first, so a results.json never names a file not yet written."""
    folder = Path(folder)
    out = dict(res)
    for key, name in tables.items():
        schema = table_schema(res.get(key) or [])
        if schema is not None:
            atomic_write(folder / name, table_csv(res[key], schema))
            out[key] = {TABLE: name, "rows": len(res[key]), "columns": schema}
    return write_json(folder / "results.json", out)


def load_results(path: PathLike) -> dict:
    """A results.json with its tables read back from their CSVs (:func:`write_results`); a
    results.json without stubs reads as it is."""
    path = Path(path)
    res = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(res, dict):
        return res
    return {k: read_table(path.parent / v[TABLE], v["columns"], v["rows"])
            if isinstance(v, dict) and TABLE in v else v for k, v in res.items()}


def save_records(path: PathLike, records: list[dict[str, np.ndarray]],
                 extra: dict[str, Any] | None = None) -> Path:
    """A list of record dicts (one per condition) as one ``.npz`` (``"{i}/{field}"`` keys;
    ``extra`` under ``"extra/{key}"``), atomically."""
    arrays = {f"{i}/{k}": np.asarray(v) for i, r in enumerate(records) for k, v in r.items()}
    for k, v in (extra or {}).items():
        arrays[f"extra/{k}"] = np.asarray(v)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write(path, buf.getvalue())


def load_records(path: PathLike) -> tuple[list[dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """The inverse of :func:`save_records`: ``(records, extra)``; never unpickles."""
    recs: dict[int, dict] = {}
    extra = {}
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            head, key = name.split("/", 1)
            if head == "extra":
                extra[key] = z[name]
            else:
                recs.setdefault(int(head), {})[key] = z[name]
    return [recs[i] for i in sorted(recs)], extra


REPO = Path(__file__).resolve().parents[1]
"""The folder that holds the package (a checkout's root; site-packages for an installed one)."""


def portable(path: PathLike | str) -> str:
    """``path`` as a result records it, so that results travel between machines: a relative
    path as given; an absolute one relative to the repository (:data:`REPO`) or else to the
    working directory when it lies inside one of them, else its file name alone (a policy
    outside both is named by the sha256 the results record beside it)."""
    s = str(path)
    if not os.path.isabs(s):
        return s
    p = Path(s).resolve()
    for base in (REPO, Path.cwd().resolve()):
        if p.is_relative_to(base):
            return p.relative_to(base).as_posix()
    return p.name


SPEC_PREFIXES = ("sb3:", "torch:")
"""``jaxguard.sb3.PREFIX`` and ``jaxguard.torch_agent.PREFIX`` (both import this module, so it
spells them; tests/test_files.py checks they agree)."""


def portable_spec(spec: str) -> str:
    """A policy spec (a name, a path, ``sb3:PATH``, ``torch:PATH``) with its path made
    :func:`portable`; a name such as ``shipped`` is kept."""
    s = str(spec)
    for prefix in SPEC_PREFIXES:
        if s.startswith(prefix):
            return prefix + portable(s[len(prefix):])
    return portable(s)


POLICY_FIELDS = ("policy", "smoothing_base", "robust_perception_policy", "init_from")
"""The configuration fields that name a policy by a path."""


def portable_fields(d: dict) -> dict:
    """``d`` with each of :data:`POLICY_FIELDS` it holds (a non-empty string) made
    :func:`portable_spec` (in place; returned for chaining)."""
    for k in POLICY_FIELDS:
        if isinstance(d.get(k), str) and d[k]:
            d[k] = portable_spec(d[k])
    return d


def portable_command(argv: Sequence[str]) -> str:
    """A command line as a result records it: each absolute path among ``argv`` (a flag's
    value, or after ``=``) made :func:`portable`."""
    out = []
    for a in argv:
        flag, eq, value = a.partition("=")
        if eq and flag.startswith("--"):
            out.append(f"{flag}={portable_spec(value)}")
        else:
            out.append(portable_spec(a))
    return " ".join(out)


def sha256(path: PathLike) -> str:
    """Hex SHA-256 of a file's bytes (names the exact policy a result was made with)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def versions() -> dict[str, str]:
    """Python and the versions of the packages the numbers depend on (those installed)."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in VERSIONED:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def check_writable(folder: PathLike) -> Path:
    """Check that ``folder`` can be created (if it is missing) and written to, before any work;
    raises OSError naming the folder. It leaves nothing behind: the folders it had to create
    for the probe are removed again, so that a run refused later (a seed overlap, a cluster
    that cannot be reached) leaves no empty ``--out``; the run creates its folder when it
    writes."""
    folder = Path(folder)
    missing = [p for p in (folder, *folder.parents) if not p.exists()]
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise OSError(f"{str(folder)!r} is not a writable folder: {e}") from None
    finally:
        for p in missing:  # deepest first
            with contextlib.suppress(OSError):
                p.rmdir()
    return folder
