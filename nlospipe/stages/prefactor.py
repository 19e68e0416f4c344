"""Store-level pre-factoring: a ``capture`` plus a ``calibration`` store -> a ``transient`` store.

For every valid pixel ``n`` of the capture (row-major order of ``valid``) the measurements
``h_n`` (F x P values, DN, frequency-major then phase) are solved for the transient ``i_n`` with
``h_n = C i_n`` (:mod:`nlospipe.solvers.istep`). Pixels with a saturated measurement or a
non-finite value are *masked*: they are left out of the solve, their transient is written as
0, the optional array ``masked`` flags them and the record lists them; no NaN is propagated.
The per-pixel ``cos^4`` fall-off stays in the transient (reconstruct divides it out).

Noise: the capture's ``variance`` (one frame's variance of ``A - B``) over ``metadata.frames``
gives each measurement's noise variance; it sets the data weights of heide2013 and the reported
chi-square. Geometry: ``wall_points``/``wall_normals`` come from the calibration store when it
holds a calibrated wall map (``geometry="auto"`` or ``"calibration"``), else from the capture's own
measured map (a capture of a transient store), else from the rig.

The output has the layout of ``simulate transient`` (``transient`` (N, T) float32 electrons per
frame per bin, ``time_ns``, ``wall_points``, ``wall_normals``, ``pixel_index``), the capture's
``truth/`` group when present, and ``inputs = [capture, calibration]``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nlospipe import strict
from nlospipe.errors import NlosError
from nlospipe.progress import QUIET
from nlospipe.reconstruction.inputs import GEOMETRIES, read_capture_inputs, signal_warning
from nlospipe.solvers.istep.heide2013 import Heide2013Settings
from nlospipe.stores.schema import OPTIONAL_ARRAYS, TRUTH_ARRAYS
from nlospipe.stores.store import check_output_path, create_store, open_store

METHODS = ("heide2013", "lin2014", "tikhonov")
TIKHONOV_RULES = ("gcv", "discrepancy")
RIG_METADATA_KEYS = ("grid", "signal_constant_e_m2", "ambient_electrons_on_axis", "gain_e_per_dn", "full_scale_dn",
                     "integration_time_ms")
MAX_LISTED_PIXELS = 1000


@dataclass(frozen=True)
class PrefactorSettings:
    """``method`` (heide2013, lin2014, tikhonov); Tikhonov's ``tikhonov_lambda`` (relative to the
    largest singular value of C; None: chosen by ``tikhonov_rule``, gcv or discrepancy); Lin's
    ``kaiser_beta``; heide2013's settings; ``geometry`` (auto, calibration, rig)."""

    method: str = strict.field_spec("tikhonov", choices=METHODS, doc="i-step solver")
    tikhonov_lambda: float | None = strict.field_spec(None, lo=0.0, lo_open=True,
                                                      doc="lambda relative to C's largest singular value "
                                                          "(None: chosen by tikhonov_rule)")
    tikhonov_rule: str = strict.field_spec("gcv", choices=TIKHONOV_RULES, doc="how Tikhonov's lambda is chosen")
    kaiser_beta: float = strict.field_spec(6.0, lo=0.0, doc="lin2014: Kaiser window beta")
    heide: Heide2013Settings = field(default_factory=Heide2013Settings)
    geometry: str = strict.field_spec("auto", choices=GEOMETRIES, doc="where the wall points come from")

    def __post_init__(self):
        strict.check_fields(self)


@dataclass
class PrefactorInput:
    """The arrays the solver needs (valid pixels in row-major order)."""

    correlation: np.ndarray       # (M, T)
    time_ns: np.ndarray
    frequencies_mhz: np.ndarray
    n_phases: int
    pixel_index: np.ndarray       # (N, 2)
    measurements: np.ndarray      # (N, M) float64, masked rows set to 0
    noise_std: np.ndarray | None  # (N, M) or None
    masked: np.ndarray            # (N,) bool
    reasons: dict                 # reason -> count
    wall_points: np.ndarray
    wall_normals: np.ndarray
    geometry_source: str


