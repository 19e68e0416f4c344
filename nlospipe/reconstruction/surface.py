"""Reading a reconstructed volume as a surface: per-column peak depth, confidence, expected depth, albedo.

For a volume ``v`` (nz, ny, nx) on a grid with voxel-centre depths ``z_k`` (metres from the
wall plane):

* ``confidence[y, x] = max_k v[k, y, x]`` (albedo x covered fraction units: a white board
  filling a voxel face reads about 0.8),
* ``peak_depth[y, x]``: the depth of the column's peak ``z[argmax_k v[k, y, x]]``, refined to
  sub-step precision: where the depth steps are finer than :data:`PEAK_WINDOW_M` (time-resolved
  data, 1 cm steps) by the centroid of ``max(v, 0)`` over the steps within ``PEAK_WINDOW_M`` of
  the peak; otherwise (cubic voxels: PMD rigs) by the vertex of the parabola through the peak and
  its two neighbours,
* ``expected_depth[y, x] = sum_k z_k p_k`` with ``p_k = max(v_k, 0) / sum_k max(v_k, 0)``
  (the column read as an occupancy probability),
* ``albedo[y, x] = sum of max(v, 0) over the peak voxel and its two depth neighbours`` (the
  albedo sampled at the strongest peak; a surface between two voxel centres splits its
  value between them, so the neighbours are included).

A column is *detected* when its confidence reaches the detection threshold
(:func:`detection_threshold`): an absolute ``threshold`` (same units as ``v``), or ``relative``
times the volume's reference confidence (the 99th percentile of the column confidences), which
follows the data whatever its units. By default (:func:`default_detection`) volumes in
calibrated units (PMD rigs) are read with the absolute threshold and volumes of data in arbitrary
units (imported renders) with the relative one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nlospipe.errors import SettingsError
from nlospipe.grid import VoxelGrid

DEFAULT_THRESHOLD = 0.1
"""Absolute detection threshold on a column's peak value: a surface of albedo x coverage of about 0.1
(for volumes in calibrated units; the default detection is relative, :data:`DEFAULT_RELATIVE`)."""

DEFAULT_RELATIVE = 0.2
"""Default relative detection threshold: a column is detected at 0.2 of the reference confidence."""

REFERENCE_PERCENTILE = 99.0
"""The reference confidence is this percentile of the column confidences (robust to a few hot voxels)."""


PEAK_WINDOW_M = 0.03
"""Half-width (m) of the depth window around a column's peak whose centroid is the column's depth
where the depth steps are finer (:func:`surface_maps`). A curved or tilted surface spans several
steps within one 5 cm column and sends most light from its part that faces the wall, which lies
nearer the wall than the surface at the column's centre; the centroid weighs the rest of it in.
Measured on the four validation renders (signed median depth error over the detected occupied
columns, peak vertex -> centroid within 3 cm): sphere -3.2 -> -2.4 cm, tilted -2.3 -> -2.0 cm,
boards -0.3 -> -0.2 cm, letters 0.0 -> 0.0 cm, detection unchanged (docs/reconstruct.md, "Reading
the volume"); 5 cm: sphere -1.9 cm. The window was chosen on those renders."""


def default_detection(calibrated_units: bool) -> tuple[float | None, float]:
    """``(threshold, relative)`` of the default detection for a volume: the absolute
    :data:`DEFAULT_THRESHOLD` where ``v`` is in calibrated units (albedo x coverage: PMD captures and
    transients of a calibrated rig, whose reconstructions keep a floor of about 0.05-0.09 in every
    column, so a threshold relative to the volume would detect them all), the relative
    :data:`DEFAULT_RELATIVE` otherwise (imported renders in arbitrary units)."""
    return (DEFAULT_THRESHOLD, DEFAULT_RELATIVE) if calibrated_units else (None, DEFAULT_RELATIVE)


def volume_detection(store, threshold: float | None = None,
                     relative: float | None = None) -> tuple[float | None, float]:
    """The detection a volume store is read with: ``threshold`` when given, else ``relative`` when
    given, else :func:`default_detection` of the units its input recorded (metadata
    ``calibrated_units``, true unless an import said otherwise)."""
    if threshold is not None:
        return threshold, DEFAULT_RELATIVE if relative is None else relative
    if relative is not None:
        return None, relative
    return default_detection(bool(store.metadata.get("calibrated_units", True)))


def check_detection(threshold: float | None, relative: float | None) -> None:
    """Refuse an absolute ``threshold`` that is negative or not finite, and a ``relative`` one
    outside (0, 1] (each message starts with the argument's name)."""
    if threshold is not None and not (isinstance(threshold, (int, float)) and math.isfinite(threshold)
                                      and threshold >= 0):
        raise SettingsError(f"threshold: must be a number >= 0, got {threshold}")
    if relative is not None and not (isinstance(relative, (int, float)) and 0 < relative <= 1):
        raise SettingsError(f"relative: must be in (0, 1], got {relative}")


def detection_threshold(confidence: np.ndarray, threshold: float | None = None,
                        relative: float = DEFAULT_RELATIVE) -> float:
    """The absolute threshold a column's confidence must reach: ``threshold`` when given, else
    ``relative * percentile(confidence, 99)`` over the finite columns (``inf`` when that is not
    positive: nothing detected). A column is detected only where its confidence is also above 0."""
    if threshold is not None:
        return float(threshold)
    finite = confidence[np.isfinite(confidence)]  # a damaged voxel (NaN) must not blind the whole map
    reference = float(np.percentile(finite, REFERENCE_PERCENTILE)) if finite.size else 0.0
    return relative * reference if reference > 0 else math.inf


@dataclass(frozen=True)
class SurfaceMaps:
    peak_depth_m: np.ndarray
    expected_depth_m: np.ndarray
    albedo: np.ndarray
    confidence: np.ndarray
    detected: np.ndarray
    threshold: float


def surface_maps(volume: np.ndarray, grid: VoxelGrid, threshold: float | None = None,
                 relative: float = DEFAULT_RELATIVE, depth_window_m: float = PEAK_WINDOW_M) -> SurfaceMaps:
    """The per-column maps of the module docstring, each (ny, nx) float32 (detected: bool), and the
    absolute threshold used (``threshold``, or ``relative`` times the reference: :func:`detection_threshold`).
    ``depth_window_m`` is the half-width of the centroid window of ``peak_depth`` (0: the
    parabola's vertex everywhere, as the orientation pass reads its first solve)."""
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
    steps = int(round(depth_window_m / grid.voxel_size[2]))
    if steps > 1:  # depth steps finer than the window: the centroid of the mass around the peak
        k = np.arange(nz)[:, None, None]
        around = (k >= peak_index - steps) & (k <= peak_index + steps)
        local = np.where(around, np.maximum(volume, 0.0), 0.0)
        local_mass = local.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            centroid = (local * z[:, None, None]).sum(axis=0) / local_mass
        peak_depth = np.where(local_mass > 0, centroid, peak_depth)
    positive = np.maximum(volume, 0.0)
    mass = positive.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        expected = np.where(mass > 0, (positive * z[:, None, None]).sum(axis=0) / mass, np.nan)
    albedo = (np.maximum(confidence, 0) + np.where(peak_index > 0, np.maximum(lower, 0), 0)
              + np.where(peak_index < nz - 1, np.maximum(upper, 0), 0))
    used = detection_threshold(confidence, threshold, relative)
    detected = (confidence >= used) & (confidence > 0)  # a column with no light holds no surface, even at 0
    return SurfaceMaps(peak_depth.astype(np.float32), expected.astype(np.float32), albedo.astype(np.float32),
                       confidence.astype(np.float32), detected, used)
