"""Continuous hidden surfaces, sampled into small oriented area elements for the simulator.

A surface is sampled by stratified jittered sampling of its parameter domain: cell
``(i, j)`` of an ``n_u x n_v`` grid contributes one point at a uniformly random position
inside the cell, carrying the cell's true surface area ``dA`` (m^2), the exact unit normal
and the albedo there. As the spacing shrinks the sum over samples converges to the
surface integral of the paper's Eq. 1, independently of the reconstruction's voxel grid.

Coordinates follow the rig frame (metres); ``depth`` is the distance from the wall plane
along the wall normal. Surfaces face the wall (normal towards the wall).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

AlbedoFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Albedo as a function of the sample's in-plane (x, y) coordinates, metres."""


@dataclass(frozen=True)
class SurfaceSamples:
    """Oriented area elements: ``points`` (S, 3) m, ``normals`` (S, 3), ``area_m2`` (S,), ``albedo`` (S,)."""

    points: np.ndarray
    normals: np.ndarray
    area_m2: np.ndarray
    albedo: np.ndarray

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    @staticmethod
    def concatenate(parts: list["SurfaceSamples"]) -> "SurfaceSamples":
        if not parts:
            return SurfaceSamples(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
        return SurfaceSamples(*(np.concatenate([getattr(p, f) for p in parts])
                                for f in ("points", "normals", "area_m2", "albedo")))


def _grid(lo_u, hi_u, lo_v, hi_v, spacing, rng):
    """Jittered samples of a rectangle: u, v arrays (flattened) and the cell area."""
    count_u = max(1, int(np.ceil((hi_u - lo_u) / spacing - 1e-9)))
    count_v = max(1, int(np.ceil((hi_v - lo_v) / spacing - 1e-9)))
    wu, wv = (hi_u - lo_u) / count_u, (hi_v - lo_v) / count_v
    iu, iv = np.meshgrid(np.arange(count_u), np.arange(count_v), indexing="ij")
    u = lo_u + wu * (iu.ravel() + rng.random(iu.size))
    v = lo_v + wv * (iv.ravel() + rng.random(iv.size))
    return u, v, wu * wv


@dataclass(frozen=True)
class Rectangle:
    """An axis-aligned rectangle ``[x0, x1] x [y0, y1]`` parallel to the wall at ``depth_m``.

    ``albedo`` is a constant or a function of (x, y). ``tilt_deg`` rotates the
    rectangle about the vertical line through its centre (depth grows with x for
    positive tilt): depth(x) = depth_m + (x - xc) tan(tilt).
    """

    x0: float
    x1: float
    y0: float
    y1: float
    depth_m: float
    albedo: float | AlbedoFn = 0.9
    tilt_deg: float = 0.0

    def sample(self, spacing_m: float, rng: np.random.Generator, wall_normal: np.ndarray) -> SurfaceSamples:
        slope = np.tan(np.radians(self.tilt_deg))
        stretch = np.sqrt(1.0 + slope**2)  # true area per unit (x, y) area
        x, y, cell = _grid(self.x0, self.x1, self.y0, self.y1, spacing_m, rng)
        xc = 0.5 * (self.x0 + self.x1)
        depth = self.depth_m + (x - xc) * slope
        points = np.stack([x, y, depth], axis=1)
        # facing the wall: normal = -(wall normal) tilted by the slope: gradient of depth is (slope, 0)
        normal = np.array([slope, 0.0, -1.0]) / stretch
        normals = np.broadcast_to(normal, points.shape).copy()
        albedo = self.albedo(x, y) if callable(self.albedo) else np.full(x.shape, float(self.albedo))
        return SurfaceSamples(points, normals, np.full(x.shape, cell * stretch), np.asarray(albedo, float))


@dataclass(frozen=True)
class HeightField:
    """A smooth surface ``depth = f(x, y)`` over ``[x0, x1] x [y0, y1]``, facing the wall.

    ``depth_fn`` and its gradient ``gradient_fn`` (returning d depth/dx, d depth/dy) are
    analytic, so normals and area elements ``sqrt(1 + |grad f|^2) dx dy`` are exact.
    """

    x0: float
    x1: float
    y0: float
    y1: float
    depth_fn: Callable[[np.ndarray, np.ndarray], np.ndarray]
    gradient_fn: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    albedo: float = 0.8

    def sample(self, spacing_m: float, rng: np.random.Generator, wall_normal: np.ndarray) -> SurfaceSamples:
        x, y, cell = _grid(self.x0, self.x1, self.y0, self.y1, spacing_m, rng)
        depth = self.depth_fn(x, y)
        gx, gy = self.gradient_fn(x, y)
        stretch = np.sqrt(1.0 + gx**2 + gy**2)
        normals = np.stack([gx, gy, -np.ones_like(gx)], axis=1) / stretch[:, None]
        points = np.stack([x, y, depth], axis=1)
        return SurfaceSamples(points, normals, cell * stretch, np.full(x.shape, float(self.albedo)))


@dataclass(frozen=True)
class Sphere:
    """The half of a sphere (centre ``(x, y, depth_m)``, radius ``radius_m``) that faces the wall.

    Sampled uniformly in area: with ``theta`` the angle from the direction towards the wall and
    ``phi`` the angle about it, ``u = cos(theta)`` in ``[0, 1]`` and ``phi`` in ``[0, 2 pi)`` are
    jittered on a grid of about ``spacing_m`` by ``spacing_m`` cells, each carrying the area
    ``R^2 du dphi``; the point is ``c + R n`` with the outward normal
    ``n = (sin(theta) cos(phi), sin(theta) sin(phi), -cos(theta))``. Its rim is seen edge-on
    from the wall (the normal there lies in the wall's plane), which is what makes a sphere
    hard to reconstruct: the far half sends no light to the wall and is left out.
    """

    x: float
    y: float
    depth_m: float
    radius_m: float
    albedo: float = 0.8

    def sample(self, spacing_m: float, rng: np.random.Generator, wall_normal: np.ndarray) -> SurfaceSamples:
        radius = float(self.radius_m)
        count_u = max(1, int(np.ceil(radius / spacing_m)))
        count_phi = max(3, int(np.ceil(2 * np.pi * radius / spacing_m)))
        iu, iphi = np.meshgrid(np.arange(count_u), np.arange(count_phi), indexing="ij")
        u = (iu.ravel() + rng.random(iu.size)) / count_u
        phi = 2 * np.pi * (iphi.ravel() + rng.random(iphi.size)) / count_phi
        sin_theta = np.sqrt(np.maximum(1.0 - u * u, 0.0))
        normals = np.stack([sin_theta * np.cos(phi), sin_theta * np.sin(phi), -u], axis=1)
        points = np.array([self.x, self.y, self.depth_m]) + radius * normals
        area = radius**2 * (1.0 / count_u) * (2 * np.pi / count_phi)
        return SurfaceSamples(points, normals, np.full(u.shape, area), np.full(u.shape, float(self.albedo)))
