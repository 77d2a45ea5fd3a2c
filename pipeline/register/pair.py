"""Register one video's partial mesh onto the reference video's: hypotheses, ICP, validation.

    hypotheses (RANSAC on FPFH features at several voxel sizes and seeds, or the user's point
    pairs) -> point-to-plane ICP -> + the 180 deg turns about the principal axes (auto) -> ICP
    -> about a continuous symmetry axis (a can's), the turn told by the print (spin.py)
    -> the translation refined on the silhouettes (``silhouette_refine``)
    -> every one scored by silhouette IoU in both videos' frames, and by the places of the
    frames' SIFT matches it maps together (features.py) -> the best mean IoU (ties within
    ``iou_tie``: the most matched places where one has ``feature_min_places``, then the
    frames' photo-consistency, colour agreement, ICP fitness; without enough places, a fit
    that turns the object over beats one within ``photo_margin`` that does not,
    ``choose``; a near tie warns, ``ambiguity``) -> the chosen fit made to meet the rays of
    its SIFT matches (``feature_refine``, rays.py) -> below ``min_iou`` an error naming the
    video -> relative scale by scale-free ICP.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from pipeline.errors import ReconstructionError
from pipeline.geometry import similarity_scale, umeyama
from pipeline.register.align import (
    dedupe,
    from_point_pairs,
    icp,
    ransac_hypotheses,
    same_transform,
    scale_icp,
    symmetry_variants,
    table_contact,
)
from pipeline.register.cloud import PartialMesh, preprocess, sample_surface
from pipeline.register.features import (
    FeatureCloud,
    count_places,
    feature_cloud,
    match_features,
    supported_places,
)
from pipeline.register.rays import fit_by_rays
from pipeline.register.spin import SurfacePrint, spin_axes, spin_fits
from pipeline.register.validate import (
    Silhouettes,
    ViewSet,
    color_agreement,
    mean_iou,
    pair_ious,
    photo_consistency,
    refine_translation,
)

REFINE_MARGIN = 0.15  # silhouette refinement moves IoU by a few hundredths, not by this
MATCHED_SCALE_PASSES = 3  # inliers re-picked by the similarity: the ratio then stops moving
RAYS_IOU_DROP = 0.02  # a shift by the rays that loses more silhouette IoU is not kept


@dataclass
class VideoSide:
    name: str
    mesh: PartialMesh  # its board frame, metres
    views: ViewSet  # a few of its frames (cameras in its board frame) with masks
    photo_views: ViewSet | None = None  # a few frames with images, for photo_consistency
    feature_views: ViewSet | None = None  # frames with full-size images, for SIFT (features.py)


@dataclass
class Hypothesis:
    label: str
    ref_from_video: np.ndarray  # [4, 4] rigid
    fitness: float
    inlier_rmse_m: float
    iou_ref_in_video: float  # reference mesh in the video's frames, mean over frames
    iou_video_in_ref: float
    iou_mean: float  # over all frames of both videos
    iou_min: float
    color_corr: float | None
    photo_corr: float | None = None  # the frames' luminance at common points (validate.py)
    feature_places: int | None = None  # places whose SIFT matches the fit maps together

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ref_from_video"] = np.asarray(self.ref_from_video).tolist()
        return d


@dataclass
class PairResult:
    video: str
    method: str  # auto | manual
    best: Hypothesis
    hypotheses: list[Hypothesis]  # every validated one, best first
    scale_ratio: float
    points_rms_m: float | None = None  # manual: residual of the picked pairs
    wall_s: float = 0.0
    warnings: list[str] = field(default_factory=list)
    ray_fit: dict | None = None  # the fine fit by the matches' rays, and whether it was kept
    feature_scale_ratio: float | None = None  # ref / video by the matched keypoints the fit maps


def _clouds(side: VideoSide, p, voxel_m: float):
    raw = sample_surface(side.mesh, p.n_points, p.table_cut_m, seed=p.seed)
    fine, _ = preprocess(raw, voxel_m)
    return raw, fine


def _unit_normals(cloud) -> np.ndarray | None:
    if not cloud.has_normals():
        return None
    n = np.asarray(cloud.normals)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _prints(ref: VideoSide, video: VideoSide, sils, clouds, offset_m: float):
    """Both partial meshes' prints: from their own frames where both have images, else
    from their colours (None where a side has neither)."""
    sides = (ref, video)
    if all(s.photo_views is not None and s.photo_views.images for s in sides) and all(
        c.has_normals() for c in clouds
    ):
        return [SurfacePrint.from_frames(sil, np.asarray(c.points), _unit_normals(c),
                                         s.photo_views, offset_m)
                for s, sil, c in zip(sides, sils, clouds, strict=True)]  # fmt: skip
    return [SurfacePrint.from_colors(np.asarray(c.points),
                                     np.asarray(c.colors) if c.has_colors() else None)
            for c in clouds]  # fmt: skip


def _tied_rivals(hyps: list[Hypothesis], iou_tie: float) -> list[Hypothesis]:
    """The fits after the first that tie with it on the silhouettes and are another fit."""
    best = hyps[0]
    return [h for h in hyps[1:] if h.iou_mean >= best.iou_mean - iou_tie
            and not same_transform(h.ref_from_video, best.ref_from_video, 5.0, 0.005)]  # fmt: skip


def clearly_more(a: int, b: int) -> bool:
    """Do a places beat b by two standard deviations of a fair split of a + b votes?"""
    return a - b >= 2.0 * np.sqrt(a + b)


def places_rank(hyps: list[Hypothesis], min_places: int | None) -> bool:
    """Do the SIFT matches rank the fits: does the one with most places have
    ``min_places``? (Fewer, on a plain object, are chance.)"""
    most = max((h.feature_places or 0) for h in hyps)
    return bool(min_places) and most >= min_places


def ambiguity(hyps: list[Hypothesis], iou_tie: float, margin: float,
              min_places: int | None = None) -> str | None:  # fmt: skip
    """A warning when nothing clearly tells the chosen fit from a different fit that ties
    with it on the silhouettes (e.g. a plain can and its upside-down twin): the merge may
    be wrong. Where the SIFT matches rank the fits (``places_rank``), the chosen fit must
    have clearly more places than every rival; else its photo-consistency must beat the
    rival's by ``margin``."""
    best, rivals = hyps[0], _tied_rivals(hyps, iou_tie)
    top = max(h.iou_mean for h in hyps)
    if places_rank([h for h in hyps if h.iou_mean >= top - iou_tie], min_places):
        for h in rivals:
            if not clearly_more(best.feature_places or 0, h.feature_places or 0):
                return (f"ambiguous registration: {h.label!r} ties with the chosen "
                        f"{best.label!r} on the silhouettes (IoU {h.iou_mean:.3f} vs "
                        f"{best.iou_mean:.3f}) and nearly on the SIFT matches "
                        f"({h.feature_places} vs {best.feature_places} places; a print "
                        "repeated on the object's sides?); check the merged mesh, or give "
                        "point pairs in register.points")  # fmt: skip
        return None
    for h in rivals:
        if best.photo_corr is None or h.photo_corr is None:
            continue
        if best.photo_corr - h.photo_corr < margin:
            return (f"ambiguous registration: {h.label!r} ties with the chosen {best.label!r} on "
                    f"the silhouettes (IoU {h.iou_mean:.3f} vs {best.iou_mean:.3f}) and nearly "
                    f"on the print (photo-consistency {h.photo_corr:.3f} vs "
                    f"{best.photo_corr:.3f}, register.photo_margin {margin}); check the "
                    "merged mesh, or give point pairs in register.points")  # fmt: skip
        return None
    return None


