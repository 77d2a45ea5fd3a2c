#!/usr/bin/env bash
# Fresh machine -> tests: set up, lint, then the default (not slow) test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
NM_SETUP_BROWSER=1 bash scripts/setup.sh  # + headless Chromium for the report's test
export PATH="$PWD/.venv/bin:$PATH"
ruff check pipeline stages tests benchmarks
python -m pytest "$@"
