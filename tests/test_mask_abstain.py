"""Smooth pixels outside a mask abstain from the hulls' vote where the other views'
colours agree (pipeline/mask/abstain.py), on analytic renders (test_mask_first_region's
scene): a 22 cm cylinder with a plain top, darker than the even backdrop past the table,
seen from a low ring (below the top), a mid one (a little above the top: it sees the top
face as a thin ellipse against the backdrop) and a high one (the top against the table).
As GrabCut did on the Fuze bottle's grey base, the mid views' masks leave the top face
out; the exact masks are the truth."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.carve import carve_coarse_to_fine
from pipeline.geometry import look_at_cam_from_world
from pipeline.hull import VoxelGrid
from pipeline.mask.abstain import photo_consistent
from pipeline.mask.plane import TableCue
from pipeline.mask.propagate import MIN_VIEW_FRAC, hull_of, hull_seeds
from pipeline.mask.region import Region
from pipeline.mask.views import View, dilate, scene_centre
from pipeline.params import MaskParams
from tests.test_mask_first_region import HEIGHT_M, HIGH, LOW, RADIUS_M, render_with_masks

MID = (0.45, 0.34, 0.12)
RINGS = [(LOW, MID, HIGH)[i % 3] for i in range(24)]
TOP_GREY = 100.0  # the backdrop is 128


@pytest.fixture(scope="module")
def scene():
    return make_scene(RINGS)


def make_scene(rings):
    views, exact, tops = render_with_masks(rings, TOP_GREY)
    mid = [i for i, ring in enumerate(rings) if ring == MID]
    masks = [m & ~t if i in mid else m for i, (m, t) in enumerate(zip(exact, tops, strict=True))]
    p = MaskParams(n_jobs=1)
    cue = TableCue(views, scene_centre(views), p.plane_diff_max, p.plane_texture_min)
    full = (slice(0, views[0].shape[0]), slice(0, views[0].shape[1]))
    # what refine() passes: the smooth pixels of the possible region outside the mask
    def abstaining(mask, exact, i):
        return cue.textureless(i, full) & dilate(exact, 10) & ~mask

    abstain = [abstaining(m, e, i) for i, (m, e) in enumerate(zip(masks, exact, strict=True))]
    exact_abstain = [abstaining(e, e, i) for i, e in enumerate(exact)]
    grid = VoxelGrid.from_bounds(np.array([-0.06, -0.06, 0.0]), np.array([0.06, 0.06, 0.27]), 90)
    region = Region(grid, np.ones(grid.shape, bool), np.zeros((0, 3)), table=True)
    return views, masks, tops, abstain, region, mid, (exact, exact_abstain)


def top_layer(region: Region, depth_m: float = 0.006) -> float:
    """The share of the top face's disc (6 mm in from the side: the rim's voxels are seen
    past the edge by some views) the region fills in its top ``depth_m``."""
    xyz = region.grid.centers()
    disc = (np.hypot(xyz[:, 0], xyz[:, 1]) < RADIUS_M - 0.006) & (xyz[:, 2] < HEIGHT_M)
    layer = disc & (xyz[:, 2] > HEIGHT_M - depth_m)
    return float(np.mean(region.occupied.ravel()[layer]))


def test_the_mid_views_abstain_on_the_top_face(scene):
    """In a mid view, most of the top face the mask left out is smooth: it abstains."""
    _, _, tops, abstain, _, mid, _ = scene
    for i in mid:
        assert np.count_nonzero(abstain[i] & tops[i]) > 0.5 * np.count_nonzero(tops[i])


def test_hull_keeps_the_top_face_the_mid_masks_lost_and_no_more(scene):
    views, masks, _, abstain, region, _, _ = scene
    voxel = region.grid.voxel_m
    plain = hull_of(region, views, masks, 0.1)
    kept = hull_of(region, views, masks, 0.1, abstain=abstain)
    # 8 of 24 views miss the top face: without abstaining its top 6 mm are carved, down
    # to where the mid views see the side
    assert top_layer(plain) < 0.05, top_layer(plain)
    assert top_layer(kept) > 0.9, top_layer(kept)  # measured 0.95
    xyz = kept.grid.centers()[kept.occupied.ravel()]
    # the exact masks' hull ends at 0.2265 (its masks dilated by a pixel), this at 0.2235
    assert xyz[:, 2].max() < HEIGHT_M + 2 * voxel
    assert np.hypot(xyz[:, 0], xyz[:, 1]).max() < RADIUS_M + 2 * voxel
    assert len(kept.saved) and kept.saved[:, 2].min() > HEIGHT_M - 0.02  # only the top


def test_photo_consistency_stops_the_space_over_the_top(scene):
    """With right masks (the HOPE milk carton's case), abstaining alone keeps the space
    over the top face: the low views see it against the backdrop (smooth: they abstain),
    the mid and high ones against the top face (inside their masks). Its colours differ
    (the backdrop vs the top), so the photo test rejects it; the top face itself, in the
    scene's masks that lose it, passes."""
    views, masks, _, abstain, region, _, (exact, exact_abstain) = scene
    grid = region.grid
    cams = np.stack([v.cam_from_world for v in views])
    args = dict(max_misses=2, dilate_px=1, min_views=int(np.ceil(MIN_VIEW_FRAC * len(views))))
    xyz = grid.centers()
    loose = carve_coarse_to_fine(grid, exact, [v.intr for v in views], cams,
                                 abstain=exact_abstain, **args)  # fmt: skip
    over = xyz[loose.ravel() & (xyz[:, 2] > HEIGHT_M + 0.005)]
    assert len(over) > 100
    assert photo_consistent(over, views, exact, exact_abstain).mean() < 0.05
    loose = carve_coarse_to_fine(grid, masks, [v.intr for v in views], cams,
                                 abstain=abstain, **args)  # fmt: skip
    top = xyz[loose.ravel() & (xyz[:, 2] > HEIGHT_M - 0.006) & (xyz[:, 2] < HEIGHT_M)
              & (np.hypot(xyz[:, 0], xyz[:, 1]) < RADIUS_M - 0.006)]  # fmt: skip
    assert len(top) > 100
    assert photo_consistent(top, views, masks, abstain).mean() > 0.9


def test_the_saved_top_is_sure_object_in_the_mid_views(scene):
    """The next round's seeds: the saved voxels' smooth pixels are sure object, so GrabCut
    cannot drop the top face again."""
    views, masks, tops, abstain, region, mid, _ = scene
    loose = hull_of(region, views, masks, 0.1, abstain=abstain)
    strict = hull_of(loose, views, masks, 0.0, dilate_px=0, inside=True, abstain=abstain)
    plain = hull_of(region, views, masks, 0.1)
    plain_strict = hull_of(plain, views, masks, 0.0, dilate_px=0, inside=True)
    for i in mid:
        without = hull_seeds(views[i], plain, plain_strict, 5, 4)
        seeds = hull_seeds(views[i], loose, strict, 5, 4, abstain[i])
        on_top = np.count_nonzero(tops[i])
        assert np.count_nonzero(seeds.sure & tops[i]) > 0.4 * on_top
        assert np.count_nonzero(without.sure & tops[i]) < 0.1 * on_top
        # and nothing of the backdrop
        assert np.count_nonzero(seeds.sure & ~dilate(masks[i] | tops[i], 1)) == 0


def fin_views(abstaining: set[int], lit: float = 110.0, shaded: float = 53.0):
    """36 views around a thin vertical plate (the plane y = 0: the milk carton's sealed
    fin), every 10 deg from 5 deg; those at y > 0 see its lit face, the others its shaded
    one. Each image is the colour its view sees there (uniform: only the rule is tested);
    the ``abstaining`` views lost the plate (smooth pixels outside the mask), the others
    keep it."""
    intr = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    views, masks, abstain = [], [], []
    for k in range(36):
        a = np.radians(5 + 10 * k)
        eye = np.array([0.4 * np.cos(a), 0.4 * np.sin(a), 0.15])
        grey = lit if eye[1] > 0 else shaded
        image = np.full((120, 160, 3), grey, np.uint8)
        views.append(View(f"v{k:02d}", image, intr,
                          look_at_cam_from_world(eye, np.array([0.0, 0.0, 0.105]))))  # fmt: skip
        masks.append(np.full((120, 160), k not in abstaining))
        abstain.append(np.full((120, 160), k in abstaining))
    rng = np.random.default_rng(0)
    plate = np.stack([rng.uniform(-0.03, 0.03, 50), np.zeros(50), rng.uniform(0.1, 0.11, 50)], 1)
    return plate, views, masks, abstain


def test_a_thin_parts_lit_face_is_checked_against_the_views_on_its_side():
    """The fin's low views on its lit side (45-135 deg) lose it against the backdrop: 8
    views keep it with the same colour on that side, the 18 across see the shaded face.
    All 26 voting, 8 < 26 / 3 would reject it; the views on the abstaining ones' side
    alone (8 of 8) accept it. Seen from that side in a colour no keeping view shows (the
    space over a top face), it is still rejected."""
    lost = set(range(4, 14))
    plate, views, masks, abstain = fin_views(lost)
    assert photo_consistent(plate, views, masks, abstain).all()
    plate, views, masks, abstain = fin_views(lost, lit=130.0)  # the abstaining see 130 too
    for k in range(36):  # ... but the keeping views on that side see something else
        if k not in lost and views[k].image[0, 0, 0] == 130:
            views[k].image[:] = 80
    assert not photo_consistent(plate, views, masks, abstain).any()


def test_views_abstaining_all_round_leave_every_keeping_view_a_vote():
    """Abstaining views spread all round (every 4th) have no side: all 27 keeping views
    vote, and the 8 that agree with their colour are fewer than a third of them."""
    plate, views, masks, abstain = fin_views({k for k in range(36) if k % 4 == 0})
    agreeing = {1, 2, 3, 5, 6, 7, 9, 10}
    for k, view in enumerate(views):
        view.image[:] = 110 if k % 4 == 0 or k in agreeing else 53
    assert not photo_consistent(plate, views, masks, abstain).any()
    for k in (11, 13):  # 10 of 27: more than a third
        views[k].image[:] = 110
    assert photo_consistent(plate, views, masks, abstain).all()
