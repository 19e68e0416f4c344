"""Reading a reconstructed volume as a surface: per-column peak depth, confidence, expected depth, albedo.

For a volume ``v`` (nz, ny, nx) on a grid with voxel-centre depths ``z_k`` (metres from the
wall plane):

* ``confidence[y, x] = max_k v[k, y, x]`` (albedo x covered fraction units: a white board
  filling a voxel face reads about 0.8),
* ``peak_depth[y, x] = z[argmax_k v[k, y, x]]`` refined to sub-voxel precision by the
  vertex of the parabola through the peak and its two neighbours,
* ``expected_depth[y, x] = sum_k z_k p_k`` with ``p_k = max(v_k, 0) / sum_k max(v_k, 0)``
  (the column read as an occupancy probability),
* ``albedo[y, x] = sum of max(v, 0) over the peak voxel and its two depth neighbours`` (the
  albedo sampled at the strongest peak; a surface between two voxel centres splits its
  value between them, so the neighbours are included).

A column is *detected* when its confidence reaches ``threshold`` (absolute, same units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.grid import VoxelGrid

DEFAULT_THRESHOLD = 0.1
"""Detection threshold on a column's peak value: a surface of albedo x coverage of about 0.1."""


@dataclass(frozen=True)
class SurfaceMaps:
    peak_depth_m: np.ndarray
    expected_depth_m: np.ndarray
    albedo: np.ndarray
    confidence: np.ndarray
    detected: np.ndarray


def surface_maps(volume: np.ndarray, grid: VoxelGrid, threshold: float = DEFAULT_THRESHOLD) -> SurfaceMaps:
    """The per-column maps of the module docstring, each (ny, nx) float32 (detected: bool)."""
    volume = np.asarray(volume, np.float64)
    nz = volume.shape[0]
    z = grid.axes[2]
    peak_index = volume.argmax(axis=0)
    confidence = np.take_along_axis(volume, peak_index[None], axis=0)[0]
    # parabolic refinement where both neighbours exist
    lower = np.take_along_axis(volume, np.clip(peak_index - 1, 0, nz - 1)[None], axis=0)[0]
    upper = np.take_along_axis(volume, np.clip(peak_index + 1, 0, nz - 1)[None], axis=0)[0]
    curvature = lower - 2 * confidence + upper
    inner = (peak_index > 0) & (peak_index < nz - 1) & (curvature < 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        shift = np.where(inner, 0.5 * (lower - upper) / curvature, 0.0)
    peak_depth = z[peak_index] + np.clip(shift, -0.5, 0.5) * grid.voxel_size[2]
    positive = np.maximum(volume, 0.0)
    mass = positive.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = np.where(mass > 0, (positive * z[:, None, None]).sum(axis=0) / mass, np.nan)
    albedo = (np.maximum(confidence, 0) + np.where(peak_index > 0, np.maximum(lower, 0), 0)
              + np.where(peak_index < nz - 1, np.maximum(upper, 0), 0))
    detected = confidence >= threshold
    return SurfaceMaps(peak_depth.astype(np.float32), expected.astype(np.float32), albedo.astype(np.float32),
                       confidence.astype(np.float32), detected)
