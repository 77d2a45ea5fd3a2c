#!/usr/bin/env bash
# Benchmarks and slow tests (not part of CI's default run); results in benchmarks/results/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH"
python -m pytest -m slow "$@" || [ $? -eq 5 ]  # 5: no slow test selected
for b in benchmarks/bench_*.py; do
  [ "$b" = benchmarks/bench_params.py ] || python "$b"  # bench_params.py: the table's params
done
(cd benchmarks && python -m dvc repro)  # Table I: benchmarks/table.md, table.tex
