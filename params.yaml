# NeuralMeshing parameters. Every section is validated (pipeline/params/):
# an unknown key or a wrong type stops the stage with an error naming the key.
# Units: metres (_m), pixels (_px), degrees (_deg), seconds (_s).

# The captures: one entry per video (id -> file or image folder). Ids must match
# [A-Za-z0-9_-]+. `cameras: null` runs SfM; a path to a transforms.json, a COLMAP
# model folder or a cameras_sphere.npz uses those cameras instead. Keep every key, even
# null: the stages' DVC params list them.
videos:
  upright:
    path: data/capture/upright.mp4
    cameras: null
    cameras_unit_m: null   # metres per unit of a metric `cameras` file (DTU npz: 0.001)
    mask_box: null   # mask.method box: {frame: frame_000010.png, box_px: [x0, y0, x1, y1]}
    masks: null      # a folder of given masks (one per source image) instead of segmenting
  flipped:
    path: data/capture/flipped.mp4
    cameras: null
    cameras_unit_m: null   # metres per unit of a metric `cameras` file (DTU npz: 0.001)
    mask_box: null   # mask.method box: {frame: frame_000010.png, box_px: [x0, y0, x1, y1]}
    masks: null      # a folder of given masks (one per source image) instead of segmenting

frames:
  fps: 8.0            # sampling rate (null keeps every frame)
  max_frames: 80
  min_frames: 8
  max_side_px: 1280
  blur_window: 7
  blur_min_ratio: 0.6
  image_ext: png
  max_missing_frac: 0.02  # share of a video's frames that may fail to decode (warning); more: error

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
  systematic_rel_sigma: 2.0e-4   # added to the measured scale sigma (see pipeline/params/capture.py)
  seed: 0

# Object masks per frame (pipeline/mask). geometric: from the SfM points standing on the
# table (needs the board); box: from videos.<id>.mask_box (`neuralmeshing select-box <id>`);
# sam2: SAM2's video predictor (optional package + checkpoint) prompted by that box, or by
# the geometric method's best frame.
mask:
  method: geometric
  min_height_m: 0.004      # SfM points this far above the table count as the object's
  max_radius_m: 0.35       # ... within this distance of the point the cameras look at
  max_point_error_px: 2.0
  min_track_length: 3
  cluster_eps_m: 0.03      # DBSCAN neighbour distance of the object's points
  cluster_min_points: 3
  search_margin_m: 0.06    # the object may reach this far past its SfM points (few, textured)
  margin_m: 0.01           # without the table cue: convex hull of the points grown by this
  voxels: 160              # hull grid: at most this many voxels along its long side
  band_px: 10              # GrabCut decides within this band outside the projected region
  fg_erode_px: 4           # sure object: the strict hull's silhouette eroded by this
  grabcut_iters: 4
  edge_shrink_px: 1        # geometric: final masks eroded this much (GrabCut keeps mixed edge pixels)
  consensus_band_px: 3     # outline pixels this deep must lie on a ray through a point the
  consensus_miss_frac: 0.06  # ... other views' masks hold (all but this share of them,
  consensus_tol_px: 0.5    # ... each to within this): cuts 1-2 px leaks (0 px band: off)
  hull_iterations: 1       # carve -> reproject -> GrabCut rounds after the first
  hull_miss_frac: 0.1      # share of the views a hull voxel may fall outside of
  plane_cue: true          # table pixels by plane parallax (board frame only)
  plane_diff_max: 5.0      # table: colours warped through the plane differ less (grey levels)
  plane_texture_min: 4.0   # ... where the local grey std is above this
  consistency_min: 0.9     # mask vs hull agreement: below it redo, then flag the frame
  out_of_view_border_frac: 0.05  # mask covering more of the image border: out of view (1: keep)
  collapse_ratio: 0.5      # area below this x the neighbouring frames': flagged
  min_area_frac: 0.0005    # smaller masks count as empty
  sam2_checkpoint: null    # e.g. checkpoints/sam2.1_hiera_small.pt (not shipped)
  sam2_config: configs/sam2.1/sam2.1_hiera_s.yaml
  sam2_device: auto
  sheet_tile_px: 160       # contact sheet tile width
  sheet_max_tiles: 24
  n_jobs: 2                # frames segmented in parallel (threads)

# Neural SDF field per video (pipeline/field). A preset plus optional overrides:
# any key of pipeline/field/config.py::FieldConfig (steps, n_levels, log2_table_size,
# samples_per_step, march_steps, occupancy_resolution, lr, eikonal_weight, compile, ...)
# may be added here; an absent key takes the preset's value.
field:
  preset: quick       # quick (tests, previews; the per-video default) | default (CPU, ~15 min) | gpu
  steps: 1500         # per-video fields only serve registration: ~30-35 s each on 2 CPU cores, alone
  device: auto        # auto | cpu | cuda
  seed: 0

# The object's region for the field (pipeline/field/bounds.py): visual hull of the
# usable masks -> unit sphere + initial occupancy grid.
bounds:
  max_object_m: 0.4     # board frame: search box half size around the cameras' look-at point
  search_scale: 0.6     # no board: half size as a fraction of the camera distance
  table_margin_m: 0.005 # board frame: search down to z = -this
  coarse_resolution: 64 # voxels along the search box's long side
  hull_resolution: 128  # voxels along the hull box's long side
  clip_resolution: 128  # voxels along the unit cube's side: the hull a partial mesh is clipped to
  max_misses: 1         # views a hull voxel may fall outside its mask
  min_view_fraction: 0.8  # share of the views that must see a hull voxel
  dilate_px: 2          # masks dilated before carving (conservative)
  margin: 0.1           # sphere radius = (1 + margin) x hull half diagonal
  max_views: 60         # carve with at most this many views
  clip_table: true      # board frame: the object ends at the table (z = 0), mesh closed there

