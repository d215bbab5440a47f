"""The suite's shared set-up: one persistent compilation cache, one Ray cluster, one small sweep.

Set here, before any test module imports JAX: the compilation cache (``.cache/xla`` in the
checkout, ignored by git) lets a test that builds the same program as an earlier one, in this
process, a subprocess or a Ray worker, load it instead of compiling it again; it changes no
number (the program is keyed by its own hash).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "xla"))
# every program, the small ones too: most of the suite's five thousand programs compile in
# under 0.2 s, and recompiling them was half a warm run (test_detectors.py: 87 s warm at a
# 0.2 s floor, 48 s with none; a cold run is as fast either way)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

# JAXGUARD_COMPILE_REPORT=FOLDER: each test's tracing, lowering and compiling seconds
# (tests/compile_report.py, which prints them)
if os.environ.get("JAXGUARD_COMPILE_REPORT"):
    pytest_plugins = ["compile_report"]

# The Ray cluster's CPUs: as many as the executor tests' largest worker count, so that every
# test's tasks can run side by side on one cluster started once.
RAY_CPUS = 3


@pytest.fixture(scope="session")
def ray_cluster():
    """One local Ray cluster for the whole session (each start costs seconds, and each new
    worker imports JAX and compiles): the executors find it running and leave it up. Ray is
    part of what the suite installs (tests/run.sh), so its absence fails the tests that use it
    rather than skipping them."""
    import ray

    from jaxguard import executors

    if not ray.is_initialized():
        executors.start_cluster(ray, RAY_CPUS)
    yield ray
    ray.shutdown()


# --------------------------------------------------------------------------- the tiers
# `bash tests/run.sh --fast` runs -m "not slow and not ray and not highway_env": the unit
# tests, in 1 m 37 s on 2 cores (3 m 45 s from a fresh clone); the full run (CI, the README) runs
# them all.
# A test is `slow` by its own mark or by a fixture that runs a study (STUDY_FIXTURES: deselecting
# `slow` must not build them anyway); `ray` by using the session's cluster; `highway_env` by
# stepping the reference simulator (a "highway-env" parameter, or its own mark).

STUDY_FIXTURES = {"toy_run", "tiny_run", "tiny_study", "local_run", "local_block_run",
                  "small_run"}
"""Module fixtures that run a whole study or sweep (tens of seconds each)."""


RAY_MODULES = ("test_executors.py", "test_security.py")
"""The modules whose tests use the Ray cluster: one xdist group, so one worker starts one
cluster for all of them (tests/run.sh runs ``--dist loadgroup``)."""


LONGEST = ("test_wrappers.py", *RAY_MODULES, "test_shield.py", "test_envs.py", "test_sweep.py",
           "test_attacks.py", "test_scenarios.py", "test_strongest.py", "test_parity.py",
           "test_render.py", "test_certify.py", "test_defences.py", "test_docs.py")
"""The modules that take longest on 2 cores (a full run's durations, session 21), handed to the
workers first: xdist deals a group to whichever worker is free, in collection order (tests/run.sh
passes ``--no-loadscope-reorder``: xdist's own order, most tests first, sent test_wrappers.py's
six long tests last and left one worker alone with them for the run's last minutes). The rest
follow in alphabetical order; the order changes no test's outcome, only which worker runs it
when."""


def _longest_first(items):
    rank = {m: i for i, m in enumerate(LONGEST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0].rsplit("/", 1)[-1],
                                         len(LONGEST)))  # stable: a module's own order stays


def _ray_users_together(items):
    """The cluster's users one after another, so that it starts once: the first Ray module's at
    its end, the next one's at its start (each module's tests stay together, so its module
    fixtures are built once)."""
    def key(item):
        module = item.nodeid.split("::")[0].rsplit("/", 1)[-1]
        if module not in RAY_MODULES:
            return 0
        uses = "ray_cluster" in getattr(item, "fixturenames", ())
        return (1 if uses else 0) if module == RAY_MODULES[0] else (0 if uses else 1)
    by_module: dict[str, list] = {}
    for item in items:
        by_module.setdefault(item.nodeid.split("::")[0], []).append(item)
    items[:] = [i for group in by_module.values() for i in sorted(group, key=key)]


@pytest.hookimpl(tryfirst=True)  # before -m deselects by the marks added here, and before
def pytest_collection_modifyitems(config, items):  # xdist reads the groups
    _ray_users_together(items)
    _longest_first(items)
    for item in items:
        # a file to a worker (its module fixtures built once), the Ray modules together
        module = item.nodeid.split("::")[0]
        group = "ray" if module.rsplit("/", 1)[-1] in RAY_MODULES else module
        item.add_marker(pytest.mark.xdist_group(group))
        names = set(getattr(item, "fixturenames", ()))
        if names & STUDY_FIXTURES:
            item.add_marker(pytest.mark.slow)
        if "ray_cluster" in names:
            item.add_marker(pytest.mark.ray)
        params = getattr(getattr(item, "callspec", None), "params", {})
        if any(isinstance(v, str) and v == "highway-env" for v in params.values()):
            item.add_marker(pytest.mark.highway_env)
