# NeuralMeshing parameters. Every section is validated (pipeline/params.py):
# an unknown key or a wrong type stops the stage with an error naming the key.
# Units: metres (_m), pixels (_px), degrees (_deg), seconds (_s).

# The captures: one entry per video (id -> file or image folder). Ids must match
# [A-Za-z0-9_-]+. `cameras: null` runs SfM; a path to a transforms.json, a COLMAP
# model folder or a cameras_sphere.npz uses those cameras instead.
videos:
  upright:
    path: data/capture/upright.mp4
    cameras: null
  flipped:
    path: data/capture/flipped.mp4
    cameras: null

frames:
  fps: 8.0            # sampling rate (null keeps every frame)
  max_frames: 80
  min_frames: 8
  max_side_px: 1280
  blur_window: 7
  blur_min_ratio: 0.6
  image_ext: png

sfm:
  matcher: sequential   # sequential | exhaustive
  overlap: 6
  loop_closure_stride: 4
  mapper: global        # global (GLOMAP) | incremental
  fallback_incremental: true
  min_registered_ratio: 0.8
  max_num_features: 4096
  max_image_size_px: 1600
  refine_principal_point: false
  num_threads: -1
  seed: 0

marker:
  board:
    kind: checkerboard  # checkerboard | charuco
    squares_x: 12
    squares_y: 9
    square_m: 0.015
    marker_m: 0.011     # charuco only
    dictionary: DICT_5X5_250
    legacy_pattern: false
  required: true
  min_frames: 4
  min_views_per_corner: 3
  bootstrap: 200
  outlier_mad: 4.0
  systematic_rel_sigma: 2.0e-4   # added to the measured scale sigma (see params.py)
  seed: 0

# `neuralmeshing synth` (not a DVC stage): how data/capture was generated.
synth:
  object: procedural:box
  object_scale: 1.0
  object_up: "+z"
  placements: [upright, flipped]
  width_px: 640
  height_px: 480
  hfov_deg: 60.0
  k1: 0.0
  k2: 0.0
  fps: 8.0
  duration_s: 5.0
  elevation_deg: [20.0, 60.0]
  radius_m: [0.38, 0.5]
  jitter_m: 0.004
  motion_blur: 0.0
  exposure_jitter: 0.0
  supersample: 2
  video_codec: vp9     # half the size of mp4v at the same quality: keeps the demo small
  seed: 0