def turned_over(ref_from_video: np.ndarray) -> bool:
    """Does the fit stand the object on another face than in the reference (the video's
    table normal more than 60 deg from the reference's)?"""
    return float(np.asarray(ref_from_video)[2, 2]) < 0.5


def choose(hyps: list[Hypothesis], iou_tie: float, photo_margin: float | None = None,
           min_places: int | None = None) -> list[Hypothesis]:  # fmt: skip
    """Best first: mean IoU; within ``iou_tie`` of the best, the places of the SIFT
    matches where they rank the fits (``places_rank``, with ``min_places``), then the
    frames' photo-consistency (else the partial meshes' colour agreement), then fitness
    (silhouettes cannot tell a box from itself turned about an axis; its print can).
    The matches come first: shading-free, they are less fooled by a print repeated on
    sides that one lamp lights differently in each video (the photo-consistency preferred
    the lit-alike twin of the HOPE milk and cream cheese boxes; the places did not).

    With ``photo_margin``, where the matches do not rank: when the best leaves the object
    on the reference's face and a fit that turns it over ties on the silhouettes and comes
    within the margin on the print, the turned fit goes first. The capture turns the
    object over between videos, and a box fits itself upside down: on the demo box the
    print of such twins differed by noise (0.069 unturned vs 0.047 for the right, turned
    fit in one fresh-clone run)."""
    top = max(h.iou_mean for h in hyps)
    tied = [h for h in hyps if h.iou_mean >= top - iou_tie]
    by_places = places_rank(tied, min_places)

    def key(h: Hypothesis):
        photo = -2.0 if h.photo_corr is None else h.photo_corr
        color = -2.0 if h.color_corr is None else h.color_corr
        votes = (h.feature_places or 0) if by_places else 0
        return (h.iou_mean >= top - iou_tie, votes, photo, color, h.fitness, h.iou_mean)

    ranked = sorted(hyps, key=key, reverse=True)
    best = ranked[0]
    if (by_places or photo_margin is None or best.photo_corr is None
            or turned_over(best.ref_from_video)):  # fmt: skip
        return ranked
    for i, h in enumerate(ranked[1:], 1):
        if (key(h)[0] and h.photo_corr is not None and turned_over(h.ref_from_video)
                and best.photo_corr - h.photo_corr < photo_margin):  # fmt: skip
            return [h, *ranked[:i], *ranked[i + 1 :]]
    return ranked


