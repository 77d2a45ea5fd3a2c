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
