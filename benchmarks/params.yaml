# The Table I benchmark (benchmarks/dvc.yaml; validated by benchmarks/bench_params.py).
# `cd benchmarks && dvc repro` regenerates table.md / table.tex with `variant`.
variant: quick

# Every variant uses the ground-truth registration (pose_refine_lr 0: nothing for the
# joint field to correct), so only the mesh extraction differs between the rows.
variants:
  # minutes per object on a 2-core CPU: the committed table
  quick:
    capture: {width_px: 320, height_px: 240, fps: 4.0, duration_s: 6.0, supersample: 1}
    field: {preset: quick, steps: 400, device: cpu, warm_start: false, pose_refine_lr: 0.0}
    mesh: {resolution: 128, device: cpu}
    decimate: {target_faces: 5000}
    texture: {size: 512, method: frames, eval_views: 0, device: cpu}
    eval: {frames: 20, seed: 0, ground_truth: null, gt_samples: 20000, within_m: 0.002}
    torch_threads: 1
  # the pipeline's CPU settings (an hour or more per object on 2 cores; `device: auto`
  # and preset gpu for a GPU)
  full:
    capture: {width_px: 640, height_px: 480, fps: 8.0, duration_s: 6.0, supersample: 2}
    field: {preset: default, device: auto, warm_start: false, pose_refine_lr: 0.0}
    mesh: {resolution: 256, device: auto}
    decimate: {target_faces: 20000}
    texture: {size: 2048, method: frames, eval_views: 0, device: auto}
    eval: {frames: 20, seed: 0, ground_truth: null, gt_samples: 100000, within_m: 0.002}
    torch_threads: 2

# table columns, in order; `source`: procedural, or a path under the shared data folder
# ($NM_SHARED_DATA or ../shared/data; absent -> the object is skipped with the reason)
objects:
  procedural_box: {label: Box (procedural), source: "procedural:box", seed: 0}
  procedural_can: {label: Can (procedural), source: "procedural:can", seed: 1}
  alphabet_soup: {label: Alphabet soup, source: meshes/hope_alphabet_soup/textured.obj,
                  scale: 0.01, up: "+y", seed: 2}
  milk: {label: Milk carton, source: meshes/hope_milk/textured.obj, scale: 0.01, up: "+y",
         seed: 3}
  cream_cheese: {label: Cream cheese, source: meshes/hope_cream_cheese/cream_cheese.obj,
                 scale: 0.01, up: "+y", seed: 4}
  banana: {label: Banana, source: meshes/ycb_YcbBanana/textured_simple_reoriented.obj,
           seed: 5}
  fuze_bottle: {label: Fuze bottle, source: meshes/fuze_bottle/fuze.obj, seed: 6}

# table rows, in order; sdf_methods = the sdf_* ones (they share one field per object)
methods: [density, sdf_fixed_dir, sdf_opposite_normal, sdf_frames_texture]
sdf_methods: [sdf_fixed_dir, sdf_opposite_normal, sdf_frames_texture]

# decimals in the table: run-to-run float noise on a CPU stays below them
digits: {mae: 3, rmse: 3, psnr: 2, chamfer_mm: 2, completeness_pct: 1}
