"""Reading a stage's inputs: a capture paired with its calibration, and the checks on what it holds.

``prefactor`` and ``reconstruct`` (and the benchmarks through them) read a capture together with a
calibration; :func:`read_capture_inputs` is the one place that pairs them: which checks apply
(same rig, frequencies, phases, a usable C) and which wall geometry wins (a calibrated wall map,
then the capture's own, then the rig's). :func:`signal_warning` says when a capture holds no signal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import NlosError, SettingsError
from nlospipe.rig.compare import check_same_rig
from nlospipe.rig.config import Rig, rig_from_dict
from nlospipe.rig.geometry import WallMap, valid_pixel_mask, wall_map

NOISE_ONLY_Z2 = 1.5
"""A capture whose mean ``(h / sigma)^2`` is below this holds hardly more than noise: an empty scene
reads 1.26-1.29 (``simulate capture --scene empty``, 10 frames, small and paper rigs; 1 would be
pure white noise), the small rig's letters at 0.192 of its exposure 1.9, at full exposure 5.4,
the paper rig's letters 7.6."""


def signal_warning(measurements: np.ndarray, variance: np.ndarray | None, frames, label: str) -> str | None:
    """A warning when a capture's ``measurements`` (N, M) DN hold no signal: all zero, or (with the
    store's one-frame ``variance`` and ``frames``) a mean ``(h / sigma)^2`` below :data:`NOISE_ONLY_Z2`."""
    usable = np.isfinite(measurements)
    if not np.any(measurements[usable]):
        return f"warning: {label} is all zero: there is no signal to reconstruct"
    if variance is None or not isinstance(frames, (int, float)) or frames < 1:
        return None
    var = variance / float(frames)
    good = usable & np.isfinite(var) & (var > 0)
    if not good.any():
        return None
    z2 = float(np.mean(measurements[good] ** 2 / var[good]))
    if z2 < NOISE_ONLY_Z2:
        return (f"warning: {label} is hardly above its noise (mean (h / sigma)^2 = {z2:.2f}; noise alone reads "
                f"about 1.3): the result will show mostly noise. Check the laser, the exposure and the frames")
    return None


GEOMETRIES = ("auto", "calibration", "rig")
"""Which wall geometry a capture's pixels take (:func:`read_capture_inputs`)."""

SAME_RIG_HINT = "calibrate on the rig the capture was taken with"


@dataclass
class CaptureInputs:
    """A capture paired with its calibration, for the stages that read both (``prefactor``,
    ``reconstruct``, the benchmarks). Pixels are the capture's valid ones, in row-major order.

    ``correlation`` C (M, T), dimensionless per electron in DN (M = frequencies x phases, frequency
    major); ``time_ns`` (T,) its bins; ``measurements`` (N, M) DN as stored (saturated ones
    included: ``saturated`` (N,) flags a pixel with any); ``variance`` (N, M) one frame's variance
    of ``A - B`` in DN^2, or None where the capture records none; ``frames`` averaged per
    measurement (None if not recorded); ``wall`` the wall map the pixels are seen through and
    ``wall_points`` / ``wall_normals`` (N, 3) its points (m) and unit normals for the pixels;
    ``geometry_source`` says whose map that is: ``calibration`` (a calibrated wall map),
    ``capture`` (the capture's own measured map: ``simulate capture --from-transient``) or ``rig``
    (the rig file's nominal geometry)."""

    rig: Rig
    correlation: np.ndarray
    time_ns: np.ndarray
    frequencies_mhz: np.ndarray
    n_phases: int
    pixel_index: np.ndarray
    measurements: np.ndarray
    saturated: np.ndarray
    variance: np.ndarray | None
    frames: int | float | None
    wall: WallMap
    wall_points: np.ndarray
    wall_normals: np.ndarray
    geometry_source: str


def stored_wall_map(rig: Rig, store) -> WallMap | None:
    """The wall map a store holds (``wall_points`` / ``wall_normals``, (height, width, 3), NaN where no
    pixel): a capture of a transient store (``simulate capture --from-transient``) or a calibration
    with a calibrated geometry (``calibrate --geometry``); None when it holds none."""
    if not store.has("wall_points"):
        return None
    expected = (rig.settings.camera.height_px, rig.settings.camera.width_px, 3)
    points = store.array("wall_points").astype(np.float64)
    normals = store.array("wall_normals").astype(np.float64) if store.has("wall_normals") else None
    if points.shape != expected or normals is None or normals.shape != expected:
        got = (points.shape, None if normals is None else normals.shape)
        raise NlosError(f"{str(store.path)!r}: its wall_points / wall_normals must both have shape {expected}, "
                        f"got {got[0]} and {got[1]}")
    valid = valid_pixel_mask(rig) & np.isfinite(points).all(axis=-1) & np.isfinite(normals).all(axis=-1)
    return WallMap(points, normals, valid)


