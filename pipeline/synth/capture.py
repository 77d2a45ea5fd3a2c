"""Plan and render a synthetic casual capture: one video per object placement.

Pure library: meshes and parameters in, poses and frames out (pipeline.io.capture
writes the videos, masks and ground_truth.json). Everything is drawn from
``SynthParams.seed``; video k uses the generator ``default_rng([seed, k])`` (its draws
for the newer knobs come after the older ones, so their defaults keep older captures)
and ``default_rng([seed, k, 23])`` for its props. What is not rendered faithfully:
:mod:`pipeline.synth`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.cameras import Intrinsics
from pipeline.errors import ParamsError
from pipeline.geometry import transform_points
from pipeline.params import BoardParams, SynthParams
from pipeline.render.texels import to_uint8
from pipeline.synth.aim import hide_board
from pipeline.synth.light import Lighting
from pipeline.synth.props import place_props
from pipeline.synth.render import Renderer, RenderResult
from pipeline.synth.scene import TexturedMesh, place_object, scene_center
from pipeline.synth.trajectory import OrbitPath, SmoothNoise

BLUR_SAMPLES = 5  # sub-renders averaged over the shutter when motion_blur > 0
FIT_MARGIN_PX = 8  # the object stays at least this far inside every frame


@dataclass
class VideoPlan:
    video_id: str
    placement: str
    world_from_object: np.ndarray  # [4, 4]
    times_s: np.ndarray  # [N] frame times, index / fps
    world_from_cam: np.ndarray  # [N, 4, 4] pose at each frame time (centre of the shutter)
    path: OrbitPath
    exposure: SmoothNoise  # gain(t) = 1 + exposure_jitter * exposure(t)
    exposure_jitter: float
    lighting: Lighting
    white_balance: np.ndarray  # [N, 3] per-channel gain of each frame (ones: no drift)
    props: list[TexturedMesh]  # distractors in world coordinates

    def gain(self, i: int) -> float:
        """Multiplicative exposure of frame i (1 without exposure_jitter)."""
        return 1.0 + self.exposure_jitter * float(self.exposure(self.times_s[i : i + 1])[0, 0])


def white_balance(drift: float, times_s: np.ndarray, noise: SmoothNoise) -> np.ndarray:
    """[N, 3] gains (1 + d w, 1, 1 - d w): w a smooth drift scaled to reach +-1."""
    w = noise(times_s)[:, 0]
    w = w / max(float(np.abs(w).max()), 1e-12)
    return np.stack([1 + drift * w, np.ones_like(w), 1 - drift * w], -1)


@dataclass
class CapturePlan:
    intrinsics: Intrinsics
    board: BoardParams
    mesh: TexturedMesh  # object frame
    videos: list[VideoPlan]


def synth_intrinsics(synth: SynthParams) -> Intrinsics:
    """Square pixels, principal point at the image centre (pixel-centre convention)."""
    f = synth.width_px / 2 / np.tan(np.radians(synth.hfov_deg) / 2)
    return Intrinsics(
        synth.width_px, synth.height_px, f, f, (synth.width_px - 1) / 2,
        (synth.height_px - 1) / 2, k1=synth.k1, k2=synth.k2,
    )  # fmt: skip


def n_frames(synth: SynthParams) -> int:
    return max(2, int(round(synth.fps * synth.duration_s)))


def _fit_object(path_cfw, verts_world, intr: Intrinsics, center: np.ndarray) -> np.ndarray:
    """Move each camera back along its line to the orbit centre until the whole object
    projects inside the image (a hand-held user would step back the same way)."""
    out = path_cfw.copy()
    lim = np.array([intr.width - 1 - FIT_MARGIN_PX, intr.height - 1 - FIT_MARGIN_PX])
    for i, cfw in enumerate(path_cfw):
        wfc = np.linalg.inv(cfw)
        for _ in range(40):
            z = transform_points(cfw, verts_world)[:, 2]
            rvec, _ = cv2.Rodrigues(cfw[:3, :3])
            uv, _ = cv2.projectPoints(verts_world, rvec, cfw[:3, 3], intr.K, intr.dist)
            uv = uv.reshape(-1, 2)
            if z.min() > 0.05 and np.all(uv >= FIT_MARGIN_PX) and np.all(uv <= lim):
                break
            wfc[:3, 3] = center + 1.05 * (wfc[:3, 3] - center)
            cfw = np.linalg.inv(wfc)
        out[i] = cfw
    return out


def plan_capture(
    synth: SynthParams,
    board: BoardParams,
    mesh: TexturedMesh,
    video_ids: list[str] | None = None,
) -> CapturePlan:
    """Placements, object poses and camera paths of every video (``mesh`` in object frame)."""
    ids = video_ids or list(synth.placements)
    if len(ids) != len(synth.placements) or len(set(ids)) != len(ids):
        raise ParamsError(
            f"video ids {ids} must be distinct, one per placement {list(synth.placements)}"
        )
    intr = synth_intrinsics(synth)
    n = n_frames(synth)
    times = np.arange(n) / synth.fps
    videos = []
    for k, (vid, placement) in enumerate(zip(ids, synth.placements, strict=True)):
        rng = np.random.default_rng([synth.seed, k])
        world_from_object = place_object(mesh, placement, board, rng, synth.object_xy_m)
        placed = mesh.transformed(world_from_object)
        center = scene_center(board, placed)
        path = OrbitPath(center, n / synth.fps, synth.elevation_deg, synth.radius_m,
                         synth.jitter_m, rng, synth.orbit_deg)  # fmt: skip
        cfw = _fit_object(path.cam_from_world(times), placed.vertices, intr, center)
        cfw = hide_board(cfw, intr, board, placed.vertices, synth.board_visible_frac,
                         FIT_MARGIN_PX)  # fmt: skip
        exposure = SmoothNoise(rng, 1)
        lighting = Lighting.make(synth.light, synth.light_azimuth_deg + k * synth.light_turn_deg,
                                 synth.gloss)  # fmt: skip
        wb = white_balance(synth.white_balance_drift, times, SmoothNoise(rng, 1))
        props = place_props(synth.distractors, board, placed,
                            np.random.default_rng([synth.seed, k, 23]))  # fmt: skip
        videos.append(VideoPlan(vid, placement, world_from_object, times, np.linalg.inv(cfw),
                                path, exposure, synth.exposure_jitter, lighting, wb,
                                props))  # fmt: skip
    return CapturePlan(intr, board, mesh, videos)


def _shutter_poses(video: VideoPlan, i: int, synth: SynthParams) -> list[np.ndarray]:
    """cam_from_world of the sub-renders of frame i; the middle one is the GT pose."""
    if synth.motion_blur <= 0:
        return [np.linalg.inv(video.world_from_cam[i])]
    t = video.times_s[i]
    offsets = (np.arange(BLUR_SAMPLES) / (BLUR_SAMPLES - 1) - 0.5) * synth.motion_blur / synth.fps
    poses = video.path.cam_from_world(t + offsets)
    # keep the step-back of _fit_object: shift every sub-pose by the frame's correction
    fix = np.linalg.inv(video.world_from_cam[i]) @ np.linalg.inv(poses[BLUR_SAMPLES // 2])
    return [fix @ p for p in poses]


def render_video(
    plan: CapturePlan, video: VideoPlan, synth: SynthParams, depth: bool = False
) -> Iterator[tuple[int, RenderResult]]:
    """Frames of one video in order: (index, RenderResult; depth only when asked)."""
    renderer = Renderer(plan.intrinsics, plan.board, plan.mesh.transformed(video.world_from_object),
                        table_seed=synth.seed, supersample=synth.supersample,
                        lighting=video.lighting, props=video.props, table=synth.table)  # fmt: skip
    drift = synth.white_balance_drift > 0
    for i in range(len(video.times_s)):
        poses = _shutter_poses(video, i, synth)
        mid = len(poses) // 2
        acc = None
        for k, cfw in enumerate(poses):
            rgb, m, d = renderer.render_linear(cfw, depth=depth and k == mid)
            acc = rgb if acc is None else acc + rgb
            if k == mid:
                mask, frame_depth = m, d
        gain = video.gain(i) / len(poses)
        if drift:  # per channel; without drift the scalar keeps older captures' bytes
            gain = (gain * video.white_balance[i]).astype(np.float32)
        yield i, RenderResult(to_uint8(acc * gain), mask, frame_depth)
