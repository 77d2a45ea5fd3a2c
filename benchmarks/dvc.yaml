# The Table I benchmark (issue 6): `cd benchmarks && dvc repro` regenerates table.md and
# table.tex. Every stage runs from the repository root (wdir: ..) so `python -m
# benchmarks.stages.X` and the pipeline import as in the main project; paths are relative
# to the root. Each stage reads `variant` and `variants.<variant>` of benchmarks/params.yaml
# (plus its object's entry). The shared meshes ($NM_SHARED_DATA or ../shared/data) live
# outside the repository and may be absent: the `locate` stage (always run, seconds) writes
# their availability and file hashes, which the capture depends on.

stages:
  locate:
    foreach: ${objects}
    do:
      wdir: ..
      cmd: >-
        python -m benchmarks.stages.locate --params benchmarks/params.yaml --object ${key}
        --out-source benchmarks/data/${key}/source.json
      always_changed: true  # the shared data may appear, vanish or change between runs
      deps:
        - benchmarks/stages/locate.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
      params:
        - benchmarks/params.yaml:
          - objects.${key}
      outs:
        - benchmarks/data/${key}/source.json:
            cache: false

  capture:
    foreach: ${objects}
    do:
      wdir: ..
      cmd: >-
        python -m benchmarks.stages.capture --params benchmarks/params.yaml --object ${key}
        --in-source benchmarks/data/${key}/source.json
        --out-capture benchmarks/data/${key}/capture
      deps:
        - benchmarks/data/${key}/source.json
        - benchmarks/stages/locate.py
        - benchmarks/stages/capture.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
        - stages/frames.py
        - pipeline/synth
        - pipeline/render/texels.py
        - pipeline/frames.py
        - pipeline/mask
        - pipeline/hull.py
        - pipeline/projection.py
        - pipeline/carve.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/io/cameras.py
        - pipeline/io/capture.py
        - pipeline/io/masks.py
        - pipeline/io/mesh.py
        - pipeline/io/stage_inputs.py
        - pipeline/io/video.py
        - pipeline/io/video_write.py
        - pipeline/board.py
      params:
        - benchmarks/params.yaml:
          - variant
          - variants.${variant}.capture
          - objects.${key}
      outs:
        - benchmarks/data/${key}/capture

  train_sdf:
    foreach: ${objects}
    do:
      wdir: ..
      cmd: >-
        python -m benchmarks.stages.train_sdf --params benchmarks/params.yaml --object ${key}
        --in-capture benchmarks/data/${key}/capture --out-sdf benchmarks/data/${key}/sdf
      deps:
        - benchmarks/data/${key}/capture
        - benchmarks/stages/train_sdf.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
        - stages/joint_field.py
        - stages/field.py
        - pipeline/field
        - pipeline/hull.py
        - pipeline/projection.py
        - pipeline/carve.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/io/fanin.py
        - pipeline/io/field.py
        - pipeline/io/masks.py
        - pipeline/io/stage_inputs.py
        - pipeline/io/views.py
      params:
        - benchmarks/params.yaml:
          - variant
          - variants.${variant}.field
          - variants.${variant}.torch_threads
      outs:
        - benchmarks/data/${key}/sdf

  sdf_mesh:
    matrix:
      object: ${objects}
      method: ${sdf_methods}
    wdir: ..
    cmd: >-
      python -m benchmarks.stages.sdf_mesh --params benchmarks/params.yaml
      --object ${item.object} --method ${item.method}
      --in-capture benchmarks/data/${item.object}/capture
      --in-sdf benchmarks/data/${item.object}/sdf
      --out-mesh benchmarks/data/${item.object}/meshes/${item.method}
    deps:
      - benchmarks/data/${item.object}/capture
      - benchmarks/data/${item.object}/sdf
      - benchmarks/stages/sdf_mesh.py
      - benchmarks/stages/_bench.py
      - benchmarks/bench_params.py
      - stages/mesh.py
      - stages/partial_mesh.py
      - stages/decimate.py
      - stages/texture.py
      - pipeline/field
      - pipeline/mesh
      - pipeline/texture
      - pipeline/render
      - pipeline/synth
      - pipeline/board.py
      - pipeline/dimensions.py
      - pipeline/projection.py
      - pipeline/cameras.py
      - pipeline/geometry.py
      - pipeline/io/export.py
      - pipeline/io/fanin.py
      - pipeline/io/field.py
      - pipeline/io/masks.py
      - pipeline/io/mesh.py
      - pipeline/io/stage_inputs.py
      - pipeline/io/views.py
    params:
      - benchmarks/params.yaml:
        - variant
        - variants.${variant}.mesh
        - variants.${variant}.decimate
        - variants.${variant}.texture
        - variants.${variant}.torch_threads
    outs:
      - benchmarks/data/${item.object}/meshes/${item.method}

  density:
    foreach: ${objects}
    do:
      wdir: ..
      cmd: >-
        python -m benchmarks.stages.density --params benchmarks/params.yaml --object ${key}
        --in-capture benchmarks/data/${key}/capture
        --out-mesh benchmarks/data/${key}/meshes/density
      deps:
        - benchmarks/data/${key}/capture
        - benchmarks/stages/density.py
        - benchmarks/stages/_bench.py
        - benchmarks/bench_params.py
        - pipeline/field
        - pipeline/mesh/check.py
        - pipeline/hull.py
        - pipeline/projection.py
        - pipeline/carve.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/io/fanin.py
        - pipeline/io/field.py
        - pipeline/io/masks.py
        - pipeline/io/stage_inputs.py
        - pipeline/io/views.py
      params:
        - benchmarks/params.yaml:
          - variant
          - variants.${variant}.field
          - variants.${variant}.mesh
          - variants.${variant}.torch_threads
          - methods
      outs:
        - benchmarks/data/${key}/meshes/density

  evaluate:
    matrix:
      object: ${objects}
      method: ${methods}
    wdir: ..
    cmd: >-
      python -m benchmarks.stages.evaluate --params benchmarks/params.yaml
      --object ${item.object} --method ${item.method}
      --in-capture benchmarks/data/${item.object}/capture
      --in-mesh benchmarks/data/${item.object}/meshes/${item.method}
      --out-result benchmarks/results/table/${item.object}/${item.method}.json
    deps:
      - benchmarks/data/${item.object}/capture
      - benchmarks/data/${item.object}/meshes/${item.method}
      - benchmarks/stages/evaluate.py
      - benchmarks/stages/_bench.py
      - benchmarks/bench_params.py
      - stages/evaluate.py
      - pipeline/evaluate.py
      - pipeline/dimensions.py
      - pipeline/render
      - pipeline/synth
      - pipeline/board.py
      - pipeline/io/video_write.py
      - pipeline/field/views.py
      - pipeline/projection.py
      - pipeline/cameras.py
      - pipeline/geometry.py
      - pipeline/io/capture.py
      - pipeline/io/fanin.py
      - pipeline/io/field.py
      - pipeline/io/masks.py
      - pipeline/io/mesh.py
      - pipeline/io/stage_inputs.py
      - pipeline/io/views.py
    params:
      - benchmarks/params.yaml:
        - variant
        - variants.${variant}.eval
        - variants.${variant}.torch_threads
    outs:
      - benchmarks/results/table/${item.object}/${item.method}.json:
          cache: false

  table:
    wdir: ..
    cmd: >-
      python -m benchmarks.stages.table --params benchmarks/params.yaml
      --in-results benchmarks/results/table
      --out-md benchmarks/table.md --out-tex benchmarks/table.tex
    deps:
      - benchmarks/results/table
      - benchmarks/stages/table.py
      - benchmarks/table_layout.py
      - benchmarks/bench_params.py
      - pipeline/field/config.py
    params:
      - benchmarks/params.yaml:
        - variant
        - variants.${variant}
        - objects
        - methods
        - digits
    outs:
      - benchmarks/table.md:
          cache: false
      - benchmarks/table.tex:
          cache: false