def capture_geometry(rig: Rig, capture, calibration, geometry: str = "auto") -> tuple[WallMap, str]:
    """The wall map a capture's pixels are seen through, and whose it is (``calibration``,
    ``capture`` or ``rig``): with ``auto`` the calibration's calibrated map wins where it holds one;
    ``calibration`` requires it; otherwise (``auto`` without one, or ``rig``) the capture's own
    measured map where it has one (a capture of a transient store), else the rig's nominal map."""
    if geometry not in GEOMETRIES:
        raise SettingsError(f"geometry must be one of {', '.join(GEOMETRIES)}, got {geometry!r}")
    if geometry in ("auto", "calibration"):
        wall = stored_wall_map(rig, calibration)
        if wall is not None:
            return wall, "calibration"
        if geometry == "calibration":
            raise NlosError(f"the calibration {str(calibration.path)!r} holds no wall geometry (calibrate with "
                            f"--geometry)")
    wall = stored_wall_map(rig, capture)
    return (wall, "capture") if wall is not None else (wall_map(rig), "rig")


def read_capture_inputs(capture, calibration, geometry: str = "auto") -> CaptureInputs:
    """Check that ``capture`` and ``calibration`` (open stores) belong together and gather what the
    stages need. Checks, each refused with a message naming the stores: the same rig
    (:func:`nlospipe.rig.compare.check_same_rig`), the same frequencies and phases, a correlation
    matrix of shape (frequencies x phases, time bins), finite and not all zero. Geometry:
    :func:`capture_geometry`. Every valid pixel of the capture must have a wall point in the map
    used (``reconstruct`` used to drop such pixels silently; ``prefactor`` refused them)."""
    check_same_rig(capture.rig, calibration.rig, f"the capture {str(capture.path)!r}",
                   f"the calibration {str(calibration.path)!r}", SAME_RIG_HINT)
    freqs, cal_freqs = capture.array("frequencies_mhz"), calibration.array("frequencies_mhz")
    if freqs.shape != cal_freqs.shape or not np.allclose(freqs, cal_freqs):
        raise NlosError(f"mismatched frequencies: the capture has {len(freqs)}, the calibration {len(cal_freqs)} "
                        f"(or different values)")
    phases, cal_phases = capture.array("phases_deg"), calibration.array("phases_deg")
    if phases.shape != cal_phases.shape or not np.allclose(phases, cal_phases):
        raise NlosError("mismatched phases between the capture and the calibration")
    correlation = calibration.array("correlation").astype(np.float64)
    if not np.any(np.nan_to_num(correlation)):
        raise NlosError(f"the calibration {str(calibration.path)!r} has an all-zero C: it maps no time bin to the "
                        f"measurements (a sweep that missed the rig's time window?); calibrate again")
    time_ns = calibration.array("time_ns")
    if correlation.shape != (len(freqs) * len(phases), len(time_ns)):
        raise NlosError(f"the calibration's correlation has shape {correlation.shape}, expected "
                        f"({len(freqs) * len(phases)}, {len(time_ns)})")
    if not np.all(np.isfinite(correlation)):
        raise NlosError(f"the calibration {str(calibration.path)!r} has non-finite values in its correlation matrix")
    rig = rig_from_dict(capture.rig)
    wall, source = capture_geometry(rig, capture, calibration, geometry)
    rows, cols = np.nonzero(capture.array("valid"))
    points, normals = wall.points[rows, cols], wall.normals[rows, cols]
    if not (np.isfinite(points).all() and np.isfinite(normals).all()):
        whose = {"calibration": "the calibrated wall map", "capture": "the capture's wall map",
                 "rig": "the rig's wall map"}[source]
        raise NlosError(f"{whose} has no wall point for some valid pixel of the capture {str(capture.path)!r}")
    count = len(rows)
    measurements = capture.array("measurements")[rows, cols].reshape(count, -1).astype(np.float64)
    saturated = capture.array("saturated")[rows, cols].reshape(count, -1).any(axis=1)
    variance = None
    if capture.has("variance"):
        variance = capture.array("variance")[rows, cols].reshape(count, -1).astype(np.float64)
    frames = capture.metadata.get("frames")
    return CaptureInputs(rig, correlation, time_ns, freqs, len(phases), np.stack([rows, cols], axis=1).astype(np.int64),
                         measurements, saturated, variance, frames if isinstance(frames, (int, float)) else None,
                         wall, points, normals, source)
