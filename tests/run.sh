#!/usr/bin/env bash
# The test command of the README: install the package with its test-only references and the
# extras the suite exercises (ray: tests/test_executors.py runs the Ray executor against the
# local one; sb3: tests/test_sb3.py checks imported agents against SB3's own forward pass;
# render: tests/test_render.py reads its MP4 back; bench: tests/test_batching.py runs the batching
# study's peers), lint with the repository's ruff config,
# run the suite. (.ci/run calls exactly this.)
#
# The suite runs on JAXGUARD_TEST_PROCS processes (default 2, one per core of the reference
# machine; 1 runs it in this process), a test file to a process so that its fixtures are
# built once, the Ray modules to one process so that one cluster starts (tests/conftest.py);
# every test has a time limit (pyproject.toml, pytest-timeout) and the slowest are listed at
# the end; the longest modules go first (tests/conftest.py, LONGEST). Extra arguments go to
# pytest (e.g. -k NAME).
#
# --fast (first argument): the daily tier, 1 m 37 s on 2 cores (3 m 45 s from a fresh clone, whose
# compilation cache is cold): no install (run the full command once first), lint, then the
# tests not marked slow, ray or highway_env (tests/conftest.py says what earns each mark).
# CI and the README run the full suite.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = "--fast" ]; then
  shift
  python -m ruff check .
  procs="${JAXGUARD_TEST_PROCS:-2}"
  parallel=()
  if [ "$procs" -gt 1 ]; then
    parallel=(-n "$procs" --dist loadgroup --no-loadscope-reorder)
  fi
  exec python -m pytest tests "${parallel[@]}" -m "not slow and not ray and not highway_env" \
    --durations=10 "$@"
fi
python -m pip install --quiet --disable-pip-version-check -e ".[dev,ray,sb3,render,bench]"
# the batching study's fourth peer, without the old requests and the torchvision its metadata asks
# for (pyproject.toml, the bench extra)
python -m pip install --quiet --disable-pip-version-check --no-deps torchattacks==3.5.1
python -m ruff check .
procs="${JAXGUARD_TEST_PROCS:-2}"
parallel=()
if [ "$procs" -gt 1 ]; then
  parallel=(-n "$procs" --dist loadgroup --no-loadscope-reorder)
fi
python -m pytest tests "${parallel[@]}" --durations=15 "$@"
