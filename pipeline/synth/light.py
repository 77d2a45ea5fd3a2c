"""Lights of the synthetic scene: directional lights plus ambient, optional cast shadows
(shadow rays against the object and the props) and a Blinn-Phong highlight on the object.

``soft`` is the one light every capture had before the other kinds existed (no cast
shadows): its numbers stay those of ``LIGHT_DIR``, ``AMBIENT`` and ``DIFFUSE``.
Shading is a multiplier on the albedo (``ambient + sum_k I_k max(0, n . L_k) visible_k``)
plus a white specular term on the object only (table and paper stay matte).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.geometry import rotation_from_axis_angle

LIGHT_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])  # to the light
AMBIENT, DIFFUSE = 0.35, 0.65
LIGHT_AZIMUTH_DEG = float(np.degrees(np.arctan2(LIGHT_DIR[1], LIGHT_DIR[0])))
SHININESS = 20.0  # Blinn-Phong exponent: a broad sheen, like a varnished carton
SHADOW_EPS_M = 1e-6  # shadow rays start this far off the surface: no self-hit

# kind -> ambient, [(azimuth offset deg, elevation deg, intensity)], cast shadows
KINDS = {
    "hard": (0.22, [(0.0, 45.0, 0.8)], True),
    "two": (0.2, [(0.0, 50.0, 0.5), (140.0, 35.0, 0.32)], True),
}


def _direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


@dataclass(frozen=True)
class Lighting:
    ambient: float
    directions: np.ndarray  # [K, 3] unit vectors towards the lights
    intensities: np.ndarray  # [K]
    shadows: bool = False
    gloss: float = 0.0
    shininess: float = SHININESS

    @classmethod
    def make(cls, kind: str = "soft", azimuth_deg: float = 0.0, gloss: float = 0.0) -> Lighting:
        """``azimuth_deg``: turn about the vertical from each kind's default direction."""
        if kind == "soft":
            d = LIGHT_DIR if azimuth_deg == 0 else rotation_from_axis_angle(
                [0, 0, 1], np.radians(azimuth_deg)) @ LIGHT_DIR  # fmt: skip
            return cls(AMBIENT, d[None], np.array([DIFFUSE]), False, gloss)
        ambient, lights, shadows = KINDS[kind]
        dirs = [_direction(LIGHT_AZIMUTH_DEG + azimuth_deg + a, e) for a, e, _ in lights]
        return cls(ambient, np.array(dirs), np.array([i for *_, i in lights]), shadows, gloss)

    @property
    def simple(self) -> bool:
        """Per-triangle shading is exact (no shadows, no view-dependent term)."""
        return not self.shadows and self.gloss == 0

    @property
    def plane_shade(self) -> np.float64:
        """Shade of a lit, unshadowed point of the table or paper (normal +z)."""
        if len(self.intensities) == 1:  # the original expression, bit for bit
            return self.ambient + self.intensities[0] * max(0.0, self.directions[0, 2])
        return self.ambient + self.intensities @ np.maximum(0.0, self.directions[:, 2])

    def lambert(self, normals: np.ndarray) -> np.ndarray:
        """Unshadowed diffuse shade [N] of unit normals [N, 3]."""
        if len(self.intensities) == 1:  # a matrix-vector product, as before the other kinds
            return self.ambient + self.intensities[0] * np.maximum(0, normals @ self.directions[0])
        return self.ambient + np.maximum(0, normals @ self.directions.T) @ self.intensities

    def shade(
        self, points, normals, eye, occluders: Occluders | None, cast=None, specular=True
    ) -> tuple[np.ndarray, np.ndarray]:
        """(diffuse shade [N], specular [N]) at surface points [N, 3] with unit normals
        [N, 3] turned towards the eye [3]; occluders: cast shadows (None: none); cast
        [N, K]: the shadow rays worth casting (None: all); specular False: matte."""
        cos = normals @ self.directions.T  # [N, K]
        lit = cos > 0
        if occluders is not None:
            for k, d in enumerate(self.directions):
                i = np.flatnonzero(lit[:, k] if cast is None else lit[:, k] & cast[:, k])
                lit[i, k] = ~occluders.blocked(points[i] + SHADOW_EPS_M * normals[i], d)
        if occluders is None:
            diffuse = self.lambert(normals)
        else:
            diffuse = self.ambient + np.where(lit, cos, 0) @ self.intensities
        spec = np.zeros(len(points))
        if self.gloss > 0 and specular:
            view = eye - points
            view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
            for k, d in enumerate(self.directions):
                h = view + d
                h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
                nh = np.maximum(0, np.einsum("ij,ij->i", normals, h))
                spec += np.where(lit[:, k], self.intensities[k] * nh**self.shininess, 0)
            spec *= self.gloss
        return diffuse, spec


class Occluders:
    """What casts shadows: the object and the props (not the table or the paper)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(vertices.astype(np.float32), triangles.astype(np.uint32))

    def blocked(self, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """bool [N]: does the ray from each origin [N, 3] towards ``direction`` hit?"""
        if len(origins) == 0:
            return np.zeros(0, bool)
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3], rays[:, 3:] = origins, direction
        ans = self.scene.test_occlusions(o3d.core.Tensor.from_numpy(rays), tnear=SHADOW_EPS_M)
        return ans.numpy().astype(bool)


def hull_edges(points_xy: np.ndarray, pad_m: float = 1e-4) -> np.ndarray:
    """[E, 3] lines (a, b, c) of the convex hull of points [N, 2], a x + b y + c >= 0
    inside, grown by ``pad_m`` (float32 points on the hull's edge stay inside)."""
    hull = cv2.convexHull(points_xy.astype(np.float32)).reshape(-1, 2).astype(float)
    if cv2.contourArea(hull.astype(np.float32), oriented=True) < 0:
        hull = hull[::-1]  # anticlockwise: the inside is to the left of each edge
    d = np.roll(hull, -1, axis=0) - hull
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=1, keepdims=True)
    return np.c_[normal, pad_m - np.einsum("ij,ij->i", normal, hull)].astype(np.float32)


def shadow_hull(box: np.ndarray, direction: np.ndarray, plane_z: tuple[float, ...]) -> np.ndarray:
    """Points [M, 3] whose convex hull holds the shadow that anything inside ``box``
    [8, 3] casts along ``direction`` on the planes z = plane_z: the box and its
    projections (a light at or below the horizon lights no plane: no shadow)."""
    if direction[2] <= 1e-6:
        return box
    return np.concatenate([box] + [box - ((box[:, 2] - z) / direction[2])[:, None] * direction
                                   for z in plane_z])  # fmt: skip