def load_inputs(capture, calibration, geometry: str = "auto") -> PrefactorInput:
    """Pair the two stores (:func:`nlospipe.reconstruction.inputs.read_capture_inputs`: its checks and its
    choice of wall geometry) and gather the arrays, masking saturated and non-finite pixels."""
    paired = read_capture_inputs(capture, calibration, geometry)
    h = paired.measurements.copy()
    finite = np.isfinite(h).all(axis=1)
    masked = paired.saturated | ~finite
    reasons = {"saturated": int(paired.saturated.sum()), "not finite": int((~finite & ~paired.saturated).sum())}
    h[masked] = 0.0
    noise_std = None
    if paired.variance is not None and paired.frames is not None and paired.frames >= 1:
        var = paired.variance / float(paired.frames)
        good = np.isfinite(var) & (var > 0)
        if good[~masked].any():
            fill = float(np.median(var[good & ~masked[:, None]]))
            noise_std = np.sqrt(np.where(good, var, fill))
    return PrefactorInput(paired.correlation, paired.time_ns, paired.frequencies_mhz, paired.n_phases,
                          paired.pixel_index.astype(np.int32), h, noise_std, masked, reasons, paired.wall_points,
                          paired.wall_normals, paired.geometry_source)


@dataclass
class RecoveryModel:
    """How the transients were recovered, for ``reconstruct``: the time response ``response`` ``A``
    (T, T), ``E[i] ~ A i_true``, and for a linear method its noise gain ``noise_gain``
    ``N = R R^T`` (T, T), ``R`` (T, M) the map from measurements to transients, so white
    measurement noise of variance ``sigma^2`` (DN^2) gives the transient noise covariance
    ``sigma^2 N``. ``noise_gain`` is None for heide2013 (not linear)."""

    response: np.ndarray
    noise_gain: np.ndarray | None = None


def run_method(data: PrefactorInput, settings: PrefactorSettings, progress=QUIET):
    """Solve the usable pixels with the chosen method.

    Returns ``(result, model)``: the :class:`IStepResult` (usable rows only) and the
    :class:`RecoveryModel` (None where the method recovered nothing).
    """
    usable = ~data.masked
    h = data.measurements[usable]
    sd = None if data.noise_std is None else data.noise_std[usable]
    c = data.correlation
    if settings.method == "tikhonov":
        from nlospipe.solvers.istep.tikhonov import tikhonov

        result = tikhonov(c, h, settings.tikhonov_lambda, settings.tikhonov_rule, sd)
        rel = result.info.get("rel_lambda")
        if rel is None or not np.isfinite(rel):
            return result, None
        return result, linear_recovery(lambda m: tikhonov(c, m, rel).transient, c)
    if settings.method == "lin2014":
        from nlospipe.forward.correlation_fit import fit_harmonics
        from nlospipe.solvers.istep.lin2014 import lin2014

        harmonics = fit_harmonics(data.time_ns, c, data.frequencies_mhz, data.n_phases)

        def solve(measurements, noise_std):
            return lin2014(c, measurements, data.frequencies_mhz, data.n_phases, data.time_ns, settings.kaiser_beta,
                           noise_std, harmonics=harmonics)

        return solve(h, sd), linear_recovery(lambda m: solve(m, None).transient, c)
    return _heide2013_with_probes(data, h, sd, settings, progress)


def linear_recovery(recover, correlation: np.ndarray) -> RecoveryModel | None:
    r"""The :class:`RecoveryModel` of a linear method ``recover`` ((n, M) measurements -> (n, T)).

    ``R`` (T, M) is read off by recovering the M unit measurements, ``R = recover(I_M)^T``; then
    ``A = R C`` (what the method makes of one arrival in each bin) and ``N = R R^T``. Exact for a
    linear method; None when ``R`` is zero or not finite.
    """
    c = np.asarray(correlation, np.float64)
    r = np.asarray(recover(np.eye(c.shape[0])), np.float64).T
    if not np.all(np.isfinite(r)) or not np.any(r):
        return None
    return RecoveryModel(r @ c, r @ r.T)


