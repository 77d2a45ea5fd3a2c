"""A hand-held phone path: an orbit (by default a little over one turn) with wandering
height, distance and shake.

The path is a smooth function of time, so motion blur can sample poses inside a
frame's shutter interval and the ground-truth pose is the one at the frame time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import look_at_cam_from_world, make_transform, rotation_from_axis_angle

ORBIT_DEG = 380.0  # default: a little over a full turn, the path closes and overlaps itself
LOOK_JITTER_PER_M = 3.0  # look-at target shake, in units of jitter_m
ROLL_DEG_PER_M = 500.0  # camera roll shake: 2 deg at the default jitter of 4 mm


class SmoothNoise:
    """Sum of a few random sinusoids: smooth, zero-mean, |value| <= amplitude per dim."""

    def __init__(self, rng: np.random.Generator, dims: int, freq_hz=(0.15, 1.2), terms: int = 4):
        self.freq = rng.uniform(*freq_hz, (terms, dims))
        self.phase = rng.uniform(0, 2 * np.pi, (terms, dims))
        w = rng.uniform(0.5, 1.0, (terms, dims))
        self.weight = w / w.sum(0)

    def __call__(self, t: np.ndarray) -> np.ndarray:  # [N] -> [N, dims]
        t = np.asarray(t, float)[..., None, None]
        return (self.weight * np.sin(2 * np.pi * self.freq * t + self.phase)).sum(-2)


@dataclass
class OrbitPath:
    """``world_from_cam(t)`` of one video; all randomness drawn at construction."""

    center: np.ndarray  # [3] orbit centre (world)
    duration_s: float
    elevation_deg: tuple[float, float]
    radius_m: tuple[float, float]
    jitter_m: float
    rng: np.random.Generator
    orbit_deg: float = ORBIT_DEG

    def __post_init__(self) -> None:
        r = self.rng
        self.azimuth0 = r.uniform(0, 2 * np.pi)
        self.direction = 1.0 if r.random() < 0.5 else -1.0
        self.speed_wobble = (r.uniform(0.02, 0.05), r.integers(1, 4))  # varying orbit speed
        self.elev_phase, self.elev_cycles = r.uniform(0, 2 * np.pi), r.uniform(1.3, 2.2)
        self.rad_phase, self.rad_cycles = r.uniform(0, 2 * np.pi), r.uniform(1.5, 3.0)
        self.shake = SmoothNoise(r, 3)
        self.look = SmoothNoise(r, 3)
        self.roll = SmoothNoise(r, 1)

    def _progress(self, t: np.ndarray) -> np.ndarray:
        """0 -> 1 over the video, monotone, with a gentle speed variation."""
        s = np.asarray(t, float) / self.duration_s
        amp, k = self.speed_wobble
        return s + amp / (2 * np.pi * k) * np.sin(2 * np.pi * k * s)  # derivative > 0

    def eye(self, t: np.ndarray) -> np.ndarray:  # [N, 3]
        s = self._progress(t)
        az = self.azimuth0 + self.direction * np.radians(self.orbit_deg) * s
        e0, e1 = np.radians(self.elevation_deg)
        elev = (e0 + e1) / 2 + 0.97 * (e1 - e0) / 2 * np.sin(
            2 * np.pi * self.elev_cycles * s + self.elev_phase
        )
        r0, r1 = self.radius_m
        rad = (r0 + r1) / 2 + 0.97 * (r1 - r0) / 2 * np.sin(
            2 * np.pi * self.rad_cycles * s + self.rad_phase
        )
        offset = np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)], -1)
        return self.center + rad[:, None] * offset + self.jitter_m * self.shake(t)

    def cam_from_world(self, t) -> np.ndarray:  # [N, 4, 4]
        t = np.atleast_1d(np.asarray(t, float))
        eyes = self.eye(t)
        targets = self.center + LOOK_JITTER_PER_M * self.jitter_m * self.look(t)
        rolls = np.radians(ROLL_DEG_PER_M * self.jitter_m) * self.roll(t)[:, 0]
        out = []
        for e, g, roll in zip(eyes, targets, rolls, strict=True):
            c = look_at_cam_from_world(e, g)
            out.append(make_transform(rotation_from_axis_angle([0, 0, 1], roll), np.zeros(3)) @ c)
        return np.array(out)

    def world_from_cam(self, t) -> np.ndarray:  # [N, 4, 4]
        return np.linalg.inv(self.cam_from_world(t))
