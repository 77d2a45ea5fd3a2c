"""Camera files: our cameras.json, nerfstudio/instant-ngp transforms.json, COLMAP
models (via pycolmap) and IDR/NeuS cameras_sphere.npz.

Readers return a ``CameraSet`` named after the cameras file's own images;
``known_cameras_for_frames`` maps it onto our frames. The in-memory conversions
(pycolmap <-> CameraSet, dict -> CameraSet) are pure and tested on their own.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from pipeline.cameras import GL_FROM_CV, PIXEL_CENTRE_OFFSET, CameraSet, Intrinsics
from pipeline.errors import InputError, ReconstructionError
from pipeline.io.atomic import read_json, write_json

log = logging.getLogger(__name__)

TRANSFORMS_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")

# --- pycolmap <-> our cameras (pure) --------------------------------------------------------
def intrinsics_from_colmap(camera: pycolmap.Camera) -> Intrinsics:
    """Our OpenCV intrinsics from a COLMAP camera of a pinhole/radial/OpenCV model."""
    p = list(camera.params)
    model = camera.model_name
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], []
    elif model in ("SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], p[3:]
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        dist = p[4:]
    else:
        raise ValueError(f"camera model {model} has no OpenCV 5-coefficient equivalent")
    if model == "FULL_OPENCV":
        if any(abs(k) > 1e-12 for k in p[9:]):
            raise ValueError("FULL_OPENCV camera with k4..k6 != 0 (rational model) unsupported")
        dist = p[4:9]
    dist = list(dist) + [0.0] * (5 - len(dist))  # k1 k2 p1 p2 k3, k3 = 0 explicitly
    return Intrinsics(
        width=int(camera.width),
        height=int(camera.height),
        fx=float(fx),
        fy=float(fy),
        cx=float(cx) - PIXEL_CENTRE_OFFSET,
        cy=float(cy) - PIXEL_CENTRE_OFFSET,
        **{k: float(v) for k, v in zip(("k1", "k2", "p1", "p2", "k3"), dist, strict=True)},
    )


def colmap_camera(k: Intrinsics, camera_id: int) -> pycolmap.Camera:
    """A COLMAP camera (OPENCV, or FULL_OPENCV when k3 != 0) for our intrinsics."""
    model = "FULL_OPENCV" if k.k3 != 0 else "OPENCV"
    cam = pycolmap.Camera.create_from_model_name(camera_id, model, k.fx, k.width, k.height)
    params = [k.fx, k.fy, k.cx + PIXEL_CENTRE_OFFSET, k.cy + PIXEL_CENTRE_OFFSET]
    params += [k.k1, k.k2, k.p1, k.p2] + ([k.k3, 0.0, 0.0, 0.0] if model == "FULL_OPENCV" else [])
    cam.params = params
    return cam


def camera_set_from_reconstruction(
    rec: pycolmap.Reconstruction, names: Sequence[str] | None = None, source: str = "sfm"
) -> CameraSet:
    """Registered images of ``rec`` as a CameraSet, in the order of ``names``
    (default: all images sorted by name); the other names are ``unregistered``."""
    images = {im.name: im for im in rec.images.values()}
    names = sorted(images) if names is None else list(names)
    reg = [n for n in names if n in images and images[n].has_pose]
    if not reg:
        raise ReconstructionError("the COLMAP model has no registered image of these frames")
    cam_ids = [images[n].camera_id for n in reg]
    intr_of = {cid: intrinsics_from_colmap(rec.cameras[cid]) for cid in set(cam_ids)}
    intrinsics = [intr_of[cam_ids[0]]] if len(intr_of) == 1 else [intr_of[c] for c in cam_ids]
    cam_from_world = np.tile(np.eye(4), (len(reg), 1, 1))  # [N, 4, 4]
    for i, n in enumerate(reg):
        cam_from_world[i, :3, :] = images[n].cam_from_world().matrix()
    return CameraSet(
        intrinsics=intrinsics,
        names=reg,
        cam_from_world=cam_from_world,
        units="sfm",
        source=source,
        unregistered=[n for n in names if n not in set(reg)],
    )


def reconstruction_from_camera_set(cams: CameraSet) -> pycolmap.Reconstruction:
    """A points-free COLMAP model of the cameras (one COLMAP camera per distinct intrinsics)."""
    rec = pycolmap.Reconstruction()
    cam_id_of: dict[Intrinsics, int] = {}
    for i, name in enumerate(cams.names):
        k = cams.intrinsics_of(i)
        if k not in cam_id_of:
            cam_id_of[k] = len(cam_id_of) + 1
            rec.add_camera_with_trivial_rig(colmap_camera(k, cam_id_of[k]))
        image = pycolmap.Image(name=name, camera_id=cam_id_of[k], image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cams.cam_from_world[i, :3, :]))
    return rec


# --- known cameras (pure) ----------------------------------------------------------------------
def _match_known(known: CameraSet, frames: Sequence[Mapping]) -> list[int | None]:
    """Index into ``known`` for each frame: by file stem (source name, then our name);
    cameras named by bare indices ("0", "1", ...: npz files) by the frame's ``source_index``.
    Never by position or by numbers inside names: a wrong match would give wrong poses."""
    by_stem = {Path(n).stem: i for i, n in enumerate(known.names)}
    indexed = all(n.isdigit() and str(int(n)) == n for n in known.names)
    by_index = {int(n): i for i, n in enumerate(known.names)} if indexed else {}
    source_stems = [Path(f.get("source_name") or f["name"]).stem for f in frames]
    use_source = len(set(source_stems)) == len(frames)  # a video gives every frame one name
    out: list[int | None] = []
    for f, stem in zip(frames, source_stems, strict=True):
        i = by_stem.get(stem) if use_source else None
        if i is None:
            i = by_stem.get(Path(f["name"]).stem)
        if i is None and f.get("source_index") is not None:
            i = by_index.get(int(f["source_index"]))
        out.append(i)
    return out


def known_cameras_for_frames(
    known: CameraSet, frames: Sequence[Mapping], image_size: tuple[int, int], scale: float = 1.0
) -> CameraSet:
    """Known cameras renamed to our frames (manifest entries with ``name``,
    ``source_name``, ``source_index``) and their intrinsics scaled to our images.

    ``image_size`` (w, h) is the size of our frame images; ``scale`` the frames
    stage's resize factor, used when the known intrinsics carry no image size.
    Frames without a camera go to ``unregistered``.
    """
    idx = _match_known(known, frames)
    if sum(i is not None for i in idx) != len({i for i in idx if i is not None}):
        raise InputError(f"{known.source}: several frames match the same camera; rename frames")
    w, h = image_size
    names, poses, intrinsics = [], [], []
    for f, i in zip(frames, idx, strict=True):
        if i is None:
            continue
        k = known.intrinsics_of(i)
        factor = w / k.width if k.width else scale
        if abs(k.height * factor - h) > 1.0:
            raise InputError(
                f"{known.source}: cameras are for {k.width}x{k.height} images, "
                f"frame {f['name']} is {w}x{h} (not the same aspect ratio)"
            )
        if abs(factor - scale) > 0.01 * scale and not intrinsics:
            log.warning(
                "cameras for %dx%d images, frames %dx%d: intrinsics scaled by %.4f "
                "(frames manifest scale %.4f)", k.width, k.height, w, h, factor, scale,
            )  # fmt: skip
        intrinsics.append(replace(k.scaled(factor), width=w, height=h))
        names.append(f["name"])
        poses.append(known.cam_from_world[i])
    if not names:
        raise InputError(
            f"{known.source}: no camera matches any frame by file name "
            f"(cameras: {', '.join(known.names[:5])}...; frames: "
            f"{', '.join(f['name'] for f in frames[:5])}...)"
        )
    if len(set(intrinsics)) == 1:
        intrinsics = intrinsics[:1]
    return CameraSet(
        intrinsics=intrinsics,
        names=names,
        cam_from_world=np.array(poses),
        units=known.units,
        source=known.source,
        unregistered=[f["name"] for f, i in zip(frames, idx, strict=True) if i is None],
    )


# --- our schema --------------------------------------------------------------------------
def write_cameras_json(path: str | Path, cams: CameraSet) -> None:
    write_json(path, cams.to_dict())


# --- transforms.json (nerfstudio / instant-ngp) ------------------------------------------------
def write_transforms_json(path: str | Path, cams: CameraSet, image_prefix: str) -> None:
    write_json(path, cams.to_transforms_json(image_prefix))


def _intrinsics_from_fields(d: Mapping, image_size: tuple[int, int] | None, where: str):
    w, h = d.get("w"), d.get("h")
    if w is None or h is None:
        if image_size is None:
            raise InputError(f"{where}: no image size (w, h) and no images to take it from")
        w, h = image_size
    w, h = int(round(float(w))), int(round(float(h)))
    fx, fy = d.get("fl_x"), d.get("fl_y")
    if fx is None:
        if "camera_angle_x" not in d:
            raise InputError(f"{where}: neither fl_x nor camera_angle_x")
        fx = 0.5 * w / math.tan(0.5 * float(d["camera_angle_x"]))
    if fy is None:
        fy = 0.5 * h / math.tan(0.5 * float(d["camera_angle_y"])) if "camera_angle_y" in d else fx
    if float(d.get("k4", 0.0)) != 0.0:
        raise InputError(f"{where}: k4 != 0 is a fisheye model; only OPENCV is supported")
    return Intrinsics(
        width=w,
        height=h,
        fx=float(fx),
        fy=float(fy),
        cx=float(d.get("cx", w / 2)) - PIXEL_CENTRE_OFFSET,
        cy=float(d.get("cy", h / 2)) - PIXEL_CENTRE_OFFSET,
        **{k: float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")},
    )


def _cam_from_world_gl(c2w_gl, where: str) -> np.ndarray:
    m = np.eye(4)
    m[:3, :] = np.asarray(c2w_gl, dtype=float)[:3, :4]
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) <= 0:
        raise InputError(f"{where}: transform_matrix is not a rigid camera-to-world transform")
    return np.linalg.inv(m @ GL_FROM_CV)


def camera_set_from_transforms(
    d: Mapping, image_size: tuple[int, int] | None = None, source: str = "transforms.json"
) -> CameraSet:
    """Cameras of a transforms.json dict (camera-to-world, OpenGL axes). Intrinsics
    are global or per frame; instant-ngp files may give only ``camera_angle_x``.
    ``image_size`` (w, h) is used when the file has none. Names: file_path base names."""
    model = d.get("camera_model", "OPENCV")
    if model not in TRANSFORMS_MODELS:
        raise InputError(f"{source}: camera_model {model} unsupported (use {TRANSFORMS_MODELS})")
    frames = d.get("frames") or []
    if not frames:
        raise InputError(f"{source}: no frames")
    intrinsics, names, poses = [], [], []
    for i, f in enumerate(frames):
        where = f"{source}: frame {i} ({f.get('file_path')})"
        intrinsics.append(_intrinsics_from_fields({**d, **f}, image_size, where))
        names.append(Path(str(f["file_path"])).name)
        poses.append(_cam_from_world_gl(f["transform_matrix"], where))
    if len(set(intrinsics)) == 1:
        intrinsics = intrinsics[:1]
    return CameraSet(intrinsics=intrinsics, names=names, cam_from_world=np.array(poses),
                     units="sfm", source=source)  # fmt: skip


def read_transforms_json(path: str | Path, image_size: tuple[int, int] | None = None) -> CameraSet:
    return camera_set_from_transforms(read_json(path), image_size, source=f"transforms.json:{path}")


# --- COLMAP models ------------------------------------------------------------------------
def read_colmap_model(path: str | Path) -> CameraSet:
    """A COLMAP sparse model folder (cameras/images .bin or .txt); registered images only."""
    path = Path(path)
    if not any((path / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
        sub = sorted(p.name for p in path.iterdir() if p.is_dir()) if path.is_dir() else []
        raise InputError(
            f"{path}: no cameras.bin/cameras.txt"
            + (f" (model folders inside: {', '.join(sub)}: point at one)" if sub else "")
        )
    rec = pycolmap.Reconstruction(path)
    try:
        return camera_set_from_reconstruction(rec, source=f"colmap:{path}")
    except (ValueError, ReconstructionError) as err:
        raise InputError(f"{path}: {err.args[0]}") from None


def write_colmap_model(path: str | Path, cams: CameraSet) -> None:
    """Binary COLMAP model of the cameras (no points)."""
    Path(path).mkdir(parents=True, exist_ok=True)
    reconstruction_from_camera_set(cams).write(path)


# --- IDR / NeuS cameras_sphere.npz -----------------------------------------------------------
def decompose_projection(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3x4 ``P = s K [R | t]`` -> (K [3, 3] with fx, fy > 0, cam_from_world [4, 4]).

    RQ leaves signs free: flip K's columns to positive focals, and P as a whole
    (the same projective camera) when that leaves R a reflection.
    """
    k, r, c_h = cv2.decomposeProjectionMatrix(np.asarray(p, dtype=float)[:3, :4])[:3]
    k = k / k[2, 2]
    flip = np.diag(np.sign(np.diag(k)))
    k, r = k @ flip, flip @ r
    if np.linalg.det(r) < 0:
        r = -r
    center = c_h[:3, 0] / c_h[3, 0]
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = r
    cam_from_world[:3, 3] = -r @ center
    return k, cam_from_world