def time_response(transients: np.ndarray, amplitude: float) -> np.ndarray | None:
    r"""The i-step's time response ``A`` (T, T) from its answers to impulse probes.

    Probe ``t`` is the noise-free measurement of one arrival of ``amplitude`` electrons in bin
    ``t``, ``h_t = amplitude C e_t``; ``transients[t]`` is what the method recovered from it, so

    .. math:: A_{k t} = \frac{\hat i_t[k]}{\text{amplitude}}, \qquad
              \mathbb{E}[\hat i] \approx A\, i_\mathrm{true}.

    Used for heide2013 (non-negativity and Huber priors), where it is the response at one
    amplitude, a linearisation; for the linear methods :func:`linear_recovery` gives ``A = R C``
    exactly. Returns None when the response is zero or not finite (nothing recovered).
    """
    a = np.asarray(transients, np.float64).T / amplitude
    if not np.all(np.isfinite(a)) or not np.any(a):
        return None
    return a


def _heide2013_with_probes(data: PrefactorInput, h: np.ndarray, sd: np.ndarray | None, settings: PrefactorSettings,
                           progress):
    """heide2013 on the usable pixels plus one isolated probe pixel per time bin (see :func:`time_response`).

    The probes join the same solve so they share its scale normalisation and noise level; they sit
    below the image, two rows apart, so the spatial prior couples none of them to anything. Their
    amplitude is the typical transient peak (the 99th percentile of the Tikhonov estimate's
    per-pixel maxima, the scale the solver normalises by), their noise level the median of the
    pixels'. The reported residuals are recomputed over the real pixels only.
    """
    from nlospipe.solvers.istep import residual_stats
    from nlospipe.solvers.istep.heide2013 import heide2013
    from nlospipe.solvers.istep.tikhonov import tikhonov

    c = data.correlation
    usable = ~data.masked
    n, n_bins = h.shape[0], c.shape[1]
    peaks = np.maximum(tikhonov(c, h, noise_std=sd).transient, 0.0).max(axis=1) if n else np.zeros(0)
    amplitude = float(np.percentile(peaks, 99)) if n else 0.0
    index = data.pixel_index[usable]
    with_probes = amplitude > 0 and np.isfinite(amplitude)
    if with_probes:
        below = int(data.pixel_index[:, 0].max()) + 2
        probe_index = np.stack([below + 2 * np.arange(n_bins), np.zeros(n_bins, np.int64)], axis=1)
        index = np.concatenate([index, probe_index.astype(index.dtype)])
        h = np.concatenate([h, amplitude * c.T])
        if sd is not None:
            sd = np.concatenate([sd, np.broadcast_to(np.median(sd, axis=0), (n_bins, sd.shape[1]))])
    with progress.task("heide2013 i-step (primal-dual)", total=settings.heide.iterations) as advance:
        def show(record):
            advance(1, status=f"r {record.primal_residual:.2e} s {record.dual_residual:.2e}")

        result = heide2013(c, h, index, settings.heide, sd, show)
    if not with_probes:
        return result, None
    response = time_response(result.transient[n:], amplitude)
    result.transient = result.transient[:n]
    result.relative_residual, result.chi2 = residual_stats(c, h[:n], result.transient,
                                                           None if sd is None else sd[:n])
    result.info["probe_amplitude"] = amplitude
    return result, None if response is None else RecoveryModel(response)


