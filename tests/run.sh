#!/usr/bin/env bash
# The test command of the README: install the package with its test-only references and the Ray
# extra (tests/test_executors.py runs the Ray executor against the local one), lint with
# the repository's ruff config, run the suite. (.ci/run calls exactly this.)
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install --quiet --disable-pip-version-check -e ".[dev,ray]"
python -m ruff check .
python -m pytest tests "$@"
