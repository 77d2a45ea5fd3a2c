"""The capture suite (issue 35): the whole automatic pipeline on captures unlike the demo.

``cd benchmarks && dvc repro -R suite`` renders every capture of benchmarks/suite/params.yaml
(fixed seeds), runs the project's own `dvc repro` on it in a temporary copy (no ground
truth before scoring), scores the final mesh against the truth and writes the tables
(docs/suite.md). Modules: ``spec`` (params, capture list, synth overrides), ``locate`` /
``capture`` / ``run`` / ``summary`` (the DVC stages), ``score`` (one run's record).
"""
