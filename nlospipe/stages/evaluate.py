"""``evaluate``: compare a reconstructed volume with the ground truth of a simulated capture.

Metrics (columns are the volume grid's (y, x) columns; "occupied" columns hold a true surface
at their centre (for our simulator: covering at least half of them), "empty" columns are all the
others). The headline numbers, as a user sees them with the default detection:

* ``recall_10cm``: fraction of all occupied columns that are detected with their peak depth
  within 10 cm of the truth;
* ``false_positive_rate``: fraction of the empty columns that are detected;
* ``depth_signed_median_m``: median of ``peak depth - true depth`` over the detected occupied
  columns (a systematic bias shows here; NaN when none is detected).

Further metrics:

* depth error ``|peak depth - true depth|`` over occupied columns: mean, median, 90th
  percentile, fraction within 5 cm and within 15 cm, and the signed mean (bias); all NaN when no
  column is detected (the depth map is empty);
* detection recall: fraction of occupied columns whose confidence reaches the threshold;
  false positives: fraction of empty columns that reach it (and their count);
* lateral edge error: symmetric mean distance (metres) between the boundary columns of
  the true and the detected object masks (each boundary column to the nearest boundary
  column of the other mask);
* albedo error: median of ``|s a - a_true| / a_true`` over occupied, detected columns,
  with the one global scale ``s`` that fits ``a`` to ``a_true`` best in least squares.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError
from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.surface import DEFAULT_RELATIVE, surface_maps, volume_detection
from nlospipe.stores.store import open_store

DEPTH_KEYS = ("depth_mean_m", "depth_median_m", "depth_p90_m", "depth_bias_m", "within_5cm", "within_15cm")
"""Depth-error metrics; NaN when no column is detected (there is no depth map to measure)."""

GOOD_DEPTH_M = 0.10
"""A detected occupied column counts towards ``recall_10cm`` when its depth error is at most this."""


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


def same_columns(a: VoxelGrid, b: VoxelGrid) -> bool:
    """Whether two grids have the same (y, x) columns (their depth sampling may differ)."""
    return (a.shape[1:] == b.shape[1:] and np.allclose(a.origin[:2], b.origin[:2], atol=1e-9)
            and np.allclose(a.voxel_size[:2], b.voxel_size[:2], atol=1e-12))


def truth_for(truth_store, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """Ground truth on ``grid``'s columns: the stored maps if their grid has the same columns, else
    re-derived: for an imported store from the truth file its import read (``settings.truth``; an
    error when that file is gone), for a simulated one from its scene."""
    depth = truth_store.array("truth/depth_m")
    stored = truth_store.metadata.get("grid")
    if depth.shape == grid.shape[1:] and stored is not None and same_columns(VoxelGrid.from_dict(stored), grid):
        return {name: truth_store.array(f"truth/{name}") for name in ("depth_m", "albedo", "coverage")}
    settings = truth_store.settings
    if "truth" in settings:  # imported: its scene name is the file's, not one of our catalogue
        return _imported_truth(truth_store, grid)
    if "scene" not in settings:
        raise NlosError(f"{str(truth_store.path)!r}: its truth grid differs from the volume's and it names no scene")
    from nlospipe.scenes.catalog import build_scene
    from nlospipe.scenes.truth import ground_truth

    volume = truth_store.rig["volume"]
    surfaces = build_scene(settings["scene"], volume["min_corner"], volume["max_corner"], settings.get("seed", 0))
    return ground_truth(surfaces, grid, settings.get("seed", 0))


def _imported_truth(truth_store, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """The truth of an imported store on another grid, from the ``.npz`` its import read."""
    from nlospipe.rig.config import rig_from_dict
    from nlospipe.stages.interchange import load_truth_file

    source = truth_store.settings.get("truth")
    if not source or not Path(source).is_file():
        raise NlosError(f"{str(truth_store.path)!r} holds its truth on the grid it was imported with, and the "
                        f"volume's columns differ; the truth file it was imported from ({source!r}) is not there "
                        f"to re-derive it. Reconstruct at the import's voxel size, or import again with "
                        f"--voxel-size and --truth")
    recorded = truth_store.metadata.get("truth_checksum")  # absent in stores imported before session 12
    if recorded is not None:
        from nlospipe.stages.interchange import file_sha256

        if file_sha256(Path(source)) != recorded:
            raise NlosError(f"the truth file {source!r} has changed since {str(truth_store.path)!r} was imported from "
                            f"it (its checksum differs), so the truth it gives may be another scene's; restore it, "
                            f"or import again with --truth")
    return load_truth_file(source, rig_from_dict(truth_store.rig), grid)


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


GEOMETRY_KEYS = {"wall": None, "camera": None, "volume": None, "laser": ("origin", "spot")}
"""What must agree between a volume's rig and its truth's: the wall, camera, hidden-volume box and
the laser's position and spot (not its power or pulse, which a measurement of the same light
transport may change: ``simulate capture --from-transient``)."""


def check_same_scene_geometry(volume_store, truth_store) -> None:
    """Refuse a truth recorded on another rig's geometry than the volume's input."""
    a, b = volume_store.rig or {}, truth_store.rig or {}
    if not a or not b:
        return
    for section, keys in GEOMETRY_KEYS.items():
        sa, sb = a.get(section) or {}, b.get(section) or {}
        if keys is not None:
            sa, sb = {k: sa.get(k) for k in keys}, {k: sb.get(k) for k in keys}
        if sa != sb:
            raise NlosError(f"the truth {str(truth_store.path)!r} was recorded on another rig than the volume "
                            f"{str(volume_store.path)!r} (their [{section}] settings differ); evaluate against the "
                            f"store the volume was reconstructed from")


def derived_from(store, ancestor_id: str, depth: int = 4) -> bool | None:
    """Whether ``store`` was made from the store with id ``ancestor_id``, following the ``inputs``
    its record names (by their recorded paths, up to ``depth`` generations): True, False, or None
    when an input on the way is no longer where it was (unknown)."""
    unknown = False
    for reference in store.record.get("inputs") or []:
        if reference.get("id") == ancestor_id:
            return True
        if depth <= 1:
            unknown = True
            continue
        try:
            parent = open_store(reference.get("path", ""))
        except NlosError:
            unknown = True
            continue
        if parent.id != reference.get("id"):
            unknown = True  # the path now holds another store
            continue
        found = derived_from(parent, ancestor_id, depth - 1)
        if found:
            return True
        unknown |= found is None
    return None if unknown else False


def evaluate(volume_path: str | Path, truth_path: str | Path, threshold: float | None = None,
             against: str | Path | None = None, relative: float | None = None) -> dict:
    """Metrics of a volume store against the ``truth/`` group of a capture or transient store
    (and, with ``against``, its depth agreement with another volume store on the same grid)."""
    volume_store = open_store(volume_path, "volume")
    truth_store = open_store(truth_path, ("capture", "transient"))
    if not truth_store.has("truth/depth_m"):
        raise NlosError(f"{str(truth_path)!r} holds no ground truth (simulated stores hold it; an imported one "
                        f"does when `import tal` was given --truth)")
    check_same_scene_geometry(volume_store, truth_store)
    grid = VoxelGrid.from_dict(volume_store.metadata["grid"])
    truth = truth_for(truth_store, grid)
    threshold, relative = volume_detection(volume_store, threshold, relative)
    metrics = compare(volume_store.array("volume"), grid, truth["depth_m"], truth["albedo"], truth["coverage"],
                      threshold, relative)
    if against is not None:
        reference = open_store(against, "volume")
        reference_grid = VoxelGrid.from_dict(reference.metadata["grid"])
        if not same_columns(reference_grid, grid):
            raise NlosError(f"{str(against)!r} has other columns than {str(volume_path)!r}; reconstruct both with "
                            f"the same --voxel-size to compare them (their depth sampling may differ)")
        check_same_scene_geometry(reference, truth_store)
        metrics |= agreement(volume_store.array("volume"), reference.array("volume"), grid, truth["depth_m"],
                             threshold, relative, reference_grid)
        metrics["against_is_from_the_truth"] = derived_from(reference, truth_store.id)
    metrics["scene"] = truth_store.settings.get("scene")
    metrics["truth_is_the_input"] = derived_from(volume_store, truth_store.id)
    metrics["seconds_solve"] = volume_store.metadata.get("seconds_solve")
    metrics["seconds_model"] = volume_store.metadata.get("seconds_model")
    return metrics
