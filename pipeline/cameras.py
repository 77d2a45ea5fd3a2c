"""Cameras of one video: OpenCV intrinsics (9 parameters) and per-frame poses.

Poses are ``cam_from_world`` 4x4 with OpenCV camera axes (x right, y down,
z forward). The world is whatever the cameras came in (SfM units until the
marker stage gives ``world_from_sfm``); ``CameraSet.units`` says which.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.geometry import cam_from_ref, camera_centers

# COLMAP, nerfstudio and instant-ngp put the centre of pixel (0, 0) at (0.5, 0.5);
# our Intrinsics use OpenCV's convention (pixel centres at integers).
PIXEL_CENTRE_OFFSET = 0.5

# OpenGL (x right, y up, z backward) <-> OpenCV camera axes.
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """The OpenCV camera model: fx, fy, cx, cy, k1, k2, p1, p2, k3 (paper's 9 params)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """OpenCV distortion vector [k1, k2, p1, p2, k3]."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention)."""
        return replace(
            self,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )

    def to_dict(self) -> dict:
        return {"model": "OPENCV", **{k: getattr(self, k) for k in self.__dataclass_fields__}}

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        d = dict(d)
        d.pop("model", None)
        return cls(width=int(d.pop("width")), height=int(d.pop("height")), **d)


@dataclass
class CameraSet:
    """All registered frames of one video."""

    intrinsics: list[Intrinsics]  # one shared (len 1) or one per frame
    names: list[str]  # frame file names, video order
    cam_from_world: np.ndarray  # [N, 4, 4]
    units: str = "sfm"  # "sfm" (arbitrary scale) or "m"
    source: str = ""
    unregistered: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.cam_from_world = np.asarray(self.cam_from_world, dtype=float).reshape(-1, 4, 4)
        if len(self.names) != len(self.cam_from_world):
            raise ValueError("one pose per frame name")
        if len(self.intrinsics) not in (1, len(self.names)):
            raise ValueError("intrinsics: one shared, or one per frame")

    def __len__(self) -> int:
        return len(self.names)

    def intrinsics_of(self, i: int) -> Intrinsics:
        return self.intrinsics[0 if len(self.intrinsics) == 1 else i]

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def world_from_cam(self) -> np.ndarray:  # [N, 4, 4]
        return np.linalg.inv(self.cam_from_world)

    @property
    def centers(self) -> np.ndarray:  # [N, 3]
        return camera_centers(self.cam_from_world)

    def transformed(self, new_from_world: np.ndarray, units: str | None = None) -> CameraSet:
        """The same cameras in another world frame given a similarity ``new_from_world``.

        Camera frames stay metric-consistent with the new world: translations are
        scaled with it, so depths come out in the new units.
        """
        return replace(self, cam_from_world=cam_from_ref(self.cam_from_world, new_from_world),
                       units=units or self.units)

    def subset(self, names: list[str]) -> CameraSet:
        idx = [self.index(n) for n in names]
        intr = self.intrinsics if len(self.intrinsics) == 1 else [self.intrinsics[i] for i in idx]
        return replace(
            self, intrinsics=intr, names=list(names), cam_from_world=self.cam_from_world[idx]
        )

    # --- our JSON schema (pipeline.io.cameras writes it to disk) -----------------
    def to_dict(self) -> dict:
        return {
            "schema": "neuralmeshing.cameras/1",
            "source": self.source,
            "units": self.units,
            "intrinsics": [k.to_dict() for k in self.intrinsics],
            "frames": [
                {
                    "name": n,
                    "intrinsics_index": 0 if len(self.intrinsics) == 1 else i,
                    "cam_from_world": self.cam_from_world[i].tolist(),
                }
                for i, n in enumerate(self.names)
            ],
            "unregistered": list(self.unregistered),
        }

    @classmethod
    def from_dict(cls, d: dict) -> CameraSet:
        intr = [Intrinsics.from_dict(k) for k in d["intrinsics"]]
        frames = d["frames"]
        if len(intr) > 1:
            intr = [intr[f["intrinsics_index"]] for f in frames]
        return cls(
            intrinsics=intr,
            names=[f["name"] for f in frames],
            cam_from_world=np.array([f["cam_from_world"] for f in frames]),
            units=d.get("units", "sfm"),
            source=d.get("source", ""),
            unregistered=list(d.get("unregistered", [])),
        )

    def to_transforms_json(self, image_prefix: str) -> dict:
        """nerfstudio / instant-ngp ``transforms.json``: camera-to-world, OpenGL axes.

        Those tools (like COLMAP) put pixel centres at +0.5, so the principal point
        is written half a pixel larger than ours (OpenCV: centres at integers)."""
        k = self.intrinsics[0]
        per_frame = len(self.intrinsics) > 1

        def intr_fields(ki: Intrinsics) -> dict:
            return {
                "fl_x": ki.fx, "fl_y": ki.fy,
                "cx": ki.cx + PIXEL_CENTRE_OFFSET, "cy": ki.cy + PIXEL_CENTRE_OFFSET,
                "w": ki.width, "h": ki.height,
                "k1": ki.k1, "k2": ki.k2, "p1": ki.p1, "p2": ki.p2, "k3": ki.k3,
            }  # fmt: skip

        frames = []
        for i, name in enumerate(self.names):
            frame = {
                "file_path": f"{image_prefix}{name}",
                "transform_matrix": (self.world_from_cam[i] @ GL_FROM_CV).tolist(),
            }
            if per_frame:
                frame.update(intr_fields(self.intrinsics[i]))
            frames.append(frame)
        out = {"camera_model": "OPENCV", **intr_fields(k), "frames": frames}
        out["camera_angle_x"] = float(2 * np.arctan(k.width / (2 * k.fx)))
        return out
