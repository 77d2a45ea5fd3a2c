"""The printed board: its geometry in the world (board) frame, and detecting it in images.

World frame (the project convention): origin at the board's first inner corner, x along the
board's squares_x direction, y along squares_y, z up out of the table towards the
camera, metres. Inner corner (i, j) has id ``j * nx + i`` and sits at
``(i * square_m, j * square_m, 0)`` (nx = squares_x - 1).

Checkerboard: the square covering x in [-s, 0], y in [-s, 0] is black. OpenCV
returns the inner corners in one of four orders (eight for square grids);
:func:`detect_board` picks the one whose z axis points towards the camera (image
handedness) and whose corner-0 outside square is black. That colour test only
works when squares_x + squares_y is odd: an even sum makes the board 180-degree
symmetric, and the detection comes back ``ambiguous`` (the marker stage then
orders each frame consistently with the SfM cameras, and the world frame is
defined only up to that symmetry - use an odd/even board or a ChArUco board).

ChArUco: ids are fixed by the markers. OpenCV's board frame has y pointing down
the printed image and z into the print (the camera sits at negative z), so the
world here is OpenCV's frame flipped in y: our corner (i, j) is OpenCV's corner
(i, ny - 1 - j), the origin is the bottom-left inner corner of the image that
``CharucoBoard.generateImage`` prints, x runs right and y up that image.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from pipeline.cameras import CameraSet, Intrinsics
from pipeline.errors import ParamsError, ReconstructionError
from pipeline.geometry import make_transform, rotation_angle_deg
from pipeline.params import BoardParams

# Measured on synthetic views (known corners): the SB detector on an image downscaled
# to <= 640 px, then cv2.cornerSubPix at full resolution, is ~5-10x faster at 1280x960
# (40-75 ms vs 440-730 ms per frame) and more accurate (corner error p90 0.05 px vs
# 0.17 px) than SB with CALIB_CB_ACCURACY at full resolution; at 640x480 cornerSubPix
# halves SB's error (p90 0.09 vs 0.28 px). OpenCV's ChArUco corners are already refined
# (p90 0.1 px): another cornerSubPix made them no better.
# EXHAUSTIVE finds more boards seen at 20-25 degrees elevation (5/10 vs 1/10 views at
# 1280x960); NORMALIZE_IMAGE found no more boards and doubled the cost of frames without one.
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE
DETECT_SIDE_PX = 640
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


@dataclass(frozen=True)
class BoardDetection:
    """Board corners found in one image."""

    ids: np.ndarray  # [K] int, canonical corner ids (world convention above)
    corners_px: np.ndarray  # [K, 2] pixel coords in the image as given (distorted)
    # Checkerboard with squares_x + squares_y even: 180 degree ordering not fixed by the image.
    ambiguous: bool = False

    def __len__(self) -> int:
        return len(self.ids)


def board_points(board: BoardParams) -> np.ndarray:
    """World positions of all inner corners, indexed by id. [nx * ny, 3]"""
    nx, ny = board.inner_corners
    j, i = np.mgrid[0:ny, 0:nx]
    return np.stack([i.ravel(), j.ravel(), np.zeros(nx * ny)], axis=1) * board.square_m


def spans_plane(board: BoardParams, ids: np.ndarray) -> bool:
    """Whether these corners are not all on one line (PnP and the fit need a plane)."""
    pts = board_points(board)[np.asarray(ids, int), :2]
    if len(pts) < 3:
        return False
    return bool(np.linalg.matrix_rank(pts - pts.mean(0), tol=1e-6 * board.square_m) == 2)


def board_center(board: BoardParams) -> np.ndarray:
    """Centre of the inner-corner grid in the world frame. [3]"""
    nx, ny = board.inner_corners
    return np.array([(nx - 1) / 2, (ny - 1) / 2, 0.0]) * board.square_m


def charuco_board(board: BoardParams) -> cv2.aruco.CharucoBoard:
    name = board.dictionary
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ParamsError(
            f"marker.board.dictionary {name!r} is not an OpenCV ArUco dictionary "
            "(e.g. DICT_4X4_50, DICT_5X5_250, DICT_6X6_250, DICT_APRILTAG_36h11)"
        )
    if board.marker_m >= board.square_m:
        raise ParamsError(
            f"marker.board.marker_m ({board.marker_m}) must be smaller than square_m "
            f"({board.square_m})"
        )
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    cb = cv2.aruco.CharucoBoard(
        (board.squares_x, board.squares_y), board.square_m, board.marker_m, dictionary
    )
    cb.setLegacyPattern(board.legacy_pattern)
    return cb


def render_board(
    board: BoardParams, px_per_square: int = 100, margin_squares: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """The board as it is printed, seen from above (x right, y up), with a white margin.

    Returns (image [H, W] uint8, pixel_from_world [3, 3]) where pixel_from_world
    maps world (x, y, 1) on the board plane to pixel coords (pixel centres at
    integers).
    """
    s, k = board.square_m, px_per_square / board.square_m
    margin = int(round(margin_squares * px_per_square))
    w, h = board.squares_x * px_per_square, board.squares_y * px_per_square
    if board.kind == "charuco":
        inner = charuco_board(board).generateImage((w, h), marginSize=0, borderBits=1)
        # OpenCV's image has y_cv down from its top edge; our y = (squares_y - 1) s - y_cv.
    else:
        a = np.arange(w) // px_per_square  # square column = x index (0 at x in [-s, 0])
        b = board.squares_y - 1 - np.arange(h) // px_per_square  # square row, y upwards
        inner = np.where((a[None, :] + b[:, None]) % 2 == 0, 0, 255).astype(np.uint8)
    image = np.full((h + 2 * margin, w + 2 * margin), 255, np.uint8)
    image[margin : margin + h, margin : margin + w] = inner
    # u = margin - 0.5 + (x + s) k ;  v = margin - 0.5 + ((squares_y - 1) s - y) k
    pixel_from_world = np.array(
        [
            [k, 0.0, margin - 0.5 + s * k],
            [0.0, -k, margin - 0.5 + (board.squares_y - 1) * s * k],
            [0.0, 0.0, 1.0],
        ]
    )
    return image, pixel_from_world


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grey from grey, BGR or BGRA (channel order matters little for a b/w board)."""
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def detect_board(
    image: np.ndarray, board: BoardParams, min_corners: int = 6, refine: bool = True
) -> BoardDetection | None:
    """Find the board in one image (grey or BGR); None when it is not there.

    ChArUco: ``min_corners`` interpolated corners at least (OpenCV refines them
    itself). Checkerboard: all inner corners, refined by cornerSubPix unless
    ``refine`` is false.
    """
    gray = to_gray(image)
    if board.kind == "charuco":
        return _detect_charuco(gray, board, min_corners)
    return _detect_checkerboard(gray, board, refine)