def _features(ref: VideoSide, video: VideoSide, sil_ref: Silhouettes, sil_vid: Silhouettes,
              p) -> tuple[FeatureCloud, FeatureCloud, np.ndarray] | None:  # fmt: skip
    """Both videos' SIFT keypoints on their partial meshes and their matches (None where a
    side has no frames for it)."""
    if ref.feature_views is None or video.feature_views is None:
        return None
    a = feature_cloud(sil_ref, ref.feature_views, p.feature_shading_px)
    b = feature_cloud(sil_vid, video.feature_views, p.feature_shading_px)
    return a, b, match_features(a, b, p.feature_ratio, p.feature_separation_m)


def register_pair(
    ref: VideoSide, video: VideoSide, p, points: list[tuple[np.ndarray, np.ndarray]] | None = None,
    check_iou: bool = True,
) -> PairResult:
    """``p``: RegisterParams. ``points``: [(ref_xyz, video_xyz), ...] for the manual path.
    ``check_iou`` false: a best fit below ``min_iou`` is returned, not an error (the
    rounds of an unscaled pair, whose early scale is still off: unscaled.py)."""
    t0 = time.perf_counter()
    diag = ref.mesh.diagonal_m()
    fine_voxel = p.icp_voxel_fraction * diag
    dists = [f * diag for f in p.icp_distance_fractions]
    ref_raw, ref_fine = _clouds(ref, p, fine_voxel)
    vid_raw, vid_fine = _clouds(video, p, fine_voxel)
    # the wide first ICP passes on a cloud 3x coarser: they only need to get close
    ref_mid, _ = preprocess(ref_raw, 3 * fine_voxel)
    vid_mid, _ = preprocess(vid_raw, 3 * fine_voxel)

    points_rms = None
    if points:
        init, points_rms = from_point_pairs(np.array([a for a, _ in points]),
                                            np.array([b for _, b in points]))  # fmt: skip
        coarse = [("manual points", init)]
    else:
        coarse = ransac_hypotheses(vid_raw, ref_raw, [f * diag for f in p.voxel_fractions],
                                   list(p.seeds), p.ransac_iterations)  # fmt: skip

    vid_low, ref_low = np.asarray(vid_raw.points), np.asarray(ref_raw.points)

    def refine(cands):
        out = []
        for label, t in cands:
            t, *_ = icp(vid_mid, ref_mid, t, dists[:-1], p.icp_max_iterations)
            t, fitness, rmse = icp(vid_fine, ref_fine, t, dists[-1:], p.icp_max_iterations)
            if p.table_contact:
                t = table_contact(t, vid_low, ref_low)
            out.append((label, t, fitness, rmse))
        return dedupe(out, key=lambda r: r[1])

    # distinct results, best fitness first: a wrong object gives a new one every run
    coarse = dedupe(coarse, key=lambda c: c[1], deg=10.0, metres=0.01)
    refined = sorted(refine(coarse), key=lambda r: -r[2])[: p.max_hypotheses]
    if not points and p.symmetry_variants:
        vp, rp = np.asarray(vid_fine.points), np.asarray(ref_fine.points)
        turned = [v for _, t, *_ in refined for v in symmetry_variants(t, vp, rp)]
        refined = dedupe(refined + refine(turned), key=lambda r: r[1])

    sil_ref, sil_vid = Silhouettes(ref.mesh), Silhouettes(video.mesh)
    if not points and p.spin_step_deg > 0:
        axes = spin_axes(ref_fine, fine_voxel, p.seed)
        prints = _prints(ref, video, (sil_ref, sil_vid), (ref_fine, vid_fine), 0.5 * fine_voxel)
        if axes and all(q is not None for q in prints):
            video_axes = spin_axes(vid_fine, fine_voxel, p.seed)
            refined = spin_fits(refined, axes, video_axes, *prints, p.spin_step_deg,
                                fine_voxel)  # fmt: skip
    feats = _features(ref, video, sil_ref, sil_vid, p)
    vid_pts, ref_pts = np.asarray(vid_fine.points), np.asarray(ref_fine.points)
    vid_rgb = np.asarray(vid_fine.colors) if vid_fine.has_colors() else None
    ref_rgb = np.asarray(ref_fine.colors) if ref_fine.has_colors() else None
    ref_n = _unit_normals(ref_fine)  # outward: the sampled triangle normals point out
    hyps = []
    for label, t, fitness, rmse in refined:
        # refine only fits that could pass: a wrong object's dozen fits need not cost seconds
        if p.silhouette_refine and mean_iou(sil_ref, sil_vid, ref.views, video.views,
                                            t) >= p.min_iou - REFINE_MARGIN:  # fmt: skip
            t, _ = refine_translation(sil_ref, sil_vid, ref.views, video.views, t)
        a, b = pair_ious(sil_ref, sil_vid, ref.views, video.views, t)  # [Nv], [Nr]
        both = np.concatenate([a, b])
        moved = vid_pts @ t[:3, :3].T + t[:3, 3]
        corr = color_agreement(moved, vid_rgb, ref_pts, ref_rgb, dists[-1])
        photo = None
        if ref.photo_views is not None and video.photo_views is not None and ref_n is not None:
            photo = photo_consistency(sil_ref, ref_pts, ref_n, ref.photo_views,
                                      video.photo_views, t, 0.5 * fine_voxel)  # fmt: skip
        places = None if feats is None else supported_places(*feats, t, p.feature_tol_m)
        hyps.append(Hypothesis(label, t, fitness, rmse, float(a.mean()), float(b.mean()),
                               float(both.mean()), float(both.min()), corr, photo,
                               places))  # fmt: skip
    hyps = choose(hyps, p.iou_tie, p.photo_margin, p.feature_min_places)
    warn = ambiguity(hyps, p.iou_tie, p.photo_margin, p.feature_min_places)
    ray_fit = None
    if feats is not None and p.feature_refine != "off":  # after the manual points too
        hyps[0], ray_fit = _by_rays(hyps[0], feats, p, sil_ref, sil_vid, ref.views, video.views)
    best = hyps[0]
    if check_iou and best.iou_mean < p.min_iou:
        how = "the picked points" if points else f"{len(hyps)} hypotheses"
        raise ReconstructionError(
            f"registration of video {video.name!r} onto {ref.name!r} failed: the best of "
            f"{how} ({best.label}) reaches silhouette IoU {best.iou_mean:.3f} < "
            f"register.min_iou {p.min_iou}: the captures do not overlap enough, show different "
            "objects, or a mask/partial mesh is bad. Check the contact sheets and partial "
            "meshes, or give point pairs in register.points (neuralmeshing pick-points)",
            video=video.name,
        )
    scale = scale_icp(vid_fine, ref_fine, best.ref_from_video, dists[-1], p.icp_max_iterations)
    feat_scale = None if feats is None else matched_scale(*feats, best.ref_from_video, p)
    return PairResult(video.name, "manual" if points else "auto", best, hyps, scale, points_rms,
                      time.perf_counter() - t0, [warn] if warn else [], ray_fit,
                      feat_scale)  # fmt: skip


