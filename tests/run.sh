#!/usr/bin/env bash
# The test command of the README: install the package with its test-only references, run the suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install --quiet --disable-pip-version-check -e ".[dev]"
python -m pytest tests "$@"
