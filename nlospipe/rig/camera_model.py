r"""Pinhole camera model shared by the rig geometry, the target renderer and geometry calibration.

Convention (the same as :mod:`nlospipe.rig.geometry`): pixel ``(row, col)`` has its centre at image
coordinates ``(u, v) = (col + 0.5, row + 0.5)``; the camera has orthonormal axes right ``r``,
down ``d`` and forward ``f`` (the rows of the world-to-camera rotation ``R``) and centre ``c``.
A world point ``X`` has camera coordinates ``X_c = R (X - c)`` and projects to

    u = cx + fpx X_c[0] / X_c[2],      v = cy + fpx X_c[1] / X_c[2]        [px]

with one focal length ``fpx`` (square pixels) and principal point ``(cx, cy)``. No lens
distortion is modelled. The ray of image point ``(u, v)`` is
``R^T normalise((u - cx) / fpx, (v - cy) / fpx, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics ``focal_px``, ``principal_px`` (cx, cy) and pose ``rotation`` (3 x 3, world to camera),
    ``centre`` (m)."""

    focal_px: float
    principal_px: tuple[float, float]
    rotation: np.ndarray
    centre: np.ndarray
    width_px: int
    height_px: int

    @classmethod
    def from_rig(cls, rig) -> "PinholeCamera":
        """The rig file's nominal camera."""
        from nlospipe.rig.geometry import camera_axes

        cam = rig.settings.camera
        right, down, forward = camera_axes(rig)
        principal = tuple(cam.principal_px) if cam.principal_px else (cam.width_px / 2, cam.height_px / 2)
        return cls(float(cam.focal_length_px), (float(principal[0]), float(principal[1])),
                   np.stack([right, down, forward]), np.asarray(cam.position, float), cam.width_px, cam.height_px)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Image coordinates (..., 2) ``(u, v)`` of world points (..., 3)."""
        xc = (np.asarray(points, float) - self.centre) @ self.rotation.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.principal_px[0] + self.focal_px * xc[..., 0] / xc[..., 2]
            v = self.principal_px[1] + self.focal_px * xc[..., 1] / xc[..., 2]
        return np.stack([u, v], axis=-1)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit world directions (..., 3) of image points (..., 2)."""
        uv = np.asarray(uv, float)
        local = np.stack([(uv[..., 0] - self.principal_px[0]) / self.focal_px,
                          (uv[..., 1] - self.principal_px[1]) / self.focal_px, np.ones(uv.shape[:-1])], axis=-1)
        world = local @ self.rotation
        return world / np.linalg.norm(world, axis=-1, keepdims=True)

    def pixel_centres(self) -> np.ndarray:
        """``(u, v)`` of every pixel centre, shape (height, width, 2)."""
        u = np.arange(self.width_px) + 0.5
        v = np.arange(self.height_px) + 0.5
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv], axis=-1)

    def intersect_plane(self, uv: np.ndarray, plane_point, plane_normal) -> np.ndarray:
        """World points (..., 3) where the rays of ``uv`` meet the plane; NaN behind the camera or parallel."""
        rays = self.rays(uv)
        n = np.asarray(plane_normal, float)
        n = n / np.linalg.norm(n)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((np.asarray(plane_point, float) - self.centre) @ n) / denom
        s = np.where((np.abs(denom) > 1e-12) & (s > 0), s, np.nan)
        return self.centre + s[..., None] * rays


def plane_wall_map(camera: PinholeCamera, plane_point, plane_normal) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel wall points and unit normals (height, width, 3) for a planar wall; normals face the camera."""
    points = camera.intersect_plane(camera.pixel_centres(), plane_point, plane_normal)
    n = np.asarray(plane_normal, float)
    n = n / np.linalg.norm(n)
    if (camera.centre - np.asarray(plane_point, float)) @ n < 0:
        n = -n
    normals = np.broadcast_to(n, points.shape).copy()
    normals[~np.isfinite(points).all(axis=-1)] = np.nan
    return points, normals