def matched_scale(ref: FeatureCloud, video: FeatureCloud, pairs: np.ndarray,
                  ref_from_video: np.ndarray, p) -> float | None:  # fmt: skip
    """Relative scale ref / video of the matched keypoints that the fit maps within
    ``feature_tol_m`` (a similarity of those points), where they hold ``feature_min_places``
    places; None otherwise. They lie on what both videos saw of the print, so unlike the
    free-scale ICP it is not pulled by the surfaces the fields closed by a guess."""
    if not len(pairs):
        return None
    t = np.asarray(ref_from_video, float)
    vid, near = video.points[pairs[:, 1]], ref.points[pairs[:, 0]]
    for _ in range(MATCHED_SCALE_PASSES):  # matches picked by the rigid fit favour a ratio of 1
        ok = np.linalg.norm(vid @ t[:3, :3].T + t[:3, 3] - near, axis=1) < p.feature_tol_m
        if count_places(near[ok], p.feature_tol_m) < p.feature_min_places:
            return None
        t = umeyama(vid[ok], near[ok])
    return similarity_scale(t)


def _by_rays(best: Hypothesis, feats, p, sil_ref: Silhouettes, sil_vid: Silhouettes,
             ref_views: ViewSet, video_views: ViewSet) -> tuple[Hypothesis, dict | None]:
    """The chosen fit shifted (``feature_refine: full``, or ``auto`` where that brings the
    rays much closer: and turned) to where its matches' rays meet, if they are enough and
    the move is a fine one (``feature_refine_max_px``, ``feature_tol_m``, 2 deg); its
    scores redone."""
    if (best.feature_places or 0) < p.feature_min_places:
        return best, None
    fit, other = fit_by_rays(*feats, best.ref_from_video, p.feature_tol_m, p.feature_refine)
    if fit is None:
        return best, None
    t = fit.ref_from_video
    a, b = pair_ious(sil_ref, sil_vid, ref_views, video_views, t)
    both = np.concatenate([a, b])
    # the masks' feet bias the silhouettes by ~0.002 (demo box), a wrong shift by far more
    kept = bool(fit.median_px <= p.feature_refine_max_px and fit.moved_m <= p.feature_tol_m
                and fit.moved_deg <= 2.0 and both.mean() >= best.iou_mean - RAYS_IOU_DROP)
    record = {**fit.to_dict(), "iou_mean": round(float(both.mean()), 4), "kept": kept}
    if other is not None:
        record["other_median_px"] = round(other.median_px, 3)  # the fit auto did not take
    if not kept:
        return best, record
    return replace(best, label=f"{best.label} + rays", ref_from_video=t,
                   iou_ref_in_video=float(a.mean()), iou_video_in_ref=float(b.mean()),
                   iou_mean=float(both.mean()), iou_min=float(both.min()),
                   feature_places=supported_places(*feats, t, p.feature_tol_m)), record