def prefactor(input_path: str | Path, output: str | Path, calibration_path: str | Path | None,
              settings: PrefactorSettings = PrefactorSettings(), overwrite: bool = False, progress=QUIET) -> dict:
    """Recover the transient of every valid pixel and write a ``transient`` store; returns a summary."""
    output = check_output_path(output, overwrite, [p for p in (input_path, calibration_path) if p is not None],
                               "transient")
    if calibration_path is None:
        raise NlosError("prefactor needs --calibration CALIB.zarr (from 'nlospipe calibrate' or "
                        "'nlospipe simulate correlation')")
    t0 = time.perf_counter()
    capture = open_store(input_path, "capture")
    calibration = open_store(calibration_path, "calibration")
    data = load_inputs(capture, calibration, settings.geometry)
    n_masked = int(data.masked.sum())
    if n_masked == len(data.masked):
        raise NlosError(f"{str(input_path)!r}: no usable pixel (all {n_masked} are saturated or not finite)")
    if n_masked:
        detail = ", ".join(f"{count} {why}" for why, count in data.reasons.items() if count)
        progress.note(f"masked {n_masked} of {len(data.masked)} pixels ({detail}); their transient is 0")
    warning = signal_warning(data.measurements[~data.masked],
                             None if data.noise_std is None else data.noise_std[~data.masked] ** 2,
                             1, f"the capture {str(input_path)!r}")
    if warning:
        progress.note(warning)
    t_load = time.perf_counter() - t0
    result, recovery = run_method(data, settings, progress)
    transient = np.zeros((len(data.masked), data.correlation.shape[1]), np.float32)
    values = np.nan_to_num(result.transient, nan=0.0, posinf=0.0, neginf=0.0)
    transient[~data.masked] = values
    progress.note(f"{settings.method}: relative residual {result.relative_residual:.4g}, chi2/measurement "
                  f"{result.chi2:.4g}, {result.seconds:.2f} s")
    if result.converged is False:
        info = result.info

        def _e(key: str) -> str:
            value = info.get(key)
            return "n/a" if value is None else f"{value:.2e}"

        progress.note(f"note: {settings.method} stopped at its limit of {result.iterations} iterations "
                      f"(relative primal residual {_e('primal_residual')}, dual {_e('dual_residual')}; tolerance "
                      f"{settings.heide.tol:g}); raise --iterations to go further")
    masked_list = data.pixel_index[data.masked][:MAX_LISTED_PIXELS].tolist()
    metadata = {k: capture.metadata[k] for k in RIG_METADATA_KEYS if k in capture.metadata} | {
        "source": "prefactor",
        "method": settings.method,
        "relative_residual": result.relative_residual,
        "chi2_per_measurement": result.chi2,
        "converged": result.converged,
        "iterations": result.iterations,
        "seconds_solve": result.seconds,
        "seconds_load": t_load,
        "masked_pixels": n_masked,
        "masked_reasons": data.reasons,
        "masked_pixel_index": masked_list,
        "noise": "capture variance" if data.noise_std is not None else "none",
        "geometry": data.geometry_source,
        "solver": result.info,
        "frames": capture.metadata.get("frames"),
        "correlation_norm": float(np.linalg.norm(data.correlation, 2)),
    }
    with create_store(output, "transient", rig=capture.rig, settings=asdict(settings), inputs=[capture, calibration],
                      metadata=metadata, overwrite=overwrite, extra_specs=OPTIONAL_ARRAYS["transient"]) as out:
        out.put("transient", transient)
        out.put("time_ns", data.time_ns)
        out.put("wall_points", data.wall_points)
        out.put("wall_normals", data.wall_normals)
        out.put("pixel_index", data.pixel_index)
        out.put("masked", data.masked)
        if recovery is not None:
            out.put("resolution", recovery.response)
            if recovery.noise_gain is not None:
                out.put("noise_gain", recovery.noise_gain)
        for name in TRUTH_ARRAYS:
            if capture.has(name):
                out.put(name, capture.array(name))
    return {"output": output, "method": settings.method, "relative_residual": result.relative_residual,
            "chi2": result.chi2, "seconds": result.seconds, "converged": result.converged,
            "iterations": result.iterations, "masked_pixels": n_masked, "geometry": data.geometry_source}
