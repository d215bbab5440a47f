#!/usr/bin/env bash
# The test command of the README: install the package with its test-only references and the
# extras the suite exercises (ray: tests/test_executors.py runs the Ray executor against the
# local one; sb3: tests/test_sb3.py checks imported agents against SB3's own forward pass;
# render: tests/test_render.py reads its MP4 back), lint with the repository's ruff config,
# run the suite. (.ci/run calls exactly this.)
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install --quiet --disable-pip-version-check -e ".[dev,ray,sb3,render]"
python -m ruff check .
python -m pytest tests "$@"
