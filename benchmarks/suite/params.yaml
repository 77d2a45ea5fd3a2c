# The capture suite (issue 35; benchmarks/suite/dvc.yaml, validated by benchmarks/suite/spec.py).
# `cd benchmarks && dvc repro -R suite` renders every capture, runs the whole automatic
# pipeline on it and writes benchmarks/suite<suffix>.md for each variant.
variant: default

variants:
  # the committed params.yaml as it is: the pipeline's defaults under test (hours in all)
  default: {suffix: "", max_side_px: null, synth: {}, params: {}}
  # for ablations, compared paired on this same variant: frames fitted to 320 px on the
  # long side (640 x 480 -> 320 x 240), the quick presets, a coarse mesh, a small texture
  small:
    suffix: _small
    max_side_px: 320
    synth: {}
    params:
      field: {steps: 800}
      joint_field: {preset: quick}
      mesh: {resolution: 128}
      decimate: {target_faces: 5000}
      texture: {size: 512}
      eval: {gt_samples: 20000}

# the plain default capture: synth keys (pipeline/params/capture.py SynthParams) every
# capture starts from; the board is params.yaml's marker.board
base:
  object: procedural:box
  placements: [upright, flipped]
  width_px: 640
  height_px: 480
  fps: 8.0
  duration_s: 5.0
  supersample: 2
  video_codec: mp4v

# the issue's targets (fractions 0-1); docs/suite.md says how each is computed
targets:
  complete_frac: 0.9
  chamfer_mm: 1.0
  chamfer_diag_frac: 0.01
  chamfer_median_mm: 0.5
  completeness_min: 0.9
  completeness_median: 0.97
  extent_sigmas: 2.0
  extent_axes_frac: 0.95
  sigma_extent_frac: 0.01
  scale_err_rel: 0.003
  scale_board_frac_min: 0.25
  psnr_median_db: 20.0
  real_psnr_db: 16.8  # real photos, held-out views

