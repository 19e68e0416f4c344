"""Geometry of a rig: pixel-to-wall map, validity mask, voxel grid, path lengths.

Camera model: a pinhole at ``c`` with orthonormal axes (right ``r``, down ``d``,
forward ``f``) built from ``look_at`` and ``up``. Pixel ``(row, col)`` has its
centre at image coordinates ``(u, v) = (col + 0.5, row + 0.5)`` and the ray

    dir = normalise(f + (u - cx)/fpx * r + (v - cy)/fpx * d)

which meets the wall plane ``n . (x - o) = 0`` at ``w = c + s dir`` with
``s = n . (o - c) / (n . dir)`` (paper Fig. 1a: one wall patch per pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import SettingsError
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid  # noqa: F401  (re-exported)
from nlospipe.rig.config import Rig


def unit(vector) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64)
    return vector / np.linalg.norm(vector, axis=-1, keepdims=True)


def camera_axes(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, down and forward unit vectors of the camera (world frame)."""
    cam = rig.settings.camera
    forward = unit(np.subtract(cam.look_at, cam.position))
    right = np.cross(forward, unit(cam.up))
    if np.linalg.norm(right) < 1e-9:
        raise SettingsError("camera.up is parallel to the viewing direction")
    right = unit(right)
    down = np.cross(forward, right)
    return right, down, forward


def pixel_rays(rig: Rig) -> np.ndarray:
    """Unit ray direction of every pixel centre, shape (height, width, 3)."""
    cam = rig.settings.camera
    right, down, forward = camera_axes(rig)
    fpx = cam.focal_length_px
    cx, cy = cam.principal_px or (cam.width_px / 2, cam.height_px / 2)
    u = (np.arange(cam.width_px) + 0.5 - cx) / fpx
    v = (np.arange(cam.height_px) + 0.5 - cy) / fpx
    rays = forward + u[None, :, None] * right + v[:, None, None] * down
    return unit(rays)


def valid_pixel_mask(rig: Rig) -> np.ndarray:
    """Boolean (height, width): False on the sensor's invalid border."""
    cam = rig.settings.camera
    mask = np.zeros((cam.height_px, cam.width_px), dtype=bool)
    mask[cam.invalid_top : cam.height_px - cam.invalid_bottom,
         cam.invalid_left : cam.width_px - cam.invalid_right] = True
    return mask


@dataclass(frozen=True)
class WallMap:
    """Per-pixel wall points and normals, shape (height, width, 3) each, and validity."""

    points: np.ndarray
    normals: np.ndarray
    valid: np.ndarray

    def valid_points(self) -> np.ndarray:
        """(N, 3) wall points of the valid pixels, in row-major pixel order."""
        return self.points[self.valid]

    def valid_normals(self) -> np.ndarray:
        return self.normals[self.valid]


def wall_map(rig: Rig) -> WallMap:
    """Wall point and normal of every pixel: loaded from ``wall.measured_map`` or ray-traced."""
    wall = rig.settings.wall
    cam = rig.settings.camera
    valid = valid_pixel_mask(rig)
    if wall.measured_map:
        path = rig.resolve(wall.measured_map)
        try:
            data = np.load(path)
            points, normals = np.asarray(data["points"], float), unit(data["normals"])
        except (OSError, KeyError, ValueError) as exc:
            raise SettingsError(f"wall.measured_map {str(path)!r}: cannot read 'points' and 'normals': {exc}") from exc
        expected = (cam.height_px, cam.width_px, 3)
        if points.shape != expected or normals.shape != expected:
            raise SettingsError(f"wall.measured_map {str(path)!r}: arrays must have shape {expected}")
        valid = valid & np.all(np.isfinite(points), axis=-1) & np.all(np.isfinite(normals), axis=-1)
        return WallMap(points, normals, valid)
    rays = pixel_rays(rig)
    normal = unit(wall.normal)
    origin = np.asarray(wall.origin, float)
    position = np.asarray(cam.position, float)
    denom = rays @ normal
    if np.any(np.abs(denom) < 1e-9):
        raise SettingsError("camera rays run parallel to the wall: check camera.look_at")
    distance = ((origin - position) @ normal) / denom
    if np.any(distance <= 0):
        raise SettingsError("part of the camera's view does not meet the wall in front of it "
                            "(check camera.fov_deg and look_at)")
    points = position + distance[..., None] * rays
    normals = np.broadcast_to(normal, points.shape).copy()
    if (position - origin) @ normal < 0:
        raise SettingsError("the camera is behind the wall (wall.normal must point towards the camera)")
    return WallMap(points, normals, valid)


def laser_spot_normal(rig: Rig) -> np.ndarray:
    """The wall normal at the laser spot (the plane's normal)."""
    return unit(rig.settings.wall.normal)


