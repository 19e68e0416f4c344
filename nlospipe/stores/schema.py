"""Store format v1: which arrays each store kind must hold, with their axes, dtypes and units.

Every store is a zarr 3 directory group. Its root attribute ``nlospipe`` holds the
provenance record (see :mod:`nlospipe.stores.store`); every array carries the
attributes ``axes`` (list of axis names) and ``units``. This table is the single source
of truth for ``docs/stores.md`` and for validation on open.
"""

from __future__ import annotations

from dataclasses import dataclass

SCHEMA_VERSION = 1
"""The store schema version this package writes and the newest it can read."""


@dataclass(frozen=True)
class ArraySpec:
    """One required array: its axes (names, outermost first), numpy dtype kind and units."""

    axes: tuple[str, ...]
    dtype: str
    units: str
    doc: str


KINDS: dict[str, dict[str, ArraySpec]] = {
    "capture": {
        "measurements": ArraySpec(("y", "x", "frequency", "phase"), "float32", "DN",
                                  "PMD difference image (tap A - tap B), averaged over frames"),
        "variance": ArraySpec(("y", "x", "frequency", "phase"), "float32", "DN^2",
                              "variance of one frame's measurement: sample variance for 2-16 frames, the noise model's otherwise"),
        "valid": ArraySpec(("y", "x"), "bool", "", "pixel sees a wall point and is not an invalid border pixel"),
        "saturated": ArraySpec(("y", "x", "frequency", "phase"), "bool", "",
                               "a tap reached ADC full scale in some frame (above 16 frames: predicted within 3 sigma)"),
        "frequencies_mhz": ArraySpec(("frequency",), "float64", "MHz", "modulation frequency of each row"),
        "phases_deg": ArraySpec(("phase",), "float64", "deg", "phase offset of each measurement"),
    },
    "calibration_capture": {
        "measurements": ArraySpec(("delay", "frequency", "phase"), "float32", "DN",
                                  "difference image averaged over the calibration patch, per delay"),
        "intensity": ArraySpec(("delay", "frequency", "phase"), "float32", "DN",
                               "tap sum A + B averaged over the calibration patch, per delay"),
        "saturated_fraction": ArraySpec(("delay", "frequency", "phase"), "float32", "",
                                        "fraction of patch pixels with a saturated tap in some frame"),
        "delays_ns": ArraySpec(("delay",), "float64", "ns", "delay of the light source against the sensor"),
        "frequencies_mhz": ArraySpec(("frequency",), "float64", "MHz", "modulation frequency"),
        "phases_deg": ArraySpec(("phase",), "float64", "deg", "phase offset"),
    },
    "calibration": {
        "correlation": ArraySpec(("measurement", "time"), "float32", "DN per (electron/frame)",
                                 "matrix C of h = C i; row = frequency-major (frequency, phase)"),
        "frequencies_mhz": ArraySpec(("frequency",), "float64", "MHz", "modulation frequency"),
        "phases_deg": ArraySpec(("phase",), "float64", "deg", "phase offset"),
        "time_ns": ArraySpec(("time",), "float64", "ns", "centre of each time bin (total path time)"),
    },
    "transient": {
        "transient": ArraySpec(("pixel", "time"), "float32", "electrons/frame per bin",
                               "time-resolved intensity of each valid wall sample"),
        "time_ns": ArraySpec(("time",), "float64", "ns", "centre of each time bin (total path time)"),
        "wall_points": ArraySpec(("pixel", "xyz"), "float64", "m", "wall point seen by each sample"),
        "wall_normals": ArraySpec(("pixel", "xyz"), "float64", "", "unit wall normal at each sample"),
        "pixel_index": ArraySpec(("pixel", "yx"), "int32", "", "(row, column) of each sample in the camera image"),
    },
    "operator": {
        "data": ArraySpec(("nnz",), "float32", "(electrons/frame) per unit albedo", "CSR values of P"),
        "indices": ArraySpec(("nnz",), "int32", "", "CSR column indices (voxel, flat z-y-x)"),
        "indptr": ArraySpec(("row_plus_one",), "int64", "", "CSR row pointers (row = pixel * T + bin)"),
    },
    "volume": {
        "volume": ArraySpec(("z", "y", "x"), "float32", "albedo-area units", "reconstructed generalised albedo v"),
        "objective": ArraySpec(("iteration",), "float64", "", "objective after each ADMM iteration"),
        "primal_residual": ArraySpec(("iteration",), "float64", "", "||K v - j|| after each iteration"),
        "dual_residual": ArraySpec(("iteration",), "float64", "", "rho ||K^H (j - j_prev)|| after each iteration"),
        "seconds": ArraySpec(("iteration",), "float64", "s", "wall time of each iteration"),
    },
}
"""Required arrays per kind. Stores may hold more (e.g. a capture's ``truth/`` group)."""

TRUTH_ARRAYS: dict[str, ArraySpec] = {
    "truth/depth_m": ArraySpec(("y", "x"), "float32", "m",
                               "distance from the wall plane of the nearest surface per volume column; NaN: empty"),
    "truth/albedo": ArraySpec(("y", "x"), "float32", "", "albedo of that surface; 0 where empty"),
    "truth/coverage": ArraySpec(("y", "x"), "float32", "", "covered fraction of each volume column"),
    "truth/transient": ArraySpec(("pixel", "time"), "float32", "electrons/frame per bin",
                                 "noise-free transient of each valid pixel (row-major order of 'valid')"),
    "truth/occupancy": ArraySpec(("z", "y", "x"), "float32", "",
                                 "fraction of each voxel's column cross-section covered by surface"),
}
"""Ground truth written by ``simulate capture`` (optional group of a capture store)."""
