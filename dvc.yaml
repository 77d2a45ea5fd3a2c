# The NeuralMeshing pipeline. Per-video branches (foreach over params `videos`)
# then fan-in stages that depend on the per-video output folders.
# Every path is passed on the command line; each stage lists exactly the params
# keys it reads, so `dvc repro` reruns only what a change touches.

stages:
  frames:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.frames --params params.yaml --video ${key}
        --in-video ${item.path}
        --out-frames data/frames/${key}
        --out-metrics data/metrics/frames/${key}.json
      deps:
        - ${item.path}
        - stages/frames.py
        - pipeline/frames.py
        - pipeline/io/video.py
      params:
        - frames
      outs:
        - data/frames/${key}
      metrics:
        - data/metrics/frames/${key}.json:
            cache: false

  sfm:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.sfm --params params.yaml --video ${key}
        --in-frames data/frames/${key}
        --out-sfm data/sfm/${key}
        --out-metrics data/metrics/sfm/${key}.json
      deps:
        - data/frames/${key}
        - stages/sfm.py
        - pipeline/sfm.py
        - pipeline/cameras.py
        - pipeline/io/cameras.py
        - pipeline/io/stage_inputs.py
      params:
        - sfm
        - videos.${key}.cameras
      outs:
        - data/sfm/${key}
      metrics:
        - data/metrics/sfm/${key}.json:
            cache: false

  marker:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.marker --params params.yaml --video ${key}
        --in-frames data/frames/${key}
        --in-sfm data/sfm/${key}
        --out-marker data/markers/${key}.json
        --out-metrics data/metrics/marker/${key}.json
      deps:
        - data/frames/${key}
        - data/sfm/${key}
        - stages/marker.py
        - pipeline/marker.py
        - pipeline/triangulation.py
        - pipeline/board.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/io/stage_inputs.py
      params:
        - marker
      outs:
        - data/markers/${key}.json
      metrics:
        - data/metrics/marker/${key}.json:
            cache: false

  field:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.field --params params.yaml --video ${key}
        --in-frames data/frames/${key}
        --in-sfm data/sfm/${key}
        --in-marker data/markers/${key}.json
        --in-masks data/masks/${key}
        --out-field data/fields/${key}
        --out-log data/plots/field/${key}.csv
        --out-metrics data/metrics/field/${key}.json
      deps:
        - data/frames/${key}
        - data/sfm/${key}
        - data/markers/${key}.json
        - data/masks/${key}
        - stages/field.py
        - pipeline/field/bounds.py
        - pipeline/field/config.py
        - pipeline/field/encoding.py
        - pipeline/field/model.py
        - pipeline/field/render.py
        - pipeline/field/train.py
        - pipeline/field/views.py
        - pipeline/hull.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/synth/render.py
        - pipeline/io/field.py
        - pipeline/io/masks.py
        - pipeline/io/stage_inputs.py
      params:
        - field
        - bounds
      outs:
        - data/fields/${key}
      plots:
        - data/plots/field/${key}.csv:
            x: step
            cache: false
      metrics:
        - data/metrics/field/${key}.json:
            cache: false

  partial_mesh:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.partial_mesh --params params.yaml --video ${key}
        --in-field data/fields/${key}
        --out-mesh data/partial/${key}.ply
        --out-metrics data/metrics/partial_mesh/${key}.json
      deps:
        - data/fields/${key}
        - stages/partial_mesh.py
        - pipeline/field/extract.py
        - pipeline/field/model.py
        - pipeline/field/encoding.py
        - pipeline/field/config.py
        - pipeline/io/field.py
      params:
        - partial_mesh
      outs:
        - data/partial/${key}.ply
      metrics:
        - data/metrics/partial_mesh/${key}.json:
            cache: false

  mask:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.mask --params params.yaml --video ${key}
        --in-frames data/frames/${key}
        --in-sfm data/sfm/${key}
        --in-marker data/markers/${key}.json
        --out-masks data/masks/${key}
        --out-metrics data/metrics/mask/${key}.json
      deps:
        - data/frames/${key}
        - data/sfm/${key}
        - data/markers/${key}.json
        - stages/mask.py
        - pipeline/mask
        - pipeline/hull.py
        - pipeline/io/masks.py
        - pipeline/io/stage_inputs.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/synth/render.py
      params:
        - mask
        - videos.${key}.mask_box
      outs:
        - data/masks/${key}
      metrics:
        - data/metrics/mask/${key}.json:
            cache: false