def volume_grid(rig: Rig, voxel_size_m: float | None = None, depth_substeps: int = 1) -> VoxelGrid:
    """Voxels tiling the rig's hidden-volume box (the box is shrunk to whole voxels, centred).

    Square columns of edge ``voxel_size_m`` (None: the rig's); along depth (z) each voxel edge is
    split into ``depth_substeps`` steps of ``edge / depth_substeps`` (1: cubic voxels), so the
    columns stay the same while a surface's depth is sampled finer (:func:`auto_depth_substeps`).
    """
    if not (isinstance(depth_substeps, (int, np.integer)) and depth_substeps >= 1):
        raise SettingsError(f"depth substeps must be a positive integer, got {depth_substeps!r}")
    vol = rig.settings.volume
    size = voxel_size_m or vol.voxel_size_m
    lo, hi = np.asarray(vol.min_corner, float), np.asarray(vol.max_corner, float)
    counts = np.maximum(1, np.floor((hi - lo) / size + 1e-9).astype(int))
    used = counts * size
    start = lo + 0.5 * (hi - lo - used) + 0.5 * size
    dz = size / int(depth_substeps)
    start[2] = lo[2] + 0.5 * (hi[2] - lo[2] - used[2]) + 0.5 * dz
    return VoxelGrid(tuple(float(s) for s in start), (float(size), float(size), float(dz)),
                     (int(counts[2]) * int(depth_substeps), int(counts[1]), int(counts[0])))


MAX_DEPTH_SUBSTEPS = 8
"""Upper bound of :func:`auto_depth_substeps` (the operator grows linearly with it)."""


def auto_depth_substeps(voxel_size_m: float, time_resolution_ns: float) -> int:
    """Depth steps per voxel edge that put a depth sample every time-resolution step of path.

    A surface between two depth samples ``dz`` apart is represented by splitting its value over
    both, which spreads its arrival over about ``2 dz`` of path (the laser leg and the wall leg
    both lengthen with depth). Where the data resolve less path than the voxel edge
    (``c dt < edge``, ``dt`` the time resolution: the larger of the bin width and the pulse), that
    split misplaces arrivals by several bins; on independent renders (1 cm bins, 5 cm voxels:
    docs/reconstruct.md) it was the largest model error: the true volume left 85 % of the letters
    capture unexplained with cubic voxels and 22 % with 1 cm depth steps.
    Returns ``ceil(edge / (c dt))``, at least 1 and at most :data:`MAX_DEPTH_SUBSTEPS`; on PMD rigs
    (a 2.5 ns pulse: 75 cm of path) it is 1, the cubic grid.
    """
    path_per_step = C_LIGHT_M_PER_NS * float(time_resolution_ns)
    return int(min(MAX_DEPTH_SUBSTEPS, max(1, np.ceil(voxel_size_m / path_per_step - 1e-6))))


def path_length_m(laser_origin, laser_spot, points, wall_points, camera_position) -> np.ndarray:
    """Eq. 9 times c: ``|l0 - l| + |l - x| + |x - w| + |w - c|`` for every (point, wall point) pair.

    ``points`` (M, 3) and ``wall_points`` (N, 3) give an (N, M) array in metres.
    """
    l0, spot, c = (np.asarray(a, float) for a in (laser_origin, laser_spot, camera_position))
    x = np.asarray(points, float)
    w = np.asarray(wall_points, float)
    first = np.linalg.norm(l0 - spot)
    to_x = np.linalg.norm(x - spot, axis=-1)
    x_to_w = np.linalg.norm(w[:, None, :] - x[None, :, :], axis=-1)
    w_to_c = np.linalg.norm(w - c, axis=-1)
    return first + to_x[None, :] + x_to_w + w_to_c[:, None]


def box_arrival_range_ns(rig: Rig, samples: int = 9) -> tuple[float, float]:
    """Earliest and latest arrival (ns, Eq. 9) of light from the hidden-volume box: the box sampled
    at ``samples`` points per axis, the wall at every 4th valid pixel each way. A coarse bound for
    a sanity check (the model's support computes the exact one per voxel and patch); NaN when the
    camera sees no wall."""
    from nlospipe.grid import C_LIGHT_M_PER_NS

    s = rig.settings
    wall = wall_map(rig)
    points = wall.points[::4, ::4][wall.valid[::4, ::4]]
    if len(points) == 0:
        return float("nan"), float("nan")
    axes = [np.linspace(lo, hi, samples) for lo, hi in zip(s.volume.min_corner, s.volume.max_corner)]
    box = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    path = path_length_m(s.laser.origin, s.laser.spot, box, points, s.camera.position)
    return float(path.min()) / C_LIGHT_M_PER_NS, float(path.max()) / C_LIGHT_M_PER_NS


def time_window_note(rig: Rig) -> str | None:
    """A warning when no light from the box can arrive within the rig's time bins of C (a rig whose
    positions are in millimetres, a box in the wrong place): such a capture holds no signal."""
    first, last = box_arrival_range_ns(rig)
    time_ns = rig.settings.pmd.time_ns
    if np.isfinite(first) and (last < time_ns[0] or first > time_ns[-1]):
        return (f"warning: light from the rig's hidden-volume box arrives at {first:.4g}-{last:.4g} ns, outside its "
                f"time bins ({time_ns[0]:.4g}-{time_ns[-1]:.4g} ns): a capture would hold no light from the box. "
                f"Check the rig's positions (metres, not millimetres) and its [volume] box")
    return None
