"""Coarse-to-fine refinement: which voxels of a fine grid a coarse reconstruction says are worth modelling.

A coarse solve (voxel edge ``f`` times the fine one) costs about ``f^3`` times less than the fine
solve. Its volume ``v_c`` (nz_c, ny_c, nx_c) on the coarse grid is read as a surface
(:func:`nlospipe.reconstruction.surface.surface_maps`): per coarse column ``C`` the confidence
``a_C = max_k v_c[k, C]`` (units of ``v``: albedo x cosines x covered fraction of the voxel face)
and the peak depth ``z_C`` (metres from the wall, parabola-refined). A coarse column is a *seed*
when ``a_C >= t`` (default ``t`` = the detection threshold, 0.1).

A fine voxel at centre ``(x, y, z)`` is *active* when some seed column ``C`` lies within
``dilate`` coarse columns (Chebyshev distance in coarse-column indices; default 0: the seed
column itself) of the coarse column that contains ``(x, y)``, and

    |z - z_C| <= band dz_c                                                        [m]

with ``dz_c`` the coarse voxel edge (default ``band = 1.5``: the coarse peak's voxel and one
coarse voxel either side, with half a voxel of slack for the parabola). Every other fine voxel
is left out of the fine transport matrix (a zero column of ``P``), which the solver treats as
outside its support. Fine columns with no active voxel keep the coarse surface
(:func:`upsample_surface`): with a band of at least half a fine voxel these are exactly the
columns whose coarse confidence is below ``t``, so they stay undetected, but their depth is the
coarse estimate rather than none.

Why these defaults (measured on the paper rig, letters scene; ``docs/benchmarks.md``): the coarse
solve leaves a floor of about 0.05-0.09 in most columns, so a seed threshold of 0.3 or 0.6 times
the detection threshold seeds 77-94 % of the columns, and the fine solve, confined to the
coarse depth planes there, detects 40-46 % of the empty columns. At the detection threshold with
no dilation the false positives stay at the whole-grid solve's level; a dilation of one coarse
column raised recall and false positives by about 0.1 each.

Everything here is a pure array function; :func:`nlospipe.reconstruction.problem.coarse_to_fine`
runs the coarse solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.surface import DEFAULT_THRESHOLD, surface_maps

SEED_FRACTION = 1.0
"""Seed threshold as a fraction of the detection threshold (1.0 x 0.1 in units of ``v``)."""

BAND_COARSE_VOXELS = 1.5
"""Half-width of the depth band around the coarse peak, in coarse voxel edges."""

DILATE_COLUMNS = 0
"""Lateral dilation of the seed columns, in coarse columns."""

AUTO_MAX_EDGE_M = 0.025
"""``coarse_factor`` 0 (auto) means 2 for voxel edges up to this (metres) and 1 (off) above. On the
paper rig a 5 cm coarse solve is a good guide (the 2.5 cm ``fine`` workload came out faster and
more accurate), a 10 cm one is not (the 5 cm ``paper`` workload came out worse); edges between
2.5 and 5 cm were not measured."""


def auto_coarse_factor(voxel_edge_m: float) -> int:
    """The coarse factor that ``coarse_factor = 0`` (auto) stands for at this voxel edge (metres)."""
    return 2 if voxel_edge_m <= AUTO_MAX_EDGE_M + 1e-9 else 1


@dataclass(frozen=True)
class Refinement:
    """The fine voxels to model and how they were chosen.

    ``active`` (nz, ny, nx) bool on the fine grid; ``fallback`` (nz, ny, nx) float32 the coarse
    surface (:func:`upsample_surface`) in the fine columns with no active voxel, zero elsewhere;
    ``seeds`` (ny_c, nx_c) bool the coarse seed columns; ``threshold`` the seed threshold (units
    of ``v``); ``band_m`` the depth band's half-width, metres.
    """

    active: np.ndarray
    fallback: np.ndarray
    seeds: np.ndarray
    threshold: float
    band_m: float

    @property
    def active_voxels(self) -> int:
        return int(self.active.sum())

    def combine(self, fine_volume: np.ndarray) -> np.ndarray:
        """The fine solve (zero outside ``active``) with the coarse surface in the columns it left out."""
        return (np.asarray(fine_volume, np.float32) * self.active + self.fallback).astype(np.float32)

    def summary(self) -> dict:
        """Plain numbers for the volume store's metadata."""
        return {"seed_threshold": self.threshold, "band_m": self.band_m, "seed_columns": int(self.seeds.sum()),
                "active_voxels": self.active_voxels, "fine_voxels": int(self.active.size),
                "refined_columns": int(self.active.any(axis=0).sum())}


def _coarse_index(fine_axis: np.ndarray, coarse_origin: float, coarse_step: float, count: int) -> np.ndarray:
    """Index of the coarse voxel containing each fine centre coordinate (clipped to the grid)."""
    return np.clip(np.round((fine_axis - coarse_origin) / coarse_step).astype(np.int64), 0, count - 1)


