"""The run cache every study stands on: the folder's identity, named stages, units, resume.

A study's run takes minutes to hours, so each finished stage is kept on disk and a run started
again with the same configuration reads it back instead of making it again. One
:class:`RunCache` holds a study's stages in one folder:

* the identity: a JSON file naming everything the stages' numbers depend on. A folder made with
  another identity is refused with :class:`CacheMismatch` (naming each differing field, its
  value there and here, and what to do), before anything is written; a folder that holds
  stages but no identity file (an older layout, or a foreign folder) is refused too, never
  misread. The identity file is written with the first stage, so that a run refused or
  stopped before it finished a stage leaves nothing behind;
* named stages, each one file written atomically (:mod:`jaxguard.files`: a temporary name, fsync,
  rename), so that a run killed at any instant leaves a stage whole or absent, never half
  written: record lists (``<name>.npz``, :func:`jaxguard.files.save_records`), flat arrays
  (``<name>.npz``, ``np.savez`` of a dict) or JSON (``<name>.json``);
* units within a stage (``<name>.units/<u>.npz``): the finished parts of a stage cut into blocks
  (:func:`jaxguard.executors.split`, the executors' ``on_unit``), kept until the stage is whole
  and then dropped, and handed back in unit order to the executor's ``cached``.

With ``identity=None`` the folder has no identity file and each stage's name carries what it
depends on (the parity study's runs, shared by every configuration that needs them).
"""

from __future__ import annotations

import io
import json
import re
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxguard import files

Records = list[dict[str, np.ndarray]]


class CacheMismatch(ValueError):
    """The folder holds a run of another configuration (or stages without an identity file).
    ``diff``: ``{field: (there, here)}`` of the differing fields (empty for a folder without an
    identity file). A ValueError, so that a command line's error handler
    (:func:`jaxguard.studies.pipeline.cli_errors`) turns it into exit 2 with its message."""

    def __init__(self, message: str, diff: Mapping[str, tuple[Any, Any]] | None = None):
        self.diff = dict(diff or {})
        super().__init__(message)


def identity_diff(there: Mapping, here: Mapping) -> dict[str, tuple[Any, Any]]:
    """``{field: (there, here)}`` of every field whose value differs (a missing one is None),
    in ``here``'s order, then ``there``'s."""
    return {k: (there.get(k), here.get(k)) for k in dict.fromkeys([*here, *there])
            if there.get(k) != here.get(k)}


