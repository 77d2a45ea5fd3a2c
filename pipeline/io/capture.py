"""Write a synthetic capture to disk and read its ground truth back.

Layout of ``out_dir``::

    <video_id>.mp4                      one video per placement (rotation tag:
                                        synth.rotate_metadata_deg; GT of the upright frames)
    masks/<video_id>/frame_%06d.png     exact object masks, 0/255, index = video frame
    object/object.obj (+ .mtl, .png)    the object mesh in the object frame (metres)
    ground_truth.json                   schema ``neuralmeshing.ground_truth/1``

World = board frame (origin at the first inner corner, z up, metres).
``world_point = world_from_object @ object_point`` for points of object/object.obj;
``object_point = object_from_mesh @ source_mesh_point`` for the source mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.cameras import CameraSet, Intrinsics
from pipeline.errors import InputError
from pipeline.io.atomic import atomic_dir, read_json, write_json
from pipeline.io.mesh import read_obj, write_obj
from pipeline.io.video_write import VideoSink
from pipeline.params import BoardParams, SynthParams
from pipeline.synth.capture import n_frames, plan_capture, render_video
from pipeline.synth.scene import PROCEDURAL, TexturedMesh, object_from_mesh_transform

SCHEMA = "neuralmeshing.ground_truth/1"
MESH_FILE = "object/object.obj"


def mask_name(index: int) -> str:
    return f"frame_{index:06d}.png"


def load_object(synth: SynthParams) -> tuple[TexturedMesh, np.ndarray]:
    """The object in its own frame (base at z = 0 on the z axis) and object_from_mesh."""
    if synth.object.startswith("procedural:"):
        if synth.object not in PROCEDURAL:
            raise InputError(
                f"unknown object {synth.object!r}: use {', '.join(PROCEDURAL)} or an .obj path"
            )
        source = PROCEDURAL[synth.object](seed=synth.seed)
    else:
        source = read_obj(synth.object)
    object_from_mesh = object_from_mesh_transform(source.vertices, synth.object_scale,
                                                  synth.object_up)  # fmt: skip
    return source.transformed(object_from_mesh), object_from_mesh


def write_capture(
    synth: SynthParams,
    board: BoardParams,
    out_dir: Path,
    video_ids: list[str] | None = None,
    progress: bool = True,
) -> Path:
    """Render every placement to ``out_dir`` (replaced as a whole); -> ground_truth.json."""
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / "ground_truth.json").exists():
        raise InputError(
            f"{out_dir} exists and is not a synthetic capture: choose an empty or new folder"
        )
    mesh, object_from_mesh = load_object(synth)
    plan = plan_capture(synth, board, mesh, video_ids)
    intr = plan.intrinsics
    videos = {}
    with atomic_dir(out_dir) as tmp:
        write_obj(mesh, tmp / MESH_FILE)
        for video in plan.videos:
            vid = video.video_id
            (tmp / "masks" / vid).mkdir(parents=True)
            sink = VideoSink(tmp / f"{vid}.mp4", synth.video_codec, synth.fps,
                             (intr.width, intr.height), synth.rotate_metadata_deg,
                             synth.bitrate_kbps)  # fmt: skip
            frames = tqdm(render_video(plan, video, synth), total=n_frames(synth),
                          desc=f"synth {vid}", unit="frame", disable=not progress)  # fmt: skip
            try:
                for i, res in frames:
                    sink.write(res.rgb)
                    cv2.imwrite(str(tmp / "masks" / vid / mask_name(i)),
                                res.mask.astype(np.uint8) * 255)  # fmt: skip
            finally:
                sink.close()
            sink.finish()
            videos[vid] = {
                "file": f"{vid}.mp4",
                "placement": video.placement,
                "fps": synth.fps,
                "world_from_object": video.world_from_object,
                "masks": f"masks/{vid}",
                "frames": [
                    {
                        "index": i,
                        "time_s": float(t),
                        "world_from_cam": video.world_from_cam[i],
                        "exposure_gain": video.gain(i),
                        "white_balance": video.white_balance[i],
                    }
                    for i, t in enumerate(video.times_s)
                ],
            }
        write_json(tmp / "ground_truth.json", {
            "schema": SCHEMA,
            "intrinsics": intr.to_dict(),
            "board": board.model_dump(),
            "object": {"mesh": MESH_FILE, "source": synth.object, "scale": synth.object_scale,
                       "up": synth.object_up, "object_from_mesh": object_from_mesh},
            "videos": videos,
            "synth": synth.model_dump(mode="json"),
        })  # fmt: skip
    return out_dir / "ground_truth.json"


@dataclass
class VideoGT:
    video_id: str
    file: Path  # absolute
    placement: str
    fps: float
    world_from_object: np.ndarray  # [4, 4]
    masks_dir: Path
    frame_index: np.ndarray  # [N] int
    times_s: np.ndarray  # [N]
    world_from_cam: np.ndarray  # [N, 4, 4]
    exposure_gain: np.ndarray  # [N] multiplicative exposure of each frame (1: none)
    white_balance: np.ndarray  # [N, 3] per-channel gain of each frame (ones: no drift)

    @property
    def cam_from_world(self) -> np.ndarray:  # [N, 4, 4]
        return np.linalg.inv(self.world_from_cam)

    def mask(self, index: int) -> np.ndarray:
        """bool [H, W] object mask of video frame ``index``."""
        img = cv2.imread(str(self.masks_dir / mask_name(index)), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"mask {self.masks_dir / mask_name(index)} missing")
        return img > 127


@dataclass
class GroundTruth:
    path: Path
    intrinsics: Intrinsics
    board: BoardParams
    mesh_path: Path  # absolute; the object in the object frame, metres
    object_source: str
    object_scale: float
    object_from_mesh: np.ndarray  # [4, 4]
    videos: dict[str, VideoGT]
    synth: SynthParams

    def camera_set(self, video_id: str) -> CameraSet:
        """GT cameras of a video in metres; frames named like the masks."""
        v = self.videos[video_id]
        return CameraSet([self.intrinsics], [mask_name(int(i)) for i in v.frame_index],
                         v.cam_from_world, units="m", source="synthetic ground truth")  # fmt: skip

    def object_mesh(self, video_id: str | None = None) -> TexturedMesh:
        """The GT mesh, in the object frame or (given a video) placed in the world."""
        mesh = read_obj(self.mesh_path)
        return (
            mesh if video_id is None else mesh.transformed(self.videos[video_id].world_from_object)
        )


def read_ground_truth(path: str | Path) -> GroundTruth:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"ground truth {path} not found: run `neuralmeshing synth` first")
    d = read_json(path)
    if d.get("schema") != SCHEMA:
        raise InputError(f"{path}: schema {d.get('schema')!r}, expected {SCHEMA!r}")
    root = path.parent
    videos = {}
    for vid, v in d["videos"].items():
        frames = v["frames"]
        videos[vid] = VideoGT(
            vid, root / v["file"], v["placement"], float(v["fps"]),
            np.array(v["world_from_object"], float), root / v["masks"],
            np.array([f["index"] for f in frames], int),
            np.array([f["time_s"] for f in frames], float),
            np.array([f["world_from_cam"] for f in frames], float).reshape(-1, 4, 4),
            np.array([f.get("exposure_gain", 1.0) for f in frames], float),
            np.array([f.get("white_balance", [1.0] * 3) for f in frames], float).reshape(-1, 3),
        )  # fmt: skip
    obj = d["object"]
    return GroundTruth(
        path, Intrinsics.from_dict(d["intrinsics"]), BoardParams.model_validate(d["board"]),
        root / obj["mesh"], obj["source"], float(obj["scale"]),
        np.array(obj["object_from_mesh"], float), videos, SynthParams.model_validate(d["synth"]),
    )  # fmt: skip