def _detect_charuco(
    gray: np.ndarray, board: BoardParams, min_corners: int
) -> BoardDetection | None:
    detector = cv2.aruco.CharucoDetector(charuco_board(board))
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    nx, ny = board.inner_corners
    ids_cv = ids.ravel().astype(int)
    ours = (ny - 1 - ids_cv // nx) * nx + ids_cv % nx
    order = np.argsort(ours)
    return BoardDetection(ours[order], corners.reshape(-1, 2).astype(float)[order])


def _detect_checkerboard(
    gray: np.ndarray, board: BoardParams, refine: bool
) -> BoardDetection | None:
    nx, ny = board.inner_corners
    raw = None
    factor = min(1.0, DETECT_SIDE_PX / max(gray.shape))
    for f in dict.fromkeys([factor, 1.0]):  # downscaled first; full size if not found
        small = (
            gray if f == 1.0 else cv2.resize(gray, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        )
        found, corners = cv2.findChessboardCornersSB(small, (nx, ny), flags=SB_FLAGS)
        if found:
            raw = (corners.reshape(ny, nx, 2).astype(float) + 0.5) / f - 0.5  # pixel centres
            break
    if raw is None:
        return None
    if refine:
        raw = refine_corners(gray, raw)
    grid, ambiguous = canonical_grid(raw, gray, board)
    return BoardDetection(np.arange(nx * ny), grid.reshape(-1, 2), ambiguous)


def refine_corners(gray: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """cv2.cornerSubPix on a corner grid [ny, nx, 2]; the window reaches 0.4 of the
    shortest corner spacing so it never takes in a neighbouring corner."""
    spacing = min(
        np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
        np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
    )
    half = int(np.clip(0.4 * spacing, 2, 15))
    pts = grid.reshape(-1, 1, 2).astype(np.float32)
    pts = cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), SUBPIX_CRITERIA)
    return pts.reshape(grid.shape).astype(float)


# --- checkerboard ordering ------------------------------------------------------------


def _grid_transforms(nx: int, ny: int) -> list:
    """Maps of a [ny, nx, ...] corner grid onto itself (transposes only for square grids)."""
    out = [lambda g: g, lambda g: g[:, ::-1], lambda g: g[::-1, :], lambda g: g[::-1, ::-1]]
    if nx == ny:
        out += [lambda g, f=f: f(g.swapaxes(0, 1)) for f in list(out)]
    return out


def _right_handed(grid: np.ndarray) -> bool:
    """z = x cross y points towards the camera: in pixel coords (v down) that is a negative
    2D cross product of the grid's x and y directions."""
    d_i = (grid[:, 1:] - grid[:, :-1]).mean((0, 1))
    d_j = (grid[1:] - grid[:-1]).mean((0, 1))
    return d_i[0] * d_j[1] - d_i[1] * d_j[0] < 0


def _corner_square_black(board: BoardParams) -> np.ndarray:
    """Colour of the outside square at corners 0, x-end, y-end, xy-end (True = black)."""
    sx, sy = board.squares_x, board.squares_y
    return np.array([True, (sx - 1) % 2 == 0, (sy - 1) % 2 == 0, (sx + sy) % 2 == 0])


def _outside_square_gray(grid: np.ndarray, gray: np.ndarray) -> np.ndarray:
    """Mean intensity of the square diagonally outside each grid corner (order as above).

    A homography fitted to the 3x3 corners nearest each grid corner extrapolates half a
    square outwards; local, so lens distortion barely matters. NaN when off the image.
    """
    ny, nx = grid.shape[:2]
    out = np.full(4, np.nan)
    offs = np.linspace(-0.25, 0.25, 5)
    patch = np.stack(np.meshgrid(offs, offs), -1).reshape(-1, 2)
    for k, (ci, cj) in enumerate([(0, 0), (nx - 1, 0), (0, ny - 1), (nx - 1, ny - 1)]):
        di, dj = (1 if ci == 0 else -1), (1 if cj == 0 else -1)
        ii, jj = np.meshgrid(ci + di * np.arange(3), cj + dj * np.arange(3))
        src = np.stack([ii.ravel(), jj.ravel()], 1).astype(np.float32)
        dst = grid[jj.ravel(), ii.ravel()].astype(np.float32)
        h, _ = cv2.findHomography(src, dst)
        if h is None:
            continue
        centre = np.array([ci - 0.5 * di, cj - 0.5 * dj])
        pts = cv2.perspectiveTransform((centre + patch)[None].astype(np.float32), h)[0]
        u, v = np.round(pts).astype(int).T
        inside = (u >= 0) & (u < gray.shape[1]) & (v >= 0) & (v < gray.shape[0])
        if inside.all():
            out[k] = gray[v, u].mean()
    return out


def canonical_grid(
    raw: np.ndarray, gray: np.ndarray, board: BoardParams
) -> tuple[np.ndarray, bool]:
    """Reorder OpenCV's corner grid [ny, nx, 2] to the world convention.

    Returns (grid [ny, nx, 2] with grid[j, i] = corner id j*nx+i, ambiguous).
    """
    nx, ny = board.inner_corners
    expected = np.where(_corner_square_black(board), -1.0, 1.0)  # black dark, white bright
    best, best_score = None, -np.inf
    for f in _grid_transforms(nx, ny):
        cand = np.ascontiguousarray(f(raw))
        if cand.shape != raw.shape or not _right_handed(cand):
            continue
        g = _outside_square_gray(cand, gray)
        ok = ~np.isnan(g)
        score = float(np.sum(expected[ok] * (g[ok] - g[ok].mean()))) if ok.sum() >= 2 else 0.0
        if score > best_score:
            best, best_score = cand, score
    return best, (board.squares_x + board.squares_y) % 2 == 0  # square grids: sum is even


def symmetric_orderings(det: BoardDetection, board: BoardParams) -> list[BoardDetection]:
    """All orderings of an ambiguous checkerboard detection the image cannot tell apart.

    Rotations of the grid that keep handedness and corner colours: 180 degrees
    (and 90 degrees for square grids). The first entry is ``det`` itself.
    """
    nx, ny = board.inner_corners
    if not det.ambiguous or len(det) != nx * ny:
        return [det]
    grid = det.corners_px.reshape(ny, nx, 2)
    rots = [lambda g: g[::-1, ::-1]]
    if nx == ny:
        rots += [lambda g: g.swapaxes(0, 1)[::-1], lambda g: g.swapaxes(0, 1)[:, ::-1]]
    black = _corner_square_black(board)
    index = np.arange(nx * ny).reshape(ny, nx)
    corner_of = {0: 0, nx - 1: 1, (ny - 1) * nx: 2, nx * ny - 1: 3}
    out = [det]
    for r in rots:
        if black[corner_of[int(r(index)[0, 0])]]:  # new corner 0 still has a black square out
            out.append(BoardDetection(det.ids, r(grid).reshape(-1, 2).copy(), True))
    return out


# --- board pose -----------------------------------------------------------------------


def board_pose(det: BoardDetection, board: BoardParams, k: Intrinsics) -> tuple[np.ndarray, float]:
    """Metric ``cam_from_world`` of one detection by PnP (distortion aware), and its
    reprojection RMS in pixels."""
    obj = board_points(board)[det.ids]
    img = det.corners_px.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, k.K, k.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ReconstructionError("PnP failed on a board detection")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, k.K, k.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k.K, k.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()), rms


