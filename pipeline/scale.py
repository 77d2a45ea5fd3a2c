"""Fan-in stage `scale`: the per-video metric scales side by side, and the reference video.

Every video's marker stage already brought its cameras (and so its field and partial mesh)
into metres in its own board frame; this module checks that each one really is metric,
picks the reference video (whose board frame is the output frame) and combines the scale
uncertainties. Whether the videos *agree* can only be measured once their meshes are
registered: `pipeline.register` reports ``scale_ratio`` against the sigma computed here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import InputError, ParamsError


@dataclass(frozen=True)
class VideoScale:
    video: str
    scaled: bool
    scale: float | None  # metres per SfM unit
    scale_rel_sigma: float | None  # sigma / scale
    scale_source: str = "board"  # board | cameras | none
    board_frame: bool = True  # its world is a board frame (z up, table z = 0)


@dataclass(frozen=True)
class FusedScale:
    reference: str
    videos: dict[str, VideoScale]  # in params order
    # Inverse-variance combination of the per-video relative sigmas: the joint mesh is fitted
    # to all videos at once, so its scale error is about a weighted mean of theirs.
    fused_rel_sigma: float
    max_rel_sigma: float  # the conservative bound: the worst video

    @property
    def scaled(self) -> bool:
        return self.videos[self.reference].scaled

    @property
    def scale_source(self) -> str:
        return self.videos[self.reference].scale_source

    @property
    def board_frame(self) -> bool:
        return self.videos[self.reference].board_frame

    def to_dict(self) -> dict:
        return {
            "reference": self.reference,
            "scaled": self.scaled,
            "units": "m" if self.scaled else "sfm",
            "scale_source": self.scale_source,
            "board_frame": self.board_frame,
            "videos": {
                v: {"scale": s.scale, "scale_rel_sigma": s.scale_rel_sigma, "scaled": s.scaled,
                    "scale_source": s.scale_source, "board_frame": s.board_frame}
                for v, s in self.videos.items()
            },
            "fused_rel_sigma": self.fused_rel_sigma,
            "max_rel_sigma": self.max_rel_sigma,
        }


def video_scale(video: str, marker: dict) -> VideoScale:
    """One video's scale from its marker result (data/markers/<v>.json, as a dict)."""
    try:
        scaled = bool(marker["scaled"])
        scale = marker.get("scale")
        rel = marker.get("scale_rel_sigma")
    except (KeyError, TypeError):
        raise InputError(f"marker result of video {video!r} has no 'scaled' flag: rerun the "
                         "marker stage") from None  # fmt: skip
    # files written before scale_source existed: scaled meant a board
    source = marker.get("scale_source") or ("board" if scaled else "none")
    board_frame = bool(marker.get("board_frame", scaled and source == "board"))
    return VideoScale(video, scaled, None if scale is None else float(scale),
                      None if rel is None else float(rel), source, board_frame)  # fmt: skip


def fuse_scales(markers: dict[str, dict], videos: list[str], reference: str | None) -> FusedScale:
    """Per-video scales of ``videos`` (params order), the reference, the fused sigma.

    Every video metric (by a board or metric cameras): the output is in metres. None of
    them metric (no board, ``marker.required: false``): the output is in the reference
    video's SfM units, ``scaled`` false. Some metric, some not: an error naming the
    unscaled ones (a metric mesh cannot take in a mesh of unknown scale).
    """
    if not videos:
        raise ParamsError("no videos listed in params `videos`")
    ref = videos[0] if reference is None else reference
    if ref not in videos:
        raise ParamsError(f"scale.reference {ref!r} is not one of the videos "
                          f"({', '.join(videos)})")  # fmt: skip
    missing = [v for v in videos if v not in markers]
    if missing:
        raise InputError(f"no marker result for video(s) {', '.join(missing)}: run the marker "
                         "stage for every video in params `videos`")  # fmt: skip
    scales = {v: video_scale(v, markers[v]) for v in videos}
    unscaled = [v for v, s in scales.items() if not s.scaled or s.scale is None]
    if len(unscaled) == len(videos):
        # nothing metric: SfM units, whose scale has no sigma of its own (register measures
        # the other videos' relative scale)
        return FusedScale(ref, scales, 0.0, 0.0)
    if unscaled:
        reasons = "; ".join(f"{v}: {markers[v].get('reason') or 'board not found'}"
                            for v in unscaled)  # fmt: skip
        raise InputError(
            f"video(s) {', '.join(unscaled)} have no metric scale ({reasons}) while "
            f"{', '.join(v for v in videos if v not in unscaled)} have one: the videos can only "
            "be merged at one kind of scale. Recapture with the board in view, check "
            "marker.board matches the printed board, give metric cameras "
            "(videos.<id>.cameras_unit_m), or leave the unscaled video(s) out"
        )
    rel = np.array([s.scale_rel_sigma or 0.0 for s in scales.values()], float)
    if np.any(rel <= 0):
        # No sigma (e.g. bootstrap off and no systematic term): nothing to combine.
        fused = 0.0
    else:
        fused = float(1.0 / np.sqrt(np.sum(1.0 / rel**2)))
    return FusedScale(ref, scales, fused, float(rel.max()))


def combined_rel_sigma(a: VideoScale, b: VideoScale) -> float:
    """Relative sigma of the ratio of two independent scales (quadrature sum)."""
    return float(np.hypot(a.scale_rel_sigma or 0.0, b.scale_rel_sigma or 0.0))
