# The capture suite (issue 35): `cd benchmarks && dvc repro -R suite` renders each capture
# of benchmarks/suite/params.yaml (fixed seeds), runs the project's whole automatic
# pipeline on it in a temporary copy, scores it and writes the tables. Every stage runs
# from the repository root (wdir: ../..). `variant` picks the settings; each variant's
# records go to benchmarks/results/suite/<variant>/ (committed), and every variant's
# summary is rebuilt from its records.

stages:
  locate:
    foreach: ${captures}
    do:
      wdir: ../..
      cmd: >-
        python -m benchmarks.suite.locate --capture ${key}
        --out-source benchmarks/suite/data/sources/${key}.json
      always_changed: true  # the shared data may appear, vanish or change between runs
      deps:
        - benchmarks/suite/locate.py
        - benchmarks/suite/spec.py
        - benchmarks/suite/_stage.py
        - benchmarks/stages/locate.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
      params:
        - benchmarks/suite/params.yaml:
          - base.object
          - captures.${key}
      outs:
        - benchmarks/suite/data/sources/${key}.json:
            cache: false

  capture:
    foreach: ${captures}
    do:
      wdir: ../..
      cmd: >-
        python -m benchmarks.suite.capture --capture ${key}
        --in-source benchmarks/suite/data/sources/${key}.json
        --out-capture benchmarks/suite/data/${variant}/${key}
      deps:
        - benchmarks/suite/data/sources/${key}.json
        - benchmarks/suite/capture.py
        - benchmarks/suite/real.py
        - benchmarks/suite/spec.py
        - benchmarks/suite/_stage.py
        - benchmarks/stages/locate.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
        - pipeline/synth
        - pipeline/board.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/projection.py
        - pipeline/render/texels.py
        - pipeline/io/capture.py
        - pipeline/io/video.py
        - pipeline/io/mesh.py
        - pipeline/io/video_write.py
      params:
        - benchmarks/suite/params.yaml:
          - variant
          - base
          - variants.${variant}.max_side_px
          - variants.${variant}.synth
          - variants.${variant}.params
          - captures.${key}
        - params.yaml:
          - marker.board
      outs:
        - benchmarks/suite/data/${variant}/${key}

  run:
    foreach: ${captures}
    do:
      wdir: ../..
      cmd: >-
        python -m benchmarks.suite.run --capture ${key}
        --in-capture benchmarks/suite/data/${variant}/${key}
        --out-record benchmarks/results/suite/${variant}/${key}.json
      deps:
        - benchmarks/suite/data/${variant}/${key}
        - benchmarks/suite/run.py
        - benchmarks/suite/real.py
        - benchmarks/suite/score.py
        - benchmarks/suite/spec.py
        - benchmarks/suite/_stage.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
        - benchmarks/bench_demo.py
        - pipeline
        - stages
        - pyproject.toml
      params:
        - benchmarks/suite/params.yaml:
          - variant
          - variants.${variant}.params
          - captures.${key}
        - params.yaml:
          - frames
          - sfm
          - marker
          - mask
          - field
          - bounds
          - partial_mesh
          - joint_field
          - mesh
          - decimate
          - texture
          - eval
          - scale
          - register
      outs:
        - benchmarks/results/suite/${variant}/${key}.json:
            cache: false

  summary:
    foreach: ${variants}
    do:
      wdir: ../..
      cmd: >-
        python -m benchmarks.suite.summary --variant ${key}
        --in-records benchmarks/results/suite/${key}
        --out-md benchmarks/suite${item.suffix}.md
        --out-json benchmarks/results/suite${item.suffix}.json
        --out-summary benchmarks/results/suite${item.suffix}_summary.json
      deps:
        - benchmarks/results/suite/${key}
        - benchmarks/suite/summary.py
        - benchmarks/suite/spec.py
        - benchmarks/suite/_stage.py
        - benchmarks/bench_params.py
      params:
        - benchmarks/suite/params.yaml:
          - captures
          - targets
      outs:
        - benchmarks/suite${item.suffix}.md:
            cache: false
        - benchmarks/results/suite${item.suffix}.json:
            cache: false
        - benchmarks/results/suite${item.suffix}_summary.json:
            cache: false
