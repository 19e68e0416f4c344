"""A volume scored against the ground truth: what ``evaluate`` and the benchmarks report.

Per (x, y) column of the volume's grid, the truth gives a depth (NaN: empty) and an albedo; the
volume is read as a surface (:mod:`nlospipe.reconstruction.surface`). :func:`compare` returns the
metrics ``evaluate`` prints: ``recall_10cm`` (occupied columns detected within
:data:`GOOD_DEPTH_M`), ``false_positive_rate`` (empty columns detected) and its two parts
(:func:`outline_columns`: beside the object, or away from it), the depth errors
(:data:`DEPTH_KEYS`), the signed median, edges and albedo; :func:`agreement` compares two volumes.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.surface import DEFAULT_RELATIVE, surface_maps

DEPTH_KEYS = ("depth_mean_m", "depth_median_m", "depth_p90_m", "depth_bias_m", "within_5cm", "within_15cm")
"""Depth-error metrics; NaN when no column is detected (there is no depth map to measure)."""

GOOD_DEPTH_M = 0.10
"""A detected occupied column counts towards ``recall_10cm`` when its depth error is at most this."""


def outline_columns(coverage: np.ndarray) -> np.ndarray:
    """The columns (ny, nx) a true surface covers in part or in whole, and the columns beside them
    (8-neighbourhood): where a detection one column too wide lands.

    A 5 cm column that an edge crosses holds the surface in part; one whose centre the surface
    misses counts as empty, and so does its neighbour outside the object. Detected, both are false
    positives of the outline (the object drawn one column too wide), not phantom surfaces. On the
    default validation volumes all but 2-11 of the 19-73 false-positive columns of each scene lie
    there (docs/benchmarks.md, session 15)."""
    return ndimage.binary_dilation(np.asarray(coverage) > 0, structure=np.ones((3, 3), bool))


def _boundary(mask: np.ndarray) -> np.ndarray:
    padded = np.pad(mask, 1, constant_values=False)
    interior = padded[1:-1, 1:-1] & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~interior


def edge_error_m(true_mask: np.ndarray, found_mask: np.ndarray, grid: VoxelGrid) -> float:
    """Symmetric mean boundary distance between two column masks, metres (NaN if either is empty)."""
    a, b = _boundary(true_mask), _boundary(found_mask)
    if not a.any() or not b.any():
        return math.nan
    dx, dy, _ = grid.voxel_size
    pa = np.argwhere(a) * (dy, dx)
    pb = np.argwhere(b) * (dy, dx)
    dist = np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1))
    return float(0.5 * (dist.min(axis=1).mean() + dist.min(axis=0).mean()))


def compare(volume: np.ndarray, grid: VoxelGrid, truth_depth: np.ndarray, truth_albedo: np.ndarray,
            truth_coverage: np.ndarray, threshold: float | None = None, relative: float = DEFAULT_RELATIVE) -> dict:
    """All metrics of the module docstring as a plain dict (NaN where undefined); detection with the
    absolute ``threshold`` when given, else ``relative``
    (:func:`nlospipe.reconstruction.surface.detection_threshold`)."""
    maps = surface_maps(volume, grid, threshold, relative)
    occupied = np.isfinite(truth_depth)
    empty = ~occupied
    out: dict = {"threshold": maps.threshold, "occupied_columns": int(occupied.sum()),
                 "empty_columns": int(empty.sum())}
    found = occupied & maps.detected
    signed_found = maps.peak_depth_m[found] - truth_depth[found]
    out["recall_10cm"] = (float((np.abs(signed_found) <= GOOD_DEPTH_M).sum() / occupied.sum()) if occupied.any()
                          else math.nan)
    out["false_positive_rate"] = float(maps.detected[empty].mean()) if empty.any() else math.nan
    outline = outline_columns(truth_coverage)
    for key, part in (("false_positive_outline_rate", outline), ("false_positive_far_rate", ~outline)):
        out[key] = float((maps.detected & empty & part).sum() / empty.sum()) if empty.any() else math.nan
    out["depth_signed_median_m"] = float(np.median(signed_found)) if found.any() else math.nan
    if occupied.any():
        signed = maps.peak_depth_m[occupied] - truth_depth[occupied]
        error = np.abs(signed)
        out |= {"depth_mean_m": float(error.mean()), "depth_median_m": float(np.median(error)),
                "depth_p90_m": float(np.percentile(error, 90)), "depth_bias_m": float(signed.mean()),
                "within_5cm": float((error <= 0.05).mean()), "within_15cm": float((error <= 0.15).mean()),
                "recall": float(maps.detected[occupied].mean())}
        both = occupied & maps.detected
        if both.any() and np.any(maps.albedo[both] > 0):
            a, t = maps.albedo[both].astype(float), truth_albedo[both].astype(float)
            scale = float(np.dot(a, t) / np.dot(a, a))
            out |= {"albedo_scale": scale, "albedo_rel_error": float(np.median(np.abs(scale * a - t) / t))}
        else:
            out |= {"albedo_scale": math.nan, "albedo_rel_error": math.nan}
        out["edge_error_m"] = edge_error_m(occupied, maps.detected, grid)
    else:
        for key in ("depth_mean_m", "depth_median_m", "depth_p90_m", "depth_bias_m", "within_5cm", "within_15cm",
                    "recall", "albedo_scale", "albedo_rel_error", "edge_error_m"):
            out[key] = math.nan
    if not maps.detected.any():  # no depth map: a depth "error" of undetected columns would mislead
        for key in DEPTH_KEYS:
            out[key] = math.nan
    out["false_positive_columns"] = int((maps.detected & empty).sum())
    out["detected_columns"] = int(maps.detected.sum())
    return out


def agreement(volume: np.ndarray, reference: np.ndarray, grid: VoxelGrid, truth_depth: np.ndarray | None = None,
              threshold: float | None = None, relative: float = DEFAULT_RELATIVE,
              reference_grid: VoxelGrid | None = None) -> dict:
    """How closely two volumes on the same columns agree in depth (e.g. pre-factored against joint;
    ``reference_grid``, default ``grid``, may sample depth otherwise: other depth substeps).

    Over the columns where both detect a surface: their count ``agreement_columns`` and the median
    and 90th percentile of ``|peak_depth - reference peak_depth|`` (metres). With the truth, the
    same median over those of them that hold a true surface (``agreement_surface_*``), so columns
    where both volumes show only noise do not decide the number.
    """
    a = surface_maps(volume, grid, threshold, relative)
    b = surface_maps(reference, reference_grid or grid, threshold, relative)
    both = a.detected & b.detected
    gap = np.abs(a.peak_depth_m - b.peak_depth_m)
    out: dict = {"agreement_columns": int(both.sum()), "reference_detected_columns": int(b.detected.sum())}
    out["agreement_median_m"] = float(np.median(gap[both])) if both.any() else math.nan
    out["agreement_p90_m"] = float(np.percentile(gap[both], 90)) if both.any() else math.nan
    if truth_depth is not None:
        surface = both & np.isfinite(truth_depth)
        out["agreement_surface_columns"] = int(surface.sum())
        out["agreement_surface_median_m"] = float(np.median(gap[surface])) if surface.any() else math.nan
    return out
