#!/usr/bin/env bash
# Fresh machine -> demo: set up, then `dvc repro` on the embedded default capture.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
neuralmeshing demo "$@"