# name -> conditions (one line), seed, synth (over base), params (pipeline sections over
# params.yaml), mesh (under the shared data folder), box_size_m (a box of another shape)
captures:
  # --- objects ---
  box: {conditions: "plain default: procedural box, soft light, 640 x 480", seed: 0}
  can: {conditions: "procedural can", seed: 1, synth: {object: "procedural:can"}}
  soup:
    conditions: "HOPE alphabet-soup can scan"
    seed: 2
    mesh: meshes/hope_alphabet_soup/textured.obj
    synth: {object_scale: 0.01, object_up: "+y"}
  milk:
    conditions: "HOPE milk carton scan"
    seed: 3
    mesh: meshes/hope_milk/textured.obj
    synth: {object_scale: 0.01, object_up: "+y"}
  cream_cheese:
    conditions: "HOPE cream-cheese box scan"
    seed: 4
    mesh: meshes/hope_cream_cheese/cream_cheese.obj
    synth: {object_scale: 0.01, object_up: "+y"}
  banana: {conditions: "YCB banana scan", seed: 5,
           mesh: meshes/ycb_YcbBanana/textured_simple_reoriented.obj}
  scissors: {conditions: "YCB scissors scan (thin, flat)", seed: 6,
             mesh: meshes/ycb_YcbScissors/textured_simple_reoriented.obj}
  fuze: {conditions: "Fuze bottle (low-poly)", seed: 7, mesh: meshes/fuze_bottle/fuze.obj}
  thin_flat: {conditions: "thin flat box 90 x 60 x 5 mm", seed: 8, box_size_m: [0.09, 0.06, 0.005]}
  small_box: {conditions: "small box, 30 mm tall", seed: 9, synth: {object_scale: 0.273}}
  large_box:
    conditions: "large box, 300 mm tall, filmed from farther away"
    seed: 10
    synth: {object_scale: 2.73, radius_m: [0.75, 0.95]}
  # --- light ---
  hard_light: {conditions: "hard light, cast shadows", seed: 11, synth: {light: hard}}
  two_lights: {conditions: "two lights", seed: 12, synth: {light: two}}
  lit_other_side:
    conditions: "hard light; flipped placement lit from the other side"
    seed: 13
    synth: {light: hard, light_turn_deg: 180.0}
  exposure_wb_drift:
    conditions: "exposure and white-balance drift"
    seed: 14
    synth: {exposure_jitter: 0.15, white_balance_drift: 0.1}
  glossy: {conditions: "glossy highlight, hard light", seed: 15, synth: {gloss: 0.6, light: hard}}
  # --- board ---
  board_occluded:
    conditions: "object at the board's edge, hiding part of it from half the orbit"
    seed: 16
    synth: {object_xy_m: [0.2, 0.05]}
  board_under_object:
    conditions: "object on the board's corner: the checkerboard is never whole"
    seed: 36
    synth: {object_xy_m: [0.15, 0.1]}
  charuco_under_object:
    conditions: "object on the corner of a ChArUco board (A4, 7 x 5 squares of 35 mm)"
    seed: 37
    synth: {object_xy_m: [0.18, 0.11]}
    params:
      marker: {board: {kind: charuco, squares_x: 7, squares_y: 5, square_m: 0.035,
                       marker_m: 0.026, dictionary: DICT_5X5_250}}
  board_quarter: {conditions: "board in view in a quarter of the frames", seed: 17,
                  synth: {board_visible_frac: 0.25}}
  charuco_a4:
    conditions: "ChArUco board on A4: 7 x 5 squares of 35 mm"
    seed: 18
    params:
      marker: {board: {kind: charuco, squares_x: 7, squares_y: 5, square_m: 0.035,
                       marker_m: 0.026, dictionary: DICT_5X5_250}}
  board_9x6:
    conditions: "checkerboard of 9 x 6 squares of 25 mm"
    seed: 19
    params: {marker: {board: {squares_x: 9, squares_y: 6, square_m: 0.025}}}
  board_far: {conditions: "object 0.3 m from the board", seed: 20,
              synth: {object_xy_m: [0.45, 0.06]}}
  # --- camera ---
  hd_720p: {conditions: "1280 x 720", seed: 21, synth: {width_px: 1280, height_px: 720}}
  fhd_1080p: {conditions: "1920 x 1080", seed: 22, synth: {width_px: 1920, height_px: 1080}}
  portrait_rotated:
    conditions: "1080 x 1920 portrait stored landscape with rotation metadata"
    seed: 23
    synth: {width_px: 1080, height_px: 1920, rotate_metadata_deg: 90}
  wide_lens:
    conditions: "wide lens: 90 deg, barrel distortion"
    seed: 24
    synth: {hfov_deg: 90.0, k1: -0.25, k2: 0.08}
  h264_phone:
    conditions: "H.264 at 2.5 Mbit/s (a phone's 8 Mbit/s at 720p, per pixel at 640 x 480)"
    seed: 25
    synth: {video_codec: h264, bitrate_kbps: 2500}
  long_30fps: {conditions: "30 fps, 30 s per video (the frames stage samples)", seed: 26,
               synth: {fps: 30.0, duration_s: 30.0}}
  motion_blur: {conditions: "motion blur, half the frame time", seed: 27,
                synth: {motion_blur: 0.5}}
  orbit_270: {conditions: "orbit of 270 deg only", seed: 28, synth: {orbit_deg: 270.0}}
  low_pass: {conditions: "one low pass only (20-25 deg elevation)", seed: 29,
             synth: {elevation_deg: [20.0, 25.0]}}
  # --- scene ---
  plain_table: {conditions: "plain low-texture table", seed: 30, synth: {table: plain}}
  distractors: {conditions: "three other objects on the table near the board", seed: 31,
                synth: {distractors: 3}}
  tablecloth: {conditions: "patterned tablecloth", seed: 32, synth: {table: cloth}}
  # --- all together ---
  all_phone:
    conditions: "all: soup scan, 1280 x 720 H.264, 30 fps 20 s, hard light, drift, cloth, distractors"
    seed: 33
    mesh: meshes/hope_alphabet_soup/textured.obj
    synth: {object_scale: 0.01, object_up: "+y", width_px: 1280, height_px: 720,
            video_codec: h264, bitrate_kbps: 8000, fps: 30.0, duration_s: 20.0, light: hard,
            exposure_jitter: 0.1, white_balance_drift: 0.1, table: cloth, distractors: 2}
  all_harsh:
    conditions: "all: can, two lights, gloss, board in a quarter of frames, blur, low pass, plain table"
    seed: 34
    synth: {object: "procedural:can", light: two, gloss: 0.5, board_visible_frac: 0.25,
            motion_blur: 0.4, elevation_deg: [20.0, 25.0], table: plain}
  all_portrait:
    conditions: "all: milk scan, portrait rotated, wide lens, 270 deg orbit, ChArUco A4, light turned"
    seed: 35
    mesh: meshes/hope_milk/textured.obj
    synth: {object_scale: 0.01, object_up: "+y", width_px: 1080, height_px: 1920,
            rotate_metadata_deg: 90, hfov_deg: 80.0, k1: -0.2, k2: 0.05, orbit_deg: 270.0,
            light: hard, light_turn_deg: 120.0}
    params:
      marker: {board: {kind: charuco, squares_x: 7, squares_y: 5, square_m: 0.035,
                       marker_m: 0.026, dictionary: DICT_5X5_250}}
  # --- real photos (no ground-truth geometry: held-out masked PSNR only) ---
  dtu37:
    conditions: "real: DTU scan 37, 42 photos with their cameras (mm) and masks, no board, every 8th held out"
    seed: 0
    real: {path: real/dtu_scan37, images: image_jpg, cameras: cameras_sphere.npz,
           cameras_unit_m: 0.001, masks: mask, holdout_every: 8}
    params:
      frames: {fps: null, blur_min_ratio: 0.0}  # photos, not a video: keep each one
      mask: {out_of_view_border_frac: 1.0}  # every DTU view crops the object
      eval: {max_border_frac: 1.0}
  fox:
    conditions: "real: 50 phone photos 1080 x 1920 of a wall-mounted fox head, SfM, box masks, no board (unscaled)"
    seed: 0
    real: {path: real/fox, images: images, mask_box: {frame: 0001.png, box_px: [100, 107, 667, 927]}}
    params:
      frames: {fps: null, blur_min_ratio: 0.0}  # photos, not a video: keep each one
      marker: {required: false}  # no board: the mesh is in SfM units
      mask: {method: box, out_of_view_border_frac: 1.0}  # the mount fills the frame edge
      eval: {max_border_frac: 1.0}