def calibrate_from_board(
    detections: list[BoardDetection], board: BoardParams, guess: Intrinsics
) -> Intrinsics | None:
    """Zhang calibration from the board views alone (principal point and k3 fixed,
    like the SfM camera): intrinsics independent of SfM, to check its metric."""
    usable = [d for d in detections if len(d) >= 8 and spans_plane(board, d.ids)]
    if len(usable) < 5:
        return None
    obj = [board_points(board)[d.ids].astype(np.float32) for d in usable]
    img = [d.corners_px.astype(np.float32).reshape(-1, 1, 2) for d in usable]
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
             | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)  # fmt: skip
    try:
        _, k, dist, _, _ = cv2.calibrateCamera(
            obj, img, (guess.width, guess.height), guess.K.copy(), guess.dist.copy(), flags=flags
        )
    except cv2.error:
        return None
    d = dist.ravel()
    return replace(guess, fx=float(k[0, 0]), fy=float(k[1, 1]), k1=float(d[0]), k2=float(d[1]),
                   p1=0.0, p2=0.0, k3=0.0)  # fmt: skip


def resolve_symmetric(
    detections: dict[str, BoardDetection], cameras: CameraSet, board: BoardParams
) -> dict[str, BoardDetection]:
    """Order symmetric-board detections consistently across frames.

    Each frame's board-to-SfM rotation (PnP rotation composed with the SfM
    camera's) must agree; every frame takes the ordering closest to the first
    frame's. The world frame itself stays defined only up to the board symmetry.
    """
    out, ref = dict(detections), None
    for name in [n for n in cameras.names if n in detections]:
        cands = symmetric_orderings(detections[name], board)
        if len(cands) == 1:
            continue
        i = cameras.index(name)
        rot_sfm = cameras.cam_from_world[i, :3, :3]
        sfm_from_world = [
            rot_sfm.T @ board_pose(c, board, cameras.intrinsics_of(i))[0][:3, :3] for c in cands
        ]
        if ref is None:
            ref = sfm_from_world[0]
            continue
        errs = [rotation_angle_deg(q @ ref.T) for q in sfm_from_world]
        out[name] = cands[int(np.argmin(errs))]
    return out