def camera_set_from_idr(
    arrays: Mapping[str, np.ndarray], image_size: tuple[int, int], source: str = "npz"
) -> CameraSet:
    """Cameras of an IDR/NeuS ``cameras_sphere.npz`` (``world_mat_i = K [R | t]``).

    Poses stay in the file's world units (``scale_mat_i``, the unit-sphere
    normalisation, is not applied). Names are the indices ``"0"``, ``"1"``, ...
    The sphere centre must lie in front of every camera (checks the signs).
    """
    ids = sorted(int(m.group(1)) for k in arrays if (m := re.fullmatch(r"world_mat_(\d+)", k)))
    if not ids:
        raise InputError(f"{source}: no world_mat_i arrays")
    intrinsics, poses = [], []
    for i in ids:
        k, cam_from_world = decompose_projection(arrays[f"world_mat_{i}"])
        if abs(k[0, 1]) > 1e-3 * k[0, 0]:
            log.warning("%s: camera %d has skew %.3g px, dropped", source, i, k[0, 1])
        scale_mat = arrays.get(f"scale_mat_{i}")
        if scale_mat is not None and (cam_from_world[:3, :] @ scale_mat[:, 3])[2] <= 0:
            raise InputError(f"{source}: the object sphere is behind camera {i}")
        intrinsics.append([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
        poses.append(cam_from_world)
    fxy_cxy = np.array(intrinsics)  # [N, 4]
    # One camera stored per image comes back with float32 noise: share it then.
    if np.all(np.abs(fxy_cxy - fxy_cxy.mean(0)) <= 1e-5 * fxy_cxy[:, :1]):
        fxy_cxy = fxy_cxy.mean(0, keepdims=True)
    intrinsics = [Intrinsics(*image_size, *map(float, row)) for row in fxy_cxy]
    return CameraSet(intrinsics=intrinsics, names=[str(i) for i in ids],
                     cam_from_world=np.array(poses), units="sfm", source=source)  # fmt: skip


def read_cameras_npz(path: str | Path, image_size: tuple[int, int]) -> CameraSet:
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return camera_set_from_idr(arrays, image_size, source=f"idr_npz:{path} (world units of file)")


# --- any of the above --------------------------------------------------------------------
def read_known_cameras(path: str | Path, image_size: tuple[int, int]) -> CameraSet:
    """transforms.json, a COLMAP model folder or a cameras npz, by what ``path`` is.
    ``image_size`` (w, h): size of the images the file describes, when it has none."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"known cameras {path} not found (videos.<id>.cameras)")
    if path.is_dir():
        return read_colmap_model(path)
    if path.suffix == ".json":
        return read_transforms_json(path, image_size)
    if path.suffix == ".npz":
        return read_cameras_npz(path, image_size)
    raise InputError(
        f"{path}: unknown cameras format (use a transforms.json, a COLMAP model folder "
        "or an IDR/NeuS cameras_sphere.npz)"
    )
