"""Benchmarks: scripts (bench_*.py) and the Table I DVC project (dvc.yaml, stages/)."""
