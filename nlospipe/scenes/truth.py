"""Ground-truth maps of a scene on the reconstruction's voxel grid (for ``evaluate``).

The surfaces are sampled densely (1/8 voxel spacing, independent of the simulation's
samples) and binned into the grid's (y, x) columns:

* ``coverage`` (ny, nx): projected surface area in the column / column area (dx dy),
  counting only the front-most surface: the column's samples sorted by depth up to the first
  gap deeper than one voxel edge ``dz`` (a continuous sheet, however steep, stays whole: a
  sphere's column near its rim spans more than one voxel in depth; a surface behind another
  is cut off by the gap between them);
* ``depth_m`` (ny, nx): area-weighted mean depth of that front surface where
  ``coverage >= 0.5``, NaN elsewhere (an empty column);
* ``albedo`` (ny, nx): its area-weighted mean albedo, 0 where empty;
* ``occupancy`` (nz, ny, nx): projected area inside each voxel / (dx dy), clipped to 1;
* ``reflectance`` (nz, ny, nx): ``occupancy`` times the mean albedo of the surface inside the voxel
  (the true volume ``v`` in albedo-area units, partly covered columns included).
"""

from __future__ import annotations

import numpy as np

from nlospipe import streams
from nlospipe.grid import VoxelGrid
from nlospipe.scenes.surfaces import SurfaceSamples

OCCUPIED_COVERAGE = 0.5
"""A column is truly occupied when at least this fraction of it is covered."""


def _front_sheet(column: np.ndarray, z: np.ndarray, gap: float) -> np.ndarray:
    """Which samples belong to their column's front-most sheet: sorted by depth within each
    column, those before the first step between consecutive depths larger than ``gap``."""
    order = np.lexsort((z, column))
    col, depth = column[order], z[order]
    new_column = np.r_[True, col[1:] != col[:-1]]
    jump = np.r_[False, np.diff(depth) > gap] & ~new_column
    # gaps seen so far within the column: the running count restarted at each column's first sample
    seen = np.cumsum(jump)
    start = np.maximum.accumulate(np.where(new_column, np.arange(col.size), 0))
    before = seen - seen[start]
    front = np.empty(col.size, bool)
    front[order] = before == 0
    return front


def ground_truth(surfaces: list, grid: VoxelGrid, seed: int = 0) -> dict[str, np.ndarray]:
    """Depth, albedo, coverage and occupancy maps of ``surfaces`` on ``grid`` (see module doc)."""
    nz, ny, nx = grid.shape
    dx, dy, dz = grid.voxel_size
    ox, oy, oz = grid.origin
    rng = streams.stream(seed, streams.TRUTH_SAMPLES)
    samples = SurfaceSamples.concatenate([s.sample(min(dx, dy) / 8, rng, None) for s in surfaces])
    depth = np.full((ny, nx), np.nan, np.float32)
    albedo = np.zeros((ny, nx), np.float32)
    coverage = np.zeros((ny, nx), np.float32)
    occupancy = np.zeros((nz, ny, nx), np.float32)
    reflectance = np.zeros((nz, ny, nx), np.float32)
    if samples.count == 0:
        return {"depth_m": depth, "albedo": albedo, "coverage": coverage, "occupancy": occupancy,
                "reflectance": reflectance}
    ix = np.rint((samples.points[:, 0] - ox) / dx).astype(int)
    iy = np.rint((samples.points[:, 1] - oy) / dy).astype(int)
    iz = np.rint((samples.points[:, 2] - oz) / dz).astype(int)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (iz >= 0) & (iz < nz)
    ix, iy, iz = ix[inside], iy[inside], iz[inside]
    z = samples.points[inside, 2]
    projected = samples.area_m2[inside] * np.abs(samples.normals[inside, 2])
    rho = samples.albedo[inside]
    column = iy * nx + ix
    front = _front_sheet(column, z, dz)
    area = np.bincount(column[front], projected[front], ny * nx)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_depth = np.bincount(column[front], projected[front] * z[front], ny * nx) / area
        mean_albedo = np.bincount(column[front], projected[front] * rho[front], ny * nx) / area
    coverage[:] = (area / (dx * dy)).reshape(ny, nx)
    occupied = coverage >= OCCUPIED_COVERAGE
    depth[occupied] = mean_depth.reshape(ny, nx)[occupied]
    albedo[occupied] = mean_albedo.reshape(ny, nx)[occupied]
    voxel = (iz * ny + iy) * nx + ix
    voxel_area = np.bincount(voxel, projected, nz * ny * nx)
    occupancy[:] = np.minimum(1.0, voxel_area / (dx * dy)).reshape(nz, ny, nx)
    with np.errstate(invalid="ignore", divide="ignore"):
        voxel_albedo = np.where(voxel_area > 0, np.bincount(voxel, projected * rho, nz * ny * nx) / voxel_area, 0.0)
    reflectance[:] = occupancy * voxel_albedo.reshape(nz, ny, nx)
    return {"depth_m": depth, "albedo": albedo, "coverage": coverage, "occupancy": occupancy,
            "reflectance": reflectance}
