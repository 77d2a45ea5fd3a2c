# The NeuralMeshing pipeline. Per-video branches (foreach over params `videos`)
# then fan-in stages that depend on the per-video output folders.
# Every path is passed on the command line; each stage lists exactly the params
# keys it reads, so `dvc repro` reruns only what a change touches.

stages:
  frames:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.frames --params params.yaml --video "${key}"
        --in-video "${item.path}"
        --out-frames "data/frames/${key}"
        --out-metrics "data/metrics/frames/${key}.json"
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
        python -m stages.sfm --params params.yaml --video "${key}"
        --in-frames "data/frames/${key}"
        --out-sfm "data/sfm/${key}"
        --out-metrics "data/metrics/sfm/${key}.json"
      deps:
        - data/frames/${key}
        - stages/sfm.py
        - pipeline/sfm.py
        - pipeline/io/sfm_workspace.py
        - pipeline/cameras.py
        - pipeline/geometry.py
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
        python -m stages.marker --params params.yaml --video "${key}"
        --in-frames "data/frames/${key}"
        --in-sfm "data/sfm/${key}"
        --out-marker "data/markers/${key}.json"
        --out-metrics "data/metrics/marker/${key}.json"
      deps:
        - data/frames/${key}
        - data/sfm/${key}
        - stages/marker.py
        - pipeline/marker.py
        - pipeline/marker_pnp.py
        - pipeline/triangulation.py
        - pipeline/board.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/io/stage_inputs.py
      params:
        - marker
        - videos.${key}.cameras_unit_m
      outs:
        - data/markers/${key}.json
      metrics:
        - data/metrics/marker/${key}.json:
            cache: false

  field:
    foreach: ${videos}
    do:
      cmd: >-
        python -m stages.field --params params.yaml --video "${key}"
        --in-frames "data/frames/${key}"
        --in-sfm "data/sfm/${key}"
        --in-marker "data/markers/${key}.json"
        --in-masks "data/masks/${key}"
        --out-field "data/fields/${key}"
        --out-log "data/plots/field/${key}.csv"
        --out-metrics "data/metrics/field/${key}.json"
      deps:
        - data/frames/${key}
        - data/sfm/${key}
        - data/markers/${key}.json
        - data/masks/${key}
        - stages/field.py
        - pipeline/carve.py
        - pipeline/field/poses.py
        - pipeline/field/bounds.py
        - pipeline/field/config.py
        - pipeline/field/encoding.py
        - pipeline/field/model.py
        - pipeline/field/render.py
        - pipeline/field/train.py
        - pipeline/field/progress.py
        - pipeline/field/losses.py
        - pipeline/field/views.py
        - pipeline/field/hull_init.py
        - pipeline/hull.py
        - pipeline/projection.py
        - pipeline/cameras.py
        - pipeline/geometry.py
        - pipeline/io/field.py
        - pipeline/io/masks.py
        - pipeline/io/stage_inputs.py
        - pipeline/io/views.py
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
        python -m stages.partial_mesh --params params.yaml --video "${key}"
        --in-field "data/fields/${key}"
        --out-mesh "data/partial/${key}.ply"
        --out-metrics "data/metrics/partial_mesh/${key}.json"
      deps:
        - data/fields/${key}
        - stages/partial_mesh.py
        - pipeline/field/extract.py
        - pipeline/field/model.py
        - pipeline/field/encoding.py
        - pipeline/field/config.py
        - pipeline/mesh/check.py
        - pipeline/io/field.py
        - pipeline/io/stage_inputs.py
        - pipeline/cameras.py
        - pipeline/geometry.py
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
        python -m stages.mask --params params.yaml --video "${key}"
        --in-frames "data/frames/${key}"
        --in-sfm "data/sfm/${key}"
        --in-marker "data/markers/${key}.json"
        --out-masks "data/masks/${key}"
        --out-metrics "data/metrics/mask/${key}.json"
      deps:
        - data/frames/${key}
        - data/sfm/${key}
        - data/markers/${key}.json
        - stages/mask.py
        - pipeline/carve.py
        - pipeline/mask
        - pipeline/board.py
        - pipeline/hull.py
        - pipeline/projection.py
        - pipeline/io/masks.py
        - pipeline/io/stage_inputs.py
        - pipeline/cameras.py
        - pipeline/geometry.py
      params:
        - mask
        - videos.${key}.mask_box
        - videos.${key}.masks
      outs:
        - data/masks/${key}
      metrics:
        - data/metrics/mask/${key}.json:
            cache: false

  # ---- fan-in: every video's outputs -> one complete mesh in the reference frame ----
  scale:
    cmd: >-
      python -m stages.scale --params params.yaml
      --in-markers data/markers
      --out-scale data/fused/scale.json
    deps:
      - data/markers
      - stages/scale.py
      - pipeline/scale.py
      - pipeline/io/stage_inputs.py
      - pipeline/cameras.py
      - pipeline/geometry.py
    params:
      - scale
      - videos
    outs:
      - data/fused/scale.json

  register:
    cmd: >-
      python -m stages.register --params params.yaml
      --in-partial data/partial
      --in-masks data/masks
      --in-frames data/frames
      --in-sfm data/sfm
      --in-markers data/markers
      --in-scale data/fused/scale.json
      --out-register data/register/transforms.json
      --out-metrics data/metrics/register.json
    deps:
      - data/partial
      - data/masks
      - data/frames
      - data/sfm
      - data/markers
      - data/fused/scale.json
      - stages/register.py
      - pipeline/register
      - pipeline/scale.py
      - pipeline/projection.py
      - pipeline/field/views.py
      - pipeline/io/views.py
      - pipeline/geometry.py
      - pipeline/cameras.py
      - pipeline/io/field.py
      - pipeline/io/masks.py
      - pipeline/io/stage_inputs.py
    params:
      - register
    outs:
      - data/register/transforms.json
    metrics:
      - data/metrics/register.json:
          cache: false

  joint_field:
    cmd: >-
      python -m stages.joint_field --params params.yaml
      --in-frames data/frames
      --in-sfm data/sfm
      --in-markers data/markers
      --in-masks data/masks
      --in-register data/register/transforms.json
      --in-fields data/fields
      --out-field data/joint
      --out-log data/plots/joint_field.csv
      --out-metrics data/metrics/joint_field.json
      --out-register data/refined/transforms.json
    deps:
      - data/frames
      - data/sfm
      - data/markers
      - data/masks
      - data/fields
      - data/register/transforms.json
      - stages/joint_field.py
      - pipeline/carve.py
      - stages/field.py
      - pipeline/field
      - pipeline/hull.py
      - pipeline/projection.py
      - pipeline/cameras.py
      - pipeline/geometry.py
      - pipeline/io/fanin.py
      - pipeline/io/field.py
      - pipeline/io/masks.py
      - pipeline/io/stage_inputs.py
      - pipeline/io/views.py
    params:
      - joint_field
      - bounds
    outs:
      - data/joint
      - data/refined/transforms.json
    plots:
      - data/plots/joint_field.csv:
          x: step
          cache: false
    metrics:
      - data/metrics/joint_field.json:
          cache: false

  mesh:
    cmd: >-
      python -m stages.mesh --params params.yaml
      --in-field data/joint
      --in-sfm data/sfm
      --in-markers data/markers
      --in-register data/refined/transforms.json
      --in-scale data/fused/scale.json
      --out-mesh data/out/mesh.ply
      --out-coverage data/out/coverage.npy
      --out-dimensions data/out/dimensions.json
      --out-metrics data/metrics/mesh.json
    deps:
      - data/joint
      - data/sfm
      - data/markers
      - data/refined/transforms.json
      - data/fused/scale.json
      - stages/mesh.py
      - stages/partial_mesh.py
      - pipeline/dimensions.py
      - pipeline/field
      - pipeline/mesh/check.py
      - pipeline/render/compare.py
      - pipeline/render/texels.py
      - pipeline/projection.py
      - pipeline/cameras.py
      - pipeline/geometry.py
      - pipeline/synth
      - pipeline/board.py
      - pipeline/io/fanin.py
      - pipeline/io/field.py
      - pipeline/io/masks.py
      - pipeline/io/stage_inputs.py
      - pipeline/io/views.py
    params:
      - mesh
    outs:
      - data/out/mesh.ply
      - data/out/coverage.npy
      - data/out/dimensions.json
    metrics:
      - data/metrics/mesh.json:
          cache: false

  decimate:
    cmd: >-
      python -m stages.decimate --params params.yaml
      --in-mesh data/out/mesh.ply
      --out-mesh data/decimated/mesh.ply
      --out-metrics data/metrics/decimate.json
    deps:
      - data/out/mesh.ply
      - stages/decimate.py
      - pipeline/mesh
      - pipeline/io/field.py
      - pipeline/io/stage_inputs.py
      - pipeline/cameras.py
      - pipeline/geometry.py
    params:
      - decimate
    outs:
      - data/decimated/mesh.ply
    metrics:
      - data/metrics/decimate.json:
          cache: false

  texture:
    cmd: >-
      python -m stages.texture --params params.yaml
      --in-mesh data/decimated/mesh.ply
      --in-field data/joint
      --in-frames data/frames
      --in-sfm data/sfm
      --in-markers data/markers
      --in-masks data/masks
      --in-register data/refined/transforms.json
      --out-textured data/out/textured
      --out-metrics data/metrics/texture.json
    deps:
      - data/decimated/mesh.ply
      - data/joint
      - data/frames
      - data/sfm
      - data/markers
      - data/masks
      - data/refined/transforms.json
      - stages/texture.py
      - pipeline/dimensions.py
      - pipeline/texture
      - pipeline/mesh
      - pipeline/cameras.py
      - pipeline/geometry.py
      - pipeline/io/masks.py
      - pipeline/io/stage_inputs.py
      - pipeline/io/export.py
      - pipeline/io/mesh.py
      - pipeline/io/fanin.py
      - pipeline/io/views.py
      - pipeline/io/field.py
      - pipeline/field
      - pipeline/projection.py
      - pipeline/render
      - pipeline/synth
      - pipeline/board.py
    params:
      - texture
    outs:
      - data/out/textured
    metrics:
      - data/metrics/texture.json:
          cache: false

  # ---- evaluation and the user's report (issue 6) ----
  evaluate:
    cmd: >-
      python -m stages.evaluate --params params.yaml
      --in-textured data/out/textured
      --in-mesh data/out/mesh.ply
      --in-frames data/frames
      --in-sfm data/sfm
      --in-markers data/markers
      --in-masks data/masks
      --in-register data/refined/transforms.json
      --out-metrics data/eval/metrics.json
      --out-csv data/eval/frames.csv
      --out-images data/eval/side_by_side
    deps:
      - data/out/textured
      - data/out/mesh.ply
      - data/frames
      - data/sfm
      - data/markers
      - data/masks
      - data/refined/transforms.json
      - stages/evaluate.py
      - pipeline/evaluate.py
      - pipeline/dimensions.py
      - pipeline/render
      - pipeline/synth
      - pipeline/board.py
      - pipeline/io/video_write.py
      - pipeline/field/views.py
      - pipeline/cameras.py
      - pipeline/geometry.py
      - pipeline/projection.py
      - pipeline/io/capture.py
      - pipeline/io/fanin.py
      - pipeline/io/field.py
      - pipeline/io/masks.py
      - pipeline/io/mesh.py
      - pipeline/io/stage_inputs.py
      - pipeline/io/views.py
    params:
      - eval
      - videos
    outs:
      - data/eval/side_by_side
    metrics:
      - data/eval/metrics.json:
          cache: false
    plots:
      - data/eval/frames.csv:
          x: index
          y: textured_masked_psnr
          cache: false

  report:
    cmd: >-
      python -m stages.report --params params.yaml
      --in-textured data/out/textured
      --in-eval data/eval/metrics.json
      --in-dimensions data/out/dimensions.json
      --in-scale data/fused/scale.json
      --in-register data/refined/transforms.json
      --in-mesh_metrics data/metrics/mesh.json
      --in-masks data/masks
      --in-frames_metrics data/metrics/frames
      --in-viewer pipeline/assets/model-viewer/model-viewer-umd.min.js
      --out-report data/out/report.html
    deps:
      - data/out/textured
      - data/eval/metrics.json
      - data/out/dimensions.json
      - data/fused/scale.json
      - data/refined/transforms.json
      - data/metrics/mesh.json
      - data/masks
      - data/metrics/frames
      - pipeline/assets/model-viewer
      - stages/report.py
      - pipeline/report.py
      - pipeline/io/stage_inputs.py
      - pipeline/cameras.py
      - pipeline/geometry.py
    outs:
      - data/out/report.html
