"""Where a run's time goes to JAX: the seconds spent tracing, lowering and compiling, per test.

Opt-in (tests/conftest.py loads it when ``JAXGUARD_COMPILE_REPORT`` names a folder): each
process writes ``<folder>/<worker>.json``, ``{"jax": {test: {trace, lower, compile, load and
their counts}}, "wall": {test: seconds}, "programs": {test: [[function, compile s], ...]}}``.
``python tests/compile_report.py FOLDER`` prints the modules by wall time beside their compile
time; ``--programs`` also prints the functions whose programs took longest to compile, summed
over the run (how many distinct programs of one function the suite makes is what sharing a
configuration across tests would save). A cold-cache run of the whole suite is
what shows which tests compile most (the programs of subprocesses are not counted)."""

from __future__ import annotations

import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile",
          "/jax/compilation_cache/cache_retrieval_time_sec": "load"}

_current = ["<collection>"]
_jax: dict = defaultdict(lambda: defaultdict(float))
_wall: dict = {}
_programs: dict = defaultdict(list)


def _listen(event, duration, fun_name=None, **_):
    tag = EVENTS.get(event)
    if tag:
        _jax[_current[0]][tag] += duration
        _jax[_current[0]][tag + "_n"] += 1
        if tag == "compile" and fun_name is not None:
            _programs[_current[0]].append([str(fun_name), duration])


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listen)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current[0] = item.nodeid  # its fixtures' set-up and tear-down included
    start = time.monotonic()
    yield
    _wall[item.nodeid] = time.monotonic() - start
    _current[0] = "<between tests>"


def pytest_sessionfinish(session):
    if not _wall:  # the xdist controller runs no test
        return
    out = Path(os.environ["JAXGUARD_COMPILE_REPORT"])
    out.mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    (out / f"{worker}.json").write_text(json.dumps({"jax": _jax, "wall": _wall,
                                                "programs": _programs}))


def summary(folder: Path) -> list[tuple]:
    """``(module, wall s, trace s, lower s, compile s, programs compiled)``, slowest first."""
    mods: dict = defaultdict(lambda: defaultdict(float))
    for f in sorted(folder.glob("*.json")):
        d = json.loads(f.read_text())
        for test, v in d["jax"].items():
            for k, x in v.items():
                mods[test.split("::")[0]][k] += x
        for test, w in d["wall"].items():
            mods[test.split("::")[0]]["wall"] += w
    rows = [(m, c["wall"], c["trace"], c["lower"], c["compile"], int(c["compile_n"]))
            for m, c in mods.items()]
    return sorted(rows, key=lambda r: -r[1])


def programs(folder: Path, top: int = 40) -> list[tuple]:
    """``(function, compile s, programs, modules)`` of the ``top`` functions by compile time
    summed over the run, and the number of test modules that compiled them."""
    by: dict = defaultdict(lambda: [0.0, 0, set()])
    for f in sorted(folder.glob("*.json")):
        for test, progs in json.loads(f.read_text()).get("programs", {}).items():
            for name, secs in progs:
                row = by[name]
                row[0] += secs
                row[1] += 1
                row[2].add(test.split("::")[0])
    rows = sorted(((k, s, n, len(m)) for k, (s, n, m) in by.items()), key=lambda r: -r[1])
    return rows[:top]


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--programs"]
    if len(args) != 1 or not Path(args[0]).is_dir():
        sys.exit("usage: python tests/compile_report.py FOLDER [--programs] (FOLDER written by "
                 "a run with JAXGUARD_COMPILE_REPORT=FOLDER)")
    rows = summary(Path(args[0]))
    print(f"{'module':40s} {'wall s':>8s} {'trace':>7s} {'lower':>7s} {'compile':>8s} "
          f"{'programs':>8s}")
    for m, *v in rows:
        print(f"{m:40s} {v[0]:8.1f} {v[1]:7.1f} {v[2]:7.1f} {v[3]:8.1f} {v[4]:8d}")
    tot = [sum(r[i] for r in rows) for i in range(1, 6)]
    print(f"{'all':40s} {tot[0]:8.1f} {tot[1]:7.1f} {tot[2]:7.1f} {tot[3]:8.1f} {int(tot[4]):8d}")
    if "--programs" in sys.argv[1:]:
        print(f"\n{'function':50s} {'compile s':>9s} {'programs':>8s} {'modules':>7s}")
        for name, secs, n, m in programs(Path(args[0])):
            print(f"{name[:50]:50s} {secs:9.1f} {n:8d} {m:7d}")
