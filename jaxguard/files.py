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