# Per-video partial mesh from the field (own section: the final mesh's `mesh.*`
# must not re-extract these).
partial_mesh:
  resolution: 192          # marching-cubes samples along the longest side of the region
  color: opposite_normal   # opposite_normal (paper) | fixed_dir (NeuS2-style baseline)
  fixed_dir: [0.0, 0.0, -1.0]  # world view direction for color: fixed_dir
  clip_to_hull: true       # cut away surface outside the video's visual hull (masks contradict it)
  device: auto

# Fan-in: one field on every registered video, in the reference video's board frame.
joint_field:
  preset: default     # most of the time budget goes here (quick for previews, gpu on CUDA)
  device: auto
  seed: 0
  warm_start: true    # from the reference video's field when it has the same preset

# The final mesh from the joint field: `dvc exp run -S mesh.resolution=384` re-extracts only.
mesh:
  resolution: 256          # marching-cubes samples along the longest side of the region
  color: opposite_normal   # opposite_normal (paper) | fixed_dir
  fixed_dir: [0.0, 0.0, -1.0]
  coverage_views: 2        # seen by fewer frames: reported as unobserved surface
  clip_to_sampled: true    # cut at the cells the field trained in (outside: never trained)
  device: auto

# The mesh for export: fast-simplification, kept closed (gentler retries if needed) and metric.
decimate:
  target_faces: 20000
  ratio: null              # fraction of the faces to keep; when set, used instead of target_faces

# UV atlas (xatlas) of the decimated mesh and its texture (data/out/textured: OBJ+MTL+PNG, GLB).
texture:
  size: 2048               # texels per side
  method: auto             # field (colour MLP along -normal, the paper) | frames (best views
                           # blended; keeps label text readable) | auto = frames
  padding_px: 4            # gutter between charts, filled by growing the charts
  max_chart_frac: 0.02     # largest UV chart / surface area (0: no limit, ~10x slower)
  max_views: 48            # frames method: at most this many frames over all videos
  blend_views: 3           # frames method: best unoccluded views blended per texel
  min_cos: 0.2             # frames method: no views more grazing than this
  mask_erode_px: 2         # frames method: silhouette pixels are not used
  balance_videos: true     # frames method: average the videos' best views (their lighting differs)
  visibility_tol_m: 0.001  # frames method: ray-cast depth test tolerance
  field_project_steps: 1   # field method: Newton steps onto the field's zero level
  eval_views: 8            # frames rerendered for the metrics (0: none)
  device: auto

# Stage `evaluate` (pipeline/evaluate.py documents the protocol): the textured OBJ and the
# full mesh rerendered at frames drawn from all videos, MAE / RMSE / PSNR vs the frames.
eval:
  frames: 20               # frames drawn over all videos (the paper's 20)
  seed: 0
  max_border_frac: 0.02    # skip frames whose mask covers more of the image border
  ground_truth: auto       # auto: ground_truth.json beside the reference video | a path | null
  gt_samples: 100000       # surface samples per mesh for Chamfer / completeness
  within_m: 0.002          # completeness = share of the GT surface this close to the mesh
  heat_max: 0.25           # side-by-side heat maps: this absolute error is the top colour
  jpeg_quality: 90

# Fan-in stage `scale`: per-video marker scales; the reference video's board frame is the
# output frame (z up, metres).
scale:
  reference: null     # video id; null = the first video above

# Fan-in stage `register`: every partial mesh onto the reference's (pipeline/register).
# Automatic: FPFH + RANSAC hypotheses, point-to-plane ICP, each validated by silhouette IoU
# against the masks. Manual: points: {VIDEO: [{ref: [x, y, z], video: [x, y, z]}, ...]}
# (>= 3 pairs, metres, each in its video's board frame; `neuralmeshing pick-points VIDEO`).
register:
  points: {}
  min_iou: 0.9                 # mean silhouette IoU below this = "registration failed" error
  iou_tie: 0.02                # IoUs this close tie: colour agreement, then ICP fitness decide
  max_scale_disagreement: 0.03 # |scale_ratio - 1| above = error (beyond 3 sigma: a warning)
  scale_sigma_floor: 0.005     # the mesh size ratio's own sigma, added to the markers' one
  table_cut_m: 0.002           # ignore the flat table cut below this z
  n_points: 30000              # surface samples per partial mesh
  voxel_fractions: [0.02, 0.03, 0.045]  # RANSAC voxel sizes / mesh diagonal
  seeds: [0, 1, 2]             # RANSAC runs per voxel size
  ransac_iterations: 20000
  max_hypotheses: 3            # distinct ICP results kept (best fitness), before the turns
  symmetry_variants: true      # also try 180 deg turns about the principal axes
  table_contact: true          # after ICP, rest each object on the other video's table
  icp_voxel_fraction: 0.01     # ICP cloud voxel / diagonal
  icp_distance_fractions: [0.08, 0.03, 0.01]  # ICP passes' max distances / diagonal
  icp_max_iterations: 60
  n_views: 8                   # frames per video scored by silhouette IoU
  render_max_side_px: 160      # those frames downscaled to this
  photo_max_side_px: 320       # the frames' photo-consistency decides symmetric fits (0: off)
  silhouette_refine: true      # shift each fit to the best silhouette IoU after ICP
  feature_views: 24            # frames per video whose SIFT matches decide tied fits (0: off)
  feature_ratio: 0.7           # ratio test against the nearest descriptor elsewhere on the object
  feature_min_places: 6        # fewer matched places than this decide nothing
  feature_refine: auto         # the chosen fit shifted to where its matches' rays meet, turned too where that brings them far closer (shift, full, off)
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
