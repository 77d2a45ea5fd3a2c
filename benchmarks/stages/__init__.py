"""Stages of the Table I benchmark project (benchmarks/dvc.yaml; run from the repo root)."""