class RunCache:
    """One study's stages in ``folder`` (stage files named ``<name>.npz`` / ``<name>.json``),
    with the identity ``identity`` (JSON values) in ``identity_file`` (default
    ``folder/identity.json``; None with ``identity=None``). Opening checks the folder and
    writes nothing: :class:`CacheMismatch` if it belongs to another identity. ``what`` names
    the study in the messages. :attr:`resumed`: the folder already held this run."""

    def __init__(self, folder: files.PathLike, identity: Mapping | None, *,
                 identity_file: files.PathLike | None = None, what: str = "run"):
        self.folder = Path(folder)
        self.identity = None if identity is None else json.loads(json.dumps(identity))
        self.what = what
        self.identity_file = None if identity is None else Path(
            identity_file if identity_file is not None else self.folder / "identity.json")
        self.resumed = False
        if self.identity_file is None:
            return
        if self.identity_file.exists():
            there = json.loads(self.identity_file.read_text())
            diff = identity_diff(there, self.identity)
            if diff:
                raise CacheMismatch(
                    f"{str(self.identity_file.parent)!r} holds a {what} with another "
                    f"configuration (differing fields, (there, here)): {diff}. Use another "
                    "--out, or delete the folder to start afresh.", diff)
            self.resumed = True
        elif self._stage_files():
            raise CacheMismatch(
                f"{str(self.folder)!r} holds cached stages but no identity file "
                f"({self.identity_file.name}): an older layout or another tool's folder, which "
                "cannot be told apart from another configuration. Use another --out, or delete "
                "the folder to start afresh.")

    # ---------------------------------------------------------------- paths and identity

    def path(self, name: str, suffix: str = ".npz") -> Path:
        """The file of stage ``name`` (a character a file name may not hold, such as the
        ``/`` of a learned attacker's path, is written ``_``)."""
        return self.folder / f"{_file_name(name)}{suffix}"

    def _stage_files(self) -> list[Path]:
        if not self.folder.is_dir():
            return []
        return [p for p in self.folder.iterdir()
                if p.suffix in (".npz", ".json") and p != self.identity_file
                or p.name.endswith(".units")]

    def _claim(self) -> None:
        """Write the identity file before the first stage (a stage never lies in a folder
        without its identity)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.identity_file is not None and not self.identity_file.exists():
            self.identity_file.parent.mkdir(parents=True, exist_ok=True)
            files.write_json(self.identity_file, self.identity)

    # ---------------------------------------------------------------- stages

    def has(self, name: str, suffix: str = ".npz") -> bool:
        """Whether stage ``name`` is finished (its file exists: written whole or not at all)."""
        return self.path(name, suffix).exists()

    def load(self, name: str) -> tuple[Records, dict[str, np.ndarray]]:
        """Stage ``name``'s records and extra (:func:`jaxguard.files.load_records`)."""
        return files.load_records(self.path(name))

    def save(self, name: str, records: Records, extra: Mapping[str, Any] | None = None) -> Path:
        """Stage ``name`` as records (:func:`jaxguard.files.save_records`), atomically; its
        units, now held by the stage, are dropped."""
        self._claim()
        path = files.save_records(self.path(name), records, dict(extra or {}))
        shutil.rmtree(self._units_dir(name), ignore_errors=True)
        return path

    def load_arrays(self, name: str) -> dict[str, np.ndarray]:
        """Stage ``name`` as the flat arrays :meth:`save_arrays` wrote (no pickles)."""
        with np.load(self.path(name), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def save_arrays(self, name: str, arrays: Mapping[str, Any]) -> Path:
        """Stage ``name`` as flat arrays (``np.savez`` of ``arrays``, keys as given), atomically."""
        self._claim()
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        return files.atomic_write(self.path(name), buf.getvalue())

    def load_json(self, name: str) -> Any:
        """Stage ``name`` as the JSON :meth:`save_json` wrote (floats round-trip exactly)."""
        return json.loads(self.path(name, ".json").read_text())

    def save_json(self, name: str, obj: Any) -> Path:
        """Stage ``name`` as JSON (:func:`jaxguard.files.write_json`), atomically."""
        self._claim()
        return files.write_json(self.path(name, ".json"), obj)

    def records(self, name: str, make: Callable[[], Records]) -> Records:
        """Stage ``name``'s records: read back if finished, else ``make()``d and saved."""
        if self.has(name):
            return self.load(name)[0]
        recs = make()
        self.save(name, recs)
        return recs

    def timed_records(self, name: str, make: Callable[[], Records],
                      timings: dict[str, float | None],
                      announce: Callable[[], None] | None = None) -> Records:
        """:meth:`records` that keeps the time each stage took: ``timings[name]`` the wall
        seconds of the run that made it (saved beside its records as ``wall_s``, so a resumed
        study reports it too; None for a stage saved without one); ``announce()`` is called
        before a stage is made, not when it is read back."""
        if self.has(name):
            recs, extra = self.load(name)
            timings[name] = float(extra["wall_s"]) if "wall_s" in extra else None
            return recs
        if announce is not None:
            announce()
        t = time.time()
        recs = make()
        timings[name] = round(time.time() - t, 1)
        self.save(name, recs, extra={"wall_s": timings[name]})
        return recs

    def json(self, name: str, make: Callable[[], Any]) -> Any:
        """Stage ``name`` as JSON: read back if finished, else ``make()``d and saved. What is
        returned is what was saved, read back, so a fresh run and a resumed one hand on the
        same values (tuples as lists, as JSON has them)."""
        if not self.has(name, ".json"):
            self.save_json(name, make())
        return self.load_json(name)

    # ---------------------------------------------------------------- units

    def _units_dir(self, name: str) -> Path:
        return self.folder / f"{_file_name(name)}.units"

    def units(self, name: str) -> dict[int, tuple[Records, dict[str, np.ndarray]]]:
        """The finished units of the unfinished stage ``name``, ``{u: (records, extra)}`` in
        unit order (by number, not by file name)."""
        d = self._units_dir(name)
        if not d.is_dir():
            return {}
        found = sorted((int(p.stem), p) for p in d.glob("*.npz") if p.stem.isdigit())
        return {u: files.load_records(p) for u, p in found}

    def save_unit(self, name: str, u: int, records: Records,
                  extra: Mapping[str, Any] | None = None) -> Path:
        """Unit ``u`` of stage ``name``, atomically, until :meth:`save` holds the stage."""
        self._claim()
        return files.save_records(self._units_dir(name) / f"{u}.npz", records, dict(extra or {}))


def run_stages(cache: RunCache | None, ex, policy, todo: Sequence[tuple[str, Any]], *,
               progress: bool = False, on_start: Callable[[str], None] | None = None,
               on_done: Callable[[str, dict], None] | None = None
               ) -> tuple[dict[str, Records], list[dict]]:
    """The records of each named call of ``todo`` (``[(stage, executors.Call)]``): a finished
    stage is read back; the others go to the executor ``ex`` at once (``ex.map``: on Ray they
    run side by side), with the finished units of a stage cut into blocks as its ``cached``,
    and each unit and each stage is saved the moment it arrives (its executor line as
    ``extra["made_by"]``), so that a run killed later resumes from them. ``on_start(stage)``,
    ``on_done(stage, line)``: as the executor starts and finishes a stage. Returns the records
    by stage and the executor lines of what was read back (made by an earlier run: their work
    counts there); ``cache=None``: nothing is read or kept."""
    got: dict[str, Records] = {}
    carried: list[dict] = []
    calls, cached = [], {}
    for name, call in todo:
        if cache is not None and cache.has(name):
            got[name], extra = cache.load(name)
            if "made_by" in extra:
                carried.extend(json.loads(str(extra["made_by"]))["tasks"])
            continue
        for u, (recs, extra) in ({} if cache is None else cache.units(name)).items():
            line = json.loads(str(extra["made_by"]))
            cached[(len(calls), u)] = (recs, line)
            carried.append(line)
        calls.append((name, call))

    def save_unit(i: int, u: int, recs: Records, line: dict) -> None:
        if cache is not None:
            cache.save_unit(calls[i][0], u, recs, {"made_by": json.dumps(line, sort_keys=True)})

    def done(i: int, recs: Records, line: dict) -> None:
        name = calls[i][0]
        if cache is not None:
            cache.save(name, recs, {"made_by": json.dumps(line, sort_keys=True)})
        got[name] = recs
        if on_done:
            on_done(name, line)

    if calls:
        ex.map(policy, [c for _, c in calls], on_done=done, progress=progress,
               on_start=None if on_start is None else (lambda i: on_start(calls[i][0])),
               on_unit=save_unit, cached=cached)
    return {name: got[name] for name, _ in todo}, carried


def _file_name(name: str) -> str:
    """``name`` as one file name: every character but letters, digits and ``_.@+=-`` as
    ``_`` (every stage name of the schedules is left as it is)."""
    return re.sub(r"[^\w.@+=-]", "_", name)
