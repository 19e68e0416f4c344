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
                              "variance of one frame's measurement: sample variance for 2-16 frames, "
                              "the noise model's otherwise"),
        "valid": ArraySpec(("y", "x"), "bool", "", "pixel sees a wall point and is not an invalid border pixel"),
        "saturated": ArraySpec(("y", "x", "frequency", "phase"), "bool", "",
                               "a tap reached ADC full scale in some frame "
                               "(above 16 frames: predicted within 3 sigma)"),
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

OPTIONAL_ARRAYS: dict[str, dict[str, ArraySpec]] = {
    "capture": {
        "wall_points": ArraySpec(("y", "x", "xyz"), "float64", "m",
                                 "measured wall point seen by each pixel (simulate capture --from-transient: the "
                                 "transient's wall samples); NaN: no sample. Overrides the rig's pinhole wall map"),
        "wall_normals": ArraySpec(("y", "x", "xyz"), "float64", "", "unit wall normal at each pixel; NaN: no sample"),
    },
    "calibration_capture": {
        "ambient_intensity": ArraySpec(("frequency", "phase"), "float32", "DN",
                                       "laser-off tap sum A + B averaged over the patch (ambient level)"),
    },
    "calibration": {
        "singular_values": ArraySpec(("singular",), "float64", "DN per (electron/frame)",
                                     "singular values of correlation, descending"),
        "correlation_harmonic": ArraySpec(("measurement", "time"), "float32", "DN per (electron/frame)",
                                          "bin means of the harmonic model (fundamental + 3 harmonics)"),
        "harmonic_coefficients": ArraySpec(("frequency", "phase", "coefficient"), "float64",
                                           "DN per (electron/frame)",
                                           "offset, then Re and Im of alpha_k, k = 1..4, of "
                                           "C(t) = offset + sum_k Re[alpha_k exp(i 2 pi k f (t - t_ref))]"),
        "rejected": ArraySpec(("measurement",), "bool", "",
                              "calibration row rejected (saturated or not finite), filled from the harmonic fit"),
        "wall_points": ArraySpec(("y", "x", "xyz"), "float64", "m",
                                 "calibrated wall point seen by each pixel (world frame); NaN: no wall"),
        "wall_normals": ArraySpec(("y", "x", "xyz"), "float64", "", "unit wall normal at each pixel"),
        "laser_spot": ArraySpec(("xyz",), "float64", "m", "calibrated laser spot on the wall (world frame)"),
        "camera_position": ArraySpec(("xyz",), "float64", "m", "calibrated camera centre (world frame)"),
    },
    "transient": {
        "masked": ArraySpec(("pixel",), "bool", "",
                            "sample masked by prefactor (saturated or non-finite data); its transient is 0"),
        "resolution": ArraySpec(("time", "time"), "float64", "",
                                "the i-step's time response A: A[k, t] is what it recovers in bin k from a unit "
                                "arrival in bin t (recovered i ~ A i_true); reconstruct models i ~ A P v"),
        "noise_gain": ArraySpec(("time", "time"), "float64", "(electrons/frame)^2 per DN^2",
                                "R R^T of a linear i-step R (measurements -> transient): white measurement noise "
                                "of variance s^2 gives the transient noise covariance s^2 R R^T"),
    },
}
"""Arrays a store of a kind may hold beyond the required ones (written by calibrate and prefactor)."""
