"""Store-level calibration: a ``calibration_capture`` (+ optional target images) -> a ``calibration`` store.

Correlation (``nlospipe.forward.correlation_fit`` has the maths):

1. the sweep's patch (``metadata.patch_rows/patch_cols``, else the 8 x 8 pixels at the image
   centre) and the rig's known distances give the time origin: ``t_direct`` = mean over the
   patch pixels of ``(|w_p - l0| + |w_p - c|) / c_light``, so delay ``k`` samples total path
   time ``t_direct + delays_ns[k] (+ time_offset_ns)``;
2. the ambient level to subtract from ``A + B`` is the store's laser-off ``ambient_intensity``
   (else ``--ambient-dn``, else the rig's radiometric ambient model, with a note);
3. ``C = D / ((I - I_dark) g)`` per delay, rows above 0.8 of full scale rejected and filled
   from the harmonic fit, bin means on the rig's time bins, condition number and singular
   spectrum.

Geometry (optional, ``nlospipe.rig.camera_calibration``): per-pixel wall points from target
images or measured points; see :func:`nlospipe.rig.geometry_calibration.calibrate_geometry`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nlospipe import strict
from nlospipe.errors import NlosError
from nlospipe.forward import correlation_fit as cf
from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.progress import QUIET
from nlospipe.rig.compare import check_same_rig
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import wall_map
from nlospipe.stores.schema import OPTIONAL_ARRAYS
from nlospipe.stores.store import check_output_path, create_store, open_store

DEFAULT_PATCH_PX = 8
"""Side of the default calibration patch at the image centre (the simulator's)."""

MODELS = ("measured", "harmonic")


@dataclass(frozen=True)
class CalibrateSettings:
    """Settings of ``nlospipe calibrate``.

    model            "measured" (spline bin means of the sweep) or "harmonic" (fundamental + 3 harmonics)
    saturation_limit rows with a tap above this fraction of ADC full scale are rejected (0.8)
    time_offset_ns   known electronic offset added to every delay, ns
    ambient_dn       laser-off A + B in DN (overrides the store's; None: from the store or the rig model)
    """

    model: str = strict.field_spec("measured", choices=MODELS, doc="C from the sweep itself or its harmonic fit")
    saturation_limit: float = strict.field_spec(cf.SATURATION_LIMIT, lo=0.0, lo_open=True, hi=1.0,
                                                hint="a fraction of full scale: 0.8 is 80 %",
                                                doc="rows with a tap above this fraction of ADC full scale go")
    time_offset_ns: float = strict.field_spec(0.0, unit="ns", doc="known electronic offset added to every delay")
    ambient_dn: float | None = strict.field_spec(None, unit="DN", lo=0.0, doc="laser-off A + B (None: the store's)")

    def __post_init__(self):
        strict.check_fields(self)


def patch_pixels(rig: Rig, metadata: dict) -> tuple[np.ndarray, np.ndarray]:
    """Wall points (P, 3) and direct path times (P,) ns of the sweep's patch pixels."""
    cam = rig.settings.camera
    rows = metadata.get("patch_rows")
    cols = metadata.get("patch_cols")
    if rows is None or cols is None:
        r0, c0 = (cam.height_px - DEFAULT_PATCH_PX) // 2, (cam.width_px - DEFAULT_PATCH_PX) // 2
        rows, cols = (r0, r0 + DEFAULT_PATCH_PX), (c0, c0 + DEFAULT_PATCH_PX)
    (r0, r1), (c0, c1) = rows, cols
    if not (0 <= r0 < r1 <= cam.height_px and 0 <= c0 < c1 <= cam.width_px):
        raise NlosError(f"calibration patch rows {rows} / columns {cols} lie outside the {cam.height_px} x "
                        f"{cam.width_px} image")
    wall = wall_map(rig)
    inside = wall.valid[r0:r1, c0:c1]
    if not inside.any():
        raise NlosError("the calibration patch has no valid pixel")
    points = wall.points[r0:r1, c0:c1][inside]
    s = rig.settings
    times = (np.linalg.norm(points - np.asarray(s.laser.origin, float), axis=1)
             + np.linalg.norm(points - np.asarray(s.camera.position, float), axis=1)) / C_LIGHT_M_PER_NS
    return points, times


def _ambient_level(rig: Rig, store, settings: CalibrateSettings, gain: float, metadata: dict,
                   progress) -> tuple[np.ndarray | float, str]:
    if settings.ambient_dn is not None:
        return float(settings.ambient_dn), "--ambient-dn"
    if store.has("ambient_intensity"):
        return store.array("ambient_intensity").astype(np.float64), "laser-off reading (ambient_intensity)"
    from nlospipe.forward.radiometry import ambient_electrons, vignetting

    cam = rig.settings.camera
    (r0, r1), (c0, c1) = metadata.get("patch_rows", (0, cam.height_px)), metadata.get("patch_cols", (0, cam.width_px))
    level = float(ambient_electrons(rig) * vignetting(rig)[r0:r1, c0:c1].mean() / gain)
    ambient_on = (store.settings or {}).get("ambient", True)
    if not ambient_on:
        level = 0.0
    progress.note(f"note: the calibration capture has no laser-off reading; using the rig's ambient model "
                  f"({level:.1f} DN). Pass --ambient-dn to override.")
    return level, "rig ambient model"


def spectrum_summary(singular_values: np.ndarray, points: int = 8) -> str:
    """A one-line view of the singular spectrum: ``points`` values from the largest to the smallest."""
    s = np.asarray(singular_values)
    index = np.unique(np.linspace(0, len(s) - 1, points).round().astype(int))
    return ", ".join(f"s{i + 1}={s[i]:.3g}" for i in index)


def calibrate(input_path: str | Path, output: str | Path, rig: Rig, settings: CalibrateSettings = CalibrateSettings(),
              geometry_path: str | Path | None = None, overwrite: bool = False, progress=QUIET) -> dict:
    """Estimate ``C`` (and optionally the wall geometry) and write a ``calibration`` store.

    Returns a summary dict (condition number, rejected rows, geometry errors, output path).
    """
    output = check_output_path(output, overwrite, [p for p in (input_path, geometry_path) if p is not None],
                               "calibration")
    if geometry_path is not None:  # its files are read after C is estimated: check them first
        from nlospipe.rig.geometry_calibration import check_geometry_file

        check_geometry_file(geometry_path)
    t0 = time.perf_counter()
    source = open_store(input_path, "calibration_capture")
    check_same_rig(source.rig, rig.to_dict(), f"the calibration capture {str(input_path)!r}", "the --rig file",
                   "pass the rig file the sweep was captured with, or the sweep itself as --rig")
    pmd = rig.settings.pmd
    freqs, phases = source.array("frequencies_mhz"), source.array("phases_deg")
    if freqs.shape != pmd.frequencies_mhz.shape or not np.allclose(freqs, pmd.frequencies_mhz):
        raise NlosError("the calibration capture's frequencies differ from the rig's pmd frequencies")
    if phases.shape != (len(pmd.phases_deg),) or not np.allclose(phases, pmd.phases_deg):
        raise NlosError("the calibration capture's phases differ from the rig's pmd phases")
    measurements = source.array("measurements")
    if measurements.shape[1:] != (len(freqs), len(phases)):
        raise NlosError(f"the calibration capture's measurements have shape {measurements.shape}, expected "
                        f"(delays, {len(freqs)}, {len(phases)})")
    if not np.any(np.nan_to_num(measurements)):
        raise NlosError(f"the calibration capture {str(input_path)!r} is all zero: the sweep saw no modulated light "
                        f"(check the laser, its shutter and the patch in view)")
    from nlospipe.forward.taps import TapModel

    taps = TapModel.from_sensor(rig.settings.sensor)
    meta = source.metadata
    _, direct_times = patch_pixels(rig, meta)
    t_direct = float(direct_times.mean())
    ambient, ambient_source = _ambient_level(rig, source, settings, taps.gain_e_per_dn, meta, progress)
    seen = np.nanmedian(source.array("intensity"))
    if settings.ambient_dn is not None and not settings.ambient_dn < seen:
        raise NlosError(f"--ambient-dn {settings.ambient_dn:g} DN is not below the A + B level the sweep saw with the "
                        f"laser on (median {seen:.4g} DN): the laser-off level must be lower; leave --ambient-dn out "
                        f"to use the capture's own laser-off reading")
    samples = cf.sweep_samples(measurements, source.array("intensity"), source.array("saturated_fraction"),
                               source.array("delays_ns"), t_direct, taps.gain_e_per_dn, taps.full_scale_dn,
                               ambient, settings.saturation_limit, settings.time_offset_ns)
    estimate = cf.estimate_correlation(samples, freqs, len(phases), pmd.time_ns, pmd.time_step_ns, settings.model)
    seconds = time.perf_counter() - t0
    rejected = np.flatnonzero(samples.rejected)
    row_names = [f"{freqs[m // len(phases)]:g} MHz / {phases[m % len(phases)]:g} deg"
                 for m in range(len(samples.rejected))]
    if len(rejected):
        listed = "; ".join(f"{row_names[m]}: {samples.reasons[m]}" for m in rejected[:10])
        more = f" (and {len(rejected) - 10} more)" if len(rejected) > 10 else ""
        progress.note(f"rejected {len(rejected)} of {len(row_names)} calibration rows, filled from the harmonic fit "
                      f"interpolated over frequency: {listed}{more}")
    uncovered = int((~estimate.covered).sum())
    swept = (f"the sweep covers {samples.tau_ns.min():.4g}-{samples.tau_ns.max():.4g} ns, the rig's C "
             f"{pmd.time_ns[0]:.4g}-{pmd.time_ns[-1]:.4g} ns")
    if uncovered == len(pmd.time_ns):
        raise NlosError(f"the sweep reaches none of the rig's {len(pmd.time_ns)} time bins ({swept}), so C would be "
                        f"all zero; check --time-offset (ns, added to every delay) and the rig's [pmd] time "
                        f"window. Nothing was written")
    if uncovered:
        label = "warning" if 2 * uncovered > len(pmd.time_ns) else "note"
        progress.note(f"{label}: the sweep does not reach {uncovered} of {len(pmd.time_ns)} time bins; C is 0 there "
                      f"({swept})")
    progress.note(f"C ({settings.model}): {estimate.correlation.shape[0]} x {estimate.correlation.shape[1]}, "
                  f"condition number {estimate.condition_number:.4g}")
    progress.note(f"singular spectrum: {spectrum_summary(estimate.singular_values)}")

    geometry = None
    if geometry_path is not None:
        from nlospipe.rig.geometry_calibration import calibrate_geometry

        geometry = calibrate_geometry(rig, geometry_path, progress)

    metadata = {
        "source": "calibrate",
        "model": settings.model,
        "condition_number": estimate.condition_number,
        "direct_time_ns": t_direct,
        "capture_direct_time_ns": meta.get("direct_time_ns"),
        "patch_pixels": int(len(direct_times)),
        "direct_time_spread_ns": float(direct_times.max() - direct_times.min()),
        "ambient_source": ambient_source,
        "ambient_dn_mean": float(np.mean(ambient)),
        "gain_e_per_dn": taps.gain_e_per_dn,
        "full_scale_dn": taps.full_scale_dn,
        "rejected_rows": [{"row": int(m), "measurement": row_names[m], "reason": samples.reasons[m]} for m in rejected],
        "uncovered_bins": uncovered,
        "harmonic_t_ref_ns": estimate.fit.t_ref_ns,
        "harmonic_fit_rms_max": float(np.nanmax(estimate.fit.rms_residual)),
        "harmonic_vs_measured_rel_diff": cf.relative_frobenius_error(estimate.harmonic, estimate.measured),
        "seconds": seconds,
    }
    if geometry is not None:
        metadata["geometry"] = geometry.metadata
    with create_store(output, "calibration", rig=rig.to_dict(), settings=asdict(settings)
                      | {"geometry": None if geometry_path is None else str(geometry_path)},
                      inputs=[source], metadata=metadata, overwrite=overwrite,
                      extra_specs=OPTIONAL_ARRAYS["calibration"]) as out:
        out.put("correlation", estimate.correlation)
        out.put("frequencies_mhz", freqs)
        out.put("phases_deg", phases)
        out.put("time_ns", pmd.time_ns)
        out.put("singular_values", estimate.singular_values)
        out.put("correlation_harmonic", estimate.harmonic)
        out.put("harmonic_coefficients", estimate.fit.table())
        out.put("rejected", samples.rejected)
        if geometry is not None:
            for name, value in geometry.arrays.items():
                out.put(name, value)
    return {"output": output, "condition_number": estimate.condition_number, "rejected_rows": len(rejected),
            "singular_values": estimate.singular_values, "geometry": None if geometry is None else geometry.metadata,
            "model": settings.model, "seconds": seconds}