def active_mask(coarse_volume: np.ndarray, coarse_grid: VoxelGrid, fine_grid: VoxelGrid,
                threshold: float = SEED_FRACTION * DEFAULT_THRESHOLD, band: float = BAND_COARSE_VOXELS,
                dilate: int = DILATE_COLUMNS) -> tuple[np.ndarray, np.ndarray]:
    """The fine voxels near the coarse surface (module docstring): ``(active, seeds)``.

    Parameters
    ----------
    coarse_volume
        ``v_c`` (nz_c, ny_c, nx_c) on ``coarse_grid`` (units of ``v``).
    coarse_grid, fine_grid
        Grids covering the same box (the fine one need not nest exactly in the coarse one:
        fine columns and depths are mapped by their centre coordinates).
    threshold
        Seed threshold on a coarse column's confidence (units of ``v``).
    band
        Half-width of the depth band, in coarse voxel edges (>= 0).
    dilate
        Lateral dilation in coarse columns (>= 0).

    Returns
    -------
    active
        (nz, ny, nx) bool on ``fine_grid``; all False when no coarse column reaches ``threshold``.
    seeds
        (ny_c, nx_c) bool, the coarse seed columns.
    """
    if band < 0 or dilate < 0:
        raise ValueError(f"band and dilate must be non-negative, got {band!r} and {dilate!r}")
    coarse_volume = np.asarray(coarse_volume)
    if coarse_volume.shape != coarse_grid.shape:
        raise ValueError(f"coarse volume shape {coarse_volume.shape} does not match its grid {coarse_grid.shape}")
    maps = surface_maps(coarse_volume, coarse_grid, threshold)
    seeds = maps.detected & (maps.confidence > 0)
    nz, ny, nx = fine_grid.shape
    _, nyc, nxc = coarse_grid.shape
    fx, fy, fz = fine_grid.axes
    ix = _coarse_index(fx, coarse_grid.origin[0], coarse_grid.voxel_size[0], nxc)
    iy = _coarse_index(fy, coarse_grid.origin[1], coarse_grid.voxel_size[1], nyc)
    half_width = band * coarse_grid.voxel_size[2]
    depth = np.where(seeds, maps.peak_depth_m.astype(np.float64), np.nan)
    active = np.zeros((nz, ny, nx), bool)
    for oy in range(-dilate, dilate + 1):
        for ox in range(-dilate, dilate + 1):
            sy, sx = np.clip(iy + oy, 0, nyc - 1), np.clip(ix + ox, 0, nxc - 1)
            inside = ((iy + oy >= 0) & (iy + oy < nyc))[:, None] & ((ix + ox >= 0) & (ix + ox < nxc))[None, :]
            z_seed = np.where(inside, depth[np.ix_(sy, sx)], np.nan)  # (ny, nx) fine columns
            with np.errstate(invalid="ignore"):
                active |= np.abs(fz[:, None, None] - z_seed[None]) <= half_width + 1e-9
    return active, seeds


def upsample_surface(coarse_volume: np.ndarray, coarse_grid: VoxelGrid, fine_grid: VoxelGrid) -> np.ndarray:
    """The coarse surface on the fine grid, one non-zero per fine column (a height field).

    Each fine column takes its coarse column's confidence ``a_C`` (units of ``v`` are intensive:
    a surface covering a coarse voxel's face covers the faces of the fine voxels inside it, so the
    value carries over) at the fine voxel whose centre is nearest the coarse peak depth ``z_C``.
    Columns whose coarse peak is not positive stay zero.
    """
    maps = surface_maps(coarse_volume, coarse_grid, 0.0)
    nz, ny, nx = fine_grid.shape
    _, nyc, nxc = coarse_grid.shape
    fx, fy, fz = fine_grid.axes
    ix = _coarse_index(fx, coarse_grid.origin[0], coarse_grid.voxel_size[0], nxc)
    iy = _coarse_index(fy, coarse_grid.origin[1], coarse_grid.voxel_size[1], nyc)
    value = np.maximum(maps.confidence, 0.0)[np.ix_(iy, ix)]
    z = maps.peak_depth_m[np.ix_(iy, ix)]
    k = _coarse_index(z, fine_grid.origin[2], fine_grid.voxel_size[2], nz)
    out = np.zeros((nz, ny, nx), np.float32)
    np.put_along_axis(out, k[None], value[None].astype(np.float32), axis=0)
    return out


def refinement(coarse_volume: np.ndarray, coarse_grid: VoxelGrid, fine_grid: VoxelGrid,
               threshold: float = SEED_FRACTION * DEFAULT_THRESHOLD, band: float = BAND_COARSE_VOXELS,
               dilate: int = DILATE_COLUMNS) -> Refinement:
    """:func:`active_mask`, and :func:`upsample_surface` in the fine columns the mask leaves out."""
    active, seeds = active_mask(coarse_volume, coarse_grid, fine_grid, threshold, band, dilate)
    outside = ~active.any(axis=0)
    fallback = upsample_surface(coarse_volume, coarse_grid, fine_grid) * outside[None]
    return Refinement(active, fallback.astype(np.float32), seeds, float(threshold),
                      float(band * coarse_grid.voxel_size[2]))
