"""Structure from motion of one video with pycolmap (in-process COLMAP / GLOMAP).

SIFT features, one OPENCV camera per video, sequential matching with loop
closure (explicit image pairs) or exhaustive matching, global mapping with an
incremental fallback. Both mappers end with a global bundle adjustment of poses,
points and the shared intrinsics (focal lengths and distortion; the principal
point when ``refine_principal_point``); a further BA changed nothing (synthetic:
0.0151 deg before and after) at up to 10 % of the run time, so there is none.

pycolmap works on a database and image folder, so ``run_sfm`` takes a work
directory; everything else here works on in-memory objects. The database
(features + matches) is kept between runs and reused when the frames and the
feature/matching params are unchanged (see ``cache_keys``).
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap
from tqdm import tqdm

from pipeline.cameras import CameraSet
from pipeline.errors import ReconstructionError
from pipeline.io.cameras import camera_set_from_reconstruction
from pipeline.io.sfm_workspace import SfmWorkspace, file_digests
from pipeline.params import SfmParams

log = logging.getLogger(__name__)

# GLOMAP: positioning and BA on a subset of tracks (enough per view), the rest is
# retriangulated at the end. 200 tracks per view and 2 BA rounds: mapping a
# 60-frame 640x480 capture 17 s -> 8.9 s against 500, same pose accuracy
# (0.030 deg, 0.15 mm median); the defaults are ~4x slower still.
GLOBAL_TRACKS_PER_VIEW = 200
GLOBAL_BA_ITERATIONS = 2

# SIFT on the frame as it is (COLMAP's default -1 upsamples it 2x first): 4x less
# extraction and matching time (60 frames: 25 s -> 6 s) for the same pose accuracy
# on 640x480 captures, where the finest octave adds mostly noisy keypoints.
SIFT_FIRST_OCTAVE = 0

FAILURE_HINT = (
    "SfM needs textured surfaces (add a patterned cloth or newspaper under the object), "
    "overlap between consecutive frames (raise frames.fps or move the camera slower) and "
    "sharp frames (more light, slower motion)"
)


@dataclass
class SfmResult:
    reconstruction: pycolmap.Reconstruction
    cameras: CameraSet  # registered frames, video order; .unregistered lists the rest
    metrics: dict = field(default_factory=dict)


# --- pairs and cache keys (pure) ----------------------------------------------------------
def sequential_pairs(n: int, overlap: int, loop_closure_stride: int) -> list[tuple[int, int]]:
    """Frame index pairs: each frame with the next ``overlap`` ones, plus every
    ``loop_closure_stride``-th frame with every other frame of that subsample
    (loop closure without a vocabulary tree). Sorted, i < j."""
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + overlap + 1))}
    if loop_closure_stride > 0:
        pairs |= set(itertools.combinations(range(0, n, loop_closure_stride), 2))
    return sorted(pairs)


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return list(itertools.combinations(range(n), 2))


def image_pairs(n: int, params: SfmParams) -> list[tuple[int, int]]:
    if params.matcher == "exhaustive":
        return exhaustive_pairs(n)
    return sequential_pairs(n, params.overlap, params.loop_closure_stride)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def cache_keys(names: Sequence[str], digests: Sequence[str], params: SfmParams) -> dict:
    """Keys of the cached database: features depend on the frames and feature params,
    matches additionally on the matching params."""
    features = _digest(
        {
            "frames": [[n, d] for n, d in zip(names, digests, strict=True)],
            "max_num_features": params.max_num_features,
            "max_image_size_px": params.max_image_size_px,
            "first_octave": SIFT_FIRST_OCTAVE,
            "camera_model": "OPENCV",
            "pycolmap": pycolmap.__version__,
        }
    )
    matches = _digest(
        {
            "features": features,
            "matcher": params.matcher,
            "overlap": params.overlap,
            "loop_closure_stride": params.loop_closure_stride,
            "seed": params.seed,
        }
    )
    return {"features": features, "matches": matches}


# --- checks (pure) ---------------------------------------------------------------------------
def registration_ratio(cams: CameraSet) -> float:
    total = len(cams) + len(cams.unregistered)
    return len(cams) / total if total else 0.0


def check_registration(cams: CameraSet, min_ratio: float, video: str = "", hint: str = "") -> None:
    """ReconstructionError listing the unregistered frames when too few registered."""
    ratio = registration_ratio(cams)
    if ratio >= min_ratio:
        return
    total = len(cams) + len(cams.unregistered)
    raise ReconstructionError(
        f"only {len(cams)}/{total} frames ({ratio:.0%}) of video {video or '?'} have cameras "
        f"(sfm.min_registered_ratio = {min_ratio}); without cameras: "
        f"{', '.join(cams.unregistered)}. {hint or FAILURE_HINT}",
        video=video or None,
    )


# --- the pycolmap driver -------------------------------------------------------------------
@contextlib.contextmanager
def _colmap_quiet() -> Iterator[None]:
    """COLMAP logs every image at INFO (and warns per cached image): errors only, unless we
    debug."""
    old = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def _step(name: str, timings: dict) -> Iterator[None]:
    """Time a step: ``timings["wall"][name]`` and ``timings["cpu"][name]`` (all threads;
    the CPU time does not grow when other jobs share the machine)."""
    log.info("sfm: %s ...", name)
    t0, c0 = time.perf_counter(), time.process_time()
    yield
    timings["wall"][name] = round(time.perf_counter() - t0, 3)
    timings["cpu"][name] = round(time.process_time() - c0, 3)
    log.info("sfm: %s done in %.1f s (cpu %.1f s)", name, timings["wall"][name],
             timings["cpu"][name])  # fmt: skip


def _extract(ws: SfmWorkspace, image_dir: Path, names: list[str], params: SfmParams) -> None:
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"  # initial focal 1.2 * max side (COLMAP default)
    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = params.max_image_size_px
    ext.num_threads = params.num_threads
    ext.sift.max_num_features = params.max_num_features
    ext.sift.first_octave = SIFT_FIRST_OCTAVE
    with contextlib.closing(pycolmap.Database.open(ws.db)) as db:
        cameras = db.read_all_cameras()
    if cameras:  # resuming a killed extraction: one camera per video, not one per run
        reader.existing_camera_id = cameras[0].camera_id
    # Resumable: COLMAP skips images whose features are already in the database.
    pycolmap.extract_features(
        ws.db,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=ext,
    )


def _verification_options(params: SfmParams) -> pycolmap.TwoViewGeometryOptions:
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = params.seed
    return opts


def _match(ws: SfmWorkspace, names: list[str], params: SfmParams) -> int:
    pairs = image_pairs(len(names), params)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = params.num_threads
    if params.matcher == "exhaustive":
        pycolmap.match_exhaustive(
            ws.db, matching_options=matching, verification_options=_verification_options(params)
        )
        return len(pairs)
    ws.pairs.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(ws.pairs)
    # Resumable: pairs already in the database are skipped.
    pycolmap.match_image_pairs(
        ws.db,
        matching_options=matching,
        pairing_options=pairing,
        verification_options=_verification_options(params),
    )
    return len(pairs)


def _verified_pairs(db_path: Path, min_inliers: int = 15) -> int:
    with contextlib.closing(pycolmap.Database.open(db_path)) as db:
        _, inliers = db.read_two_view_geometry_num_inliers()
    return int(sum(n >= min_inliers for n in inliers))


def _global(db: Path, image_dir: Path, out: Path, params: SfmParams) -> dict:
    calib = pycolmap.ViewGraphCalibrationOptions()
    calib.random_seed = params.seed
    # Focal priors from the fundamental matrices: GLOMAP relies on good focal guesses.
    pycolmap.calibrate_view_graph(db, calib)
    opts = pycolmap.GlobalPipelineOptions()
    opts.num_threads = params.num_threads
    opts.random_seed = params.seed
    opts.mapper.random_seed = params.seed
    opts.mapper.num_threads = params.num_threads
    opts.mapper.bundle_adjustment.refine_principal_point = params.refine_principal_point
    opts.mapper.track_required_tracks_per_view = GLOBAL_TRACKS_PER_VIEW
    opts.mapper.ba_num_iterations = GLOBAL_BA_ITERATIONS
    return pycolmap.global_mapping(db, image_dir, out, opts)


def _incremental(db: Path, image_dir: Path, out: Path, params: SfmParams, n: int) -> dict:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = params.num_threads
    opts.random_seed = params.seed
    opts.ba_refine_principal_point = params.refine_principal_point
    bar = tqdm(total=n, desc="sfm: incremental", unit="frame", leave=False)
    try:
        return pycolmap.incremental_mapping(
            db, image_dir, out, opts, next_image_callback=lambda: bar.update(1)
        )
    finally:
        bar.close()


def _largest(models: dict) -> pycolmap.Reconstruction | None:
    models = [m for m in (models or {}).values() if m.num_reg_images() > 0]
    return max(models, key=lambda m: m.num_reg_images()) if models else None


def _map(ws: SfmWorkspace, image_dir: Path, n: int, params: SfmParams, timings: dict):
    """-> (largest model or None, mapper used, fallback used)."""
    shutil.rmtree(ws.mapping, ignore_errors=True)
    ws.mapping.mkdir(parents=True)
    # Map on a copy: view-graph calibration rewrites the database, the cache must stay as matched.
    db = ws.mapping / "database.db"
    shutil.copyfile(ws.db, db)
    mapper, model = params.mapper, None
    if mapper == "global":
        with _step("global mapping", timings):
            model = _largest(_global(db, image_dir, ws.mapping / "global", params))
        registered = model.num_reg_images() if model else 0
        if registered >= params.min_registered_ratio * n or not params.fallback_incremental:
            return model, "global", False
        log.warning(
            "sfm: global mapping registered %d/%d frames; trying incremental", registered, n
        )
        shutil.copyfile(ws.db, db)
    with _step("incremental mapping", timings):
        inc = _largest(_incremental(db, image_dir, ws.mapping / "incremental", params, n))
    fallback = mapper == "global"
    if model is not None and (inc is None or inc.num_reg_images() <= model.num_reg_images()):
        return model, "global", fallback
    return inc, "incremental", fallback


def run_sfm(
    image_dir: Path, names: Sequence[str], work_dir: Path, params: SfmParams, video: str = ""
) -> SfmResult:
    """SfM of the frames ``names`` (video order) in ``image_dir``.

    Raises ReconstructionError when no model comes out or fewer than
    ``params.min_registered_ratio`` of the frames register (listing them).
    """
    names = list(names)
    if len(names) < 3:
        raise ReconstructionError(f"SfM needs at least 3 frames, got {len(names)}", video=video)
    t_start = time.perf_counter()
    timings: dict[str, dict[str, float]] = {"wall": {}, "cpu": {}}
    c_start = time.process_time()
    ws = SfmWorkspace(work_dir)
    keys = cache_keys(names, file_digests(image_dir, names), params)
    pycolmap.set_random_seed(params.seed)
    with _colmap_quiet():
        state = ws.prepare(keys)
        cached_features = bool(state.get("features_done"))
        with _step("features", timings):
            if not cached_features:
                _extract(ws, Path(image_dir), names, params)
                ws.set_state(features_done=True)
        cached_matches = bool(state.get("matches_done"))
        with _step("matching", timings):
            n_pairs = len(image_pairs(len(names), params))
            if not cached_matches:
                n_pairs = _match(ws, names, params)
                ws.set_state(matches_key=keys["matches"], matches_done=True)
        verified = _verified_pairs(ws.db)
        model, mapper_used, fallback = _map(ws, Path(image_dir), len(names), params, timings)
        if model is None:
            raise ReconstructionError(
                f"SfM produced no model for the {len(names)} frames of video {video or '?'} "
                f"({verified} of {n_pairs} image pairs matched geometrically). {FAILURE_HINT}",
                video=video or None,
            )
    cams = camera_set_from_reconstruction(model, names, source=f"sfm:{mapper_used}")
    timings["wall"]["total"] = round(time.perf_counter() - t_start, 3)
    timings["cpu"]["total"] = round(time.process_time() - c_start, 3)
    metrics = {
        "source": "sfm",
        "n_frames": len(names),
        "n_registered": len(cams),
        "registered_ratio": registration_ratio(cams),
        "unregistered": cams.unregistered,
        "n_points": model.num_points3D(),
        "mean_reprojection_error_px": model.compute_mean_reprojection_error(),
        "mean_track_length": model.compute_mean_track_length(),
        "mapper": mapper_used,
        "fallback_used": fallback,
        "matcher": params.matcher,
        "n_pairs": n_pairs,
        "n_verified_pairs": verified,
        "cached": {"features": cached_features, "matches": cached_matches},
        "intrinsics": cams.intrinsics[0].to_dict(),
        "wall_time_s": timings["wall"],
        "cpu_time_s": timings["cpu"],
        "pycolmap": pycolmap.__version__,
    }
    log.info(
        "sfm: %d/%d frames registered, %d points, reprojection %.2f px (%s mapper%s), %.1f s",
        len(cams), len(names), metrics["n_points"], metrics["mean_reprojection_error_px"],
        mapper_used, ", fallback" if fallback else "", timings["wall"]["total"],
    )  # fmt: skip
    result = SfmResult(reconstruction=model, cameras=cams, metrics=metrics)
    check_registration(
        cams,
        params.min_registered_ratio,
        video,
        hint=f"The partial model is in {ws.mapping}. {FAILURE_HINT}",
    )
    return result
