r"""Estimating the PMD correlation matrix ``C`` from a calibration delay sweep (arrays only, no I/O).

The sweep
---------
A wall patch is lit directly by the laser; for each electronic delay ``delta_k`` of the source
against the sensor reference, and each measurement ``m = (f, phi)``, the camera records the
patch means of the tap difference ``D_{k,m} = A - B`` and the tap sum ``I_{k,m} = A + B`` (DN).
Light from patch pixel ``p`` has the direct path time ``t_p = (|w_p - l0| + |w_p - c|) / c_light``
(laser origin ``l0``, wall point ``w_p``, camera ``c``), so delay ``k`` emulates an arrival at the
total path time

    tau_k = t_direct + delta_k + t_offset,        t_direct = mean_p t_p          [ns]

(``t_offset``: an optional known electronic offset, 0 for the simulator). With ``S_k`` signal
electrons per frame per pixel arriving at ``tau_k`` (paper Eq. 11 with a single arrival),

    D_{k,m} = S_k c_m(tau_k) / g,      I_{k,m} = (S_k + a) / g

where ``c_m`` is the dimensionless correlation (difference of the taps over the modulated light),
``g`` the tap gain (electrons per DN) and ``a`` the unmodulated ambient electrons per frame.
``a`` is removed with a laser-off reading ``I_dark = a / g`` (DN), so

    c_m(tau_k) = D_{k,m} / (I_{k,m} - I_dark,m),
    C_m(tau_k) = c_m(tau_k) / g = D_{k,m} / ((I_{k,m} - I_dark,m) g)     [DN per electron].

Dividing by the gain turns the dimensionless ratio into the units of ``h = C i``: one electron
arriving at time ``tau`` adds on average ``c_m(tau)`` electrons to ``A - B``, i.e. ``c_m(tau) / g``
DN. Dividing per delay (rather than by one intensity per row) also cancels slow drift of the
laser power during the sweep.

From samples to bins
--------------------
``C[m, j]`` is the *mean* of ``C_m`` over time bin ``j`` (``[t_j - dt/2, t_j + dt/2]``), as in
``h = C i`` with ``i_j`` the electrons arriving in bin ``j``. The samples ``C_m(tau_k)`` are
interpolated by a cubic spline in ``tau`` whose exact integral over each bin gives the bin mean
(``bin_means``). The spline is extended by at most one bin beyond the swept range (a cubic
extrapolation over a fraction of a bin); bins further out are set to zero and reported.

Harmonic model
--------------
Per measurement row, a least-squares fit of a fundamental plus three harmonics,

    C_m(t) ~ o_m + sum_{k=1..4} Re[ alpha_{m,k} exp(i 2 pi k f_m (t - t_ref)) ],

with ``alpha = a - i b`` for the real basis ``a cos + b sin``; ``t_ref`` is the middle of the swept
range (it keeps the coefficients' phases slowly varying with frequency). Its bin means are
analytic: bin averaging multiplies harmonic ``k`` by ``sinc(k f dt) = sin(pi k f dt) / (pi k f dt)``.

Rejected rows
-------------
A row (one measurement ``m`` over all delays) is rejected when, at any delay, the fuller tap
``(I + |D|) / 2`` of the patch mean exceeds ``saturation_limit`` (0.8) of ADC full scale, any patch
pixel saturated (``saturated_fraction > 0``), or a value is not finite. A rejected row carries no
usable data: it is filled from the harmonic model of the same phase index, its coefficients
interpolated in frequency (magnitude and unwrapped phase, linearly) from the accepted rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from nlospipe.errors import NlosError

HARMONICS = 4
"""Fundamental plus three harmonics."""

SATURATION_LIMIT = 0.8
"""Calibration rows with a tap above this fraction of ADC full scale are rejected (capture tool)."""


@dataclass
class SweepSamples:
    """``C_m(tau_k)`` sampled by a sweep: ``values`` (M, K) DN per electron at times ``tau_ns`` (K,)."""

    tau_ns: np.ndarray
    values: np.ndarray
    rejected: np.ndarray                 # (M,) bool
    reasons: dict = field(default_factory=dict)  # row -> text


def sweep_samples(measurements: np.ndarray, intensity: np.ndarray, saturated_fraction: np.ndarray,
                  delays_ns: np.ndarray, direct_time_ns: float, gain_e_per_dn: float, full_scale_dn: float,
                  ambient_dn: np.ndarray | float, saturation_limit: float = SATURATION_LIMIT,
                  time_offset_ns: float = 0.0) -> SweepSamples:
    """Turn a sweep into samples of ``C_m(tau)`` (module docstring), rejecting saturated rows.

    Parameters
    ----------
    measurements, intensity, saturated_fraction
        (K delays, F, P) patch means of ``A - B`` and ``A + B`` (DN) and the saturated fraction.
    delays_ns
        (K,) source delays, ns.
    direct_time_ns
        Mean direct path time of the patch pixels (from the rig geometry), ns.
    gain_e_per_dn, full_scale_dn
        Tap gain (electrons per DN) and ADC full scale (DN).
    ambient_dn
        Laser-off ``A + B`` (DN): a scalar or one value per measurement, shape (F, P).
    saturation_limit
        Fraction of full scale above which a row is rejected.
    time_offset_ns
        Known electronic offset added to every delay.
    """
    k, n_freq, n_phase = measurements.shape
    d = np.asarray(measurements, np.float64).reshape(k, -1).T          # (M, K)
    total = np.asarray(intensity, np.float64).reshape(k, -1).T
    sat = np.asarray(saturated_fraction, np.float64).reshape(k, -1).T
    dark = np.broadcast_to(np.asarray(ambient_dn, np.float64), (n_freq, n_phase)).reshape(-1)[:, None]
    signal_dn = total - dark
    rejected = np.zeros(d.shape[0], bool)
    reasons: dict[int, str] = {}
    finite = np.isfinite(d).all(axis=1) & np.isfinite(total).all(axis=1) & np.isfinite(sat).all(axis=1)
    with np.errstate(invalid="ignore"):
        tap = 0.5 * (total + np.abs(d))
        peak = np.where(finite, np.nanmax(np.where(np.isfinite(tap), tap, -np.inf), axis=1), np.inf)
        sat_any = np.where(finite, (sat > 0).any(axis=1), True)
        weak = np.where(finite, (signal_dn <= 0).any(axis=1), True)
    for m in range(d.shape[0]):
        if not finite[m]:
            reasons[m] = "not finite"
        elif sat_any[m]:
            reasons[m] = "saturated pixels in the patch"
        elif peak[m] > saturation_limit * full_scale_dn:
            reasons[m] = f"tap at {peak[m] / full_scale_dn:.2f} of full scale (limit {saturation_limit:g})"
        elif weak[m]:
            reasons[m] = "no signal above the laser-off level"
        else:
            continue
        rejected[m] = True
    with np.errstate(invalid="ignore", divide="ignore"):
        values = d / (signal_dn * gain_e_per_dn)
    values[rejected] = 0.0
    tau = np.asarray(delays_ns, np.float64) + direct_time_ns + time_offset_ns
    order = np.argsort(tau)
    if np.any(np.diff(tau[order]) <= 0):
        raise NlosError("calibration sweep: two delays give the same time; delays must be distinct")
    return SweepSamples(tau[order], values[:, order], rejected, reasons)


def bin_means(tau_ns: np.ndarray, values: np.ndarray, time_ns: np.ndarray, step_ns: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Bin means of the cubic spline through ``values`` (M, K) at ``tau_ns`` over bins ``time_ns +- step/2``.

    The spline is used up to one bin beyond the sampled range; bins wholly outside that are zero.
    Returns ``(C (M, T), covered (T,) bool)``.
    """
    if len(tau_ns) < 4:
        raise NlosError("calibration sweep: at least 4 delays are needed")
    spline = CubicSpline(tau_ns, values, axis=1, extrapolate=True)
    anti = spline.antiderivative()
    lo_lim, hi_lim = tau_ns[0] - step_ns, tau_ns[-1] + step_ns
    lo = np.clip(np.asarray(time_ns) - step_ns / 2, lo_lim, hi_lim)
    hi = np.clip(np.asarray(time_ns) + step_ns / 2, lo_lim, hi_lim)
    out = (anti(hi) - anti(lo)) / step_ns
    covered = hi > lo
    out[:, ~covered] = 0.0
    return out, covered


def _basis(frequency_mhz: float, t_ns: np.ndarray, t_ref_ns: float, harmonics: int) -> np.ndarray:
    """Columns ``[1, cos(k w t'), sin(k w t') for k = 1..harmonics]`` with ``t' = t - t_ref``."""
    w = 2.0 * np.pi * frequency_mhz * 1e-3          # rad per ns
    tp = np.asarray(t_ns, float) - t_ref_ns
    cols = [np.ones_like(tp)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(k * w * tp), np.sin(k * w * tp)]
    return np.stack(cols, axis=1)


@dataclass
class HarmonicFit:
    """Per-row harmonic coefficients: ``offset`` (M,), ``alpha`` (M, H) complex, ``t_ref_ns``.

    ``C_m(t) = offset_m + sum_k Re[alpha_{m,k} exp(i 2 pi k f_m (t - t_ref))]`` (DN per electron).
    ``filled`` marks rows whose coefficients were interpolated, not fitted.
    """

    frequencies_mhz: np.ndarray      # (F,)
    n_phases: int
    offset: np.ndarray
    alpha: np.ndarray
    t_ref_ns: float
    filled: np.ndarray
    rms_residual: np.ndarray         # (M,) fit residual RMS, DN per electron (NaN for filled rows)

    def row_frequency(self) -> np.ndarray:
        return np.repeat(self.frequencies_mhz, self.n_phases)

    def sample(self, t_ns: np.ndarray) -> np.ndarray:
        """``C_m(t)`` at times ``t_ns``, (M, len(t))."""
        return self._evaluate(np.asarray(t_ns, float), None)

    def binned(self, time_ns: np.ndarray, step_ns: float) -> np.ndarray:
        """Exact bin means over ``time_ns +- step/2``: harmonic ``k`` times ``sinc(k f dt)``."""
        return self._evaluate(np.asarray(time_ns, float), step_ns)

    def _evaluate(self, t: np.ndarray, step_ns: float | None) -> np.ndarray:
        f = self.row_frequency()[:, None] * 1e-3
        out = np.repeat(self.offset[:, None], len(t), axis=1).astype(np.float64)
        for k in range(1, self.alpha.shape[1] + 1):
            phase = np.exp(1j * 2 * np.pi * k * f * (t[None, :] - self.t_ref_ns))
            factor = 1.0 if step_ns is None else np.sinc(k * f * step_ns)
            out += factor * np.real(self.alpha[:, k - 1][:, None] * phase)
        return out

    def table(self) -> np.ndarray:
        """Real table (F, P, 1 + 2H): offset, then Re and Im of alpha_k (for the calibration store)."""
        parts = [self.offset[:, None]]
        for k in range(self.alpha.shape[1]):
            parts += [self.alpha[:, k].real[:, None], self.alpha[:, k].imag[:, None]]
        return np.concatenate(parts, axis=1).reshape(len(self.frequencies_mhz), self.n_phases, -1)


def fit_harmonics(tau_ns: np.ndarray, values: np.ndarray, frequencies_mhz: np.ndarray, n_phases: int,
                  rejected: np.ndarray | None = None, harmonics: int = HARMONICS) -> HarmonicFit:
    """Least-squares harmonic fit of every accepted row; rejected rows interpolated in frequency.

    Parameters
    ----------
    tau_ns, values
        Sample times (K,) and samples (M, K) of ``C_m``, rows frequency-major then phase.
    frequencies_mhz
        (F,) with ``M = F * n_phases``.
    rejected
        (M,) rows without usable data.
    """
    frequencies_mhz = np.asarray(frequencies_mhz, float)
    m_rows = values.shape[0]
    if m_rows != len(frequencies_mhz) * n_phases:
        raise ValueError("values must have len(frequencies) * n_phases rows")
    rejected = np.zeros(m_rows, bool) if rejected is None else np.asarray(rejected, bool)
    if rejected.all():
        raise NlosError("calibration: every measurement row is rejected (saturated or not finite); "
                        "lower the light level and capture again")
    t_ref = 0.5 * (tau_ns[0] + tau_ns[-1])
    offset = np.zeros(m_rows)
    alpha = np.zeros((m_rows, harmonics), complex)
    rms = np.full(m_rows, np.nan)
    row_f = np.repeat(frequencies_mhz, n_phases)
    for m in np.flatnonzero(~rejected):
        basis = _basis(row_f[m], tau_ns, t_ref, harmonics)
        coef, *_ = np.linalg.lstsq(basis, values[m], rcond=None)
        offset[m] = coef[0]
        alpha[m] = coef[1::2] - 1j * coef[2::2]
        rms[m] = float(np.sqrt(np.mean((basis @ coef - values[m]) ** 2)))
    delay = group_delay(row_f[~rejected], alpha[~rejected, 0], frequencies_mhz) if rejected.any() else 0.0
    for p in range(n_phases):
        rows = np.arange(p, m_rows, n_phases)
        good = rows[~rejected[rows]]
        bad = rows[rejected[rows]]
        if len(bad) == 0:
            continue
        if len(good) == 0:
            good = np.flatnonzero(~rejected)       # no row of this phase: borrow the others
        fg, fb = row_f[good], row_f[bad]
        offset[bad] = np.interp(fb, fg, offset[good])
        for k in range(1, harmonics + 1):
            # remove the phase ramp of the waveform's delay, interpolate, put it back
            ramp_g = np.exp(-1j * 2 * np.pi * k * fg * 1e-3 * delay)
            base = alpha[good, k - 1] * ramp_g
            magnitude = np.interp(fb, fg, np.abs(base))
            phase = np.interp(fb, fg, np.unwrap(np.angle(base)))
            alpha[bad, k - 1] = magnitude * np.exp(1j * phase) * np.exp(1j * 2 * np.pi * k * fb * 1e-3 * delay)
    return HarmonicFit(frequencies_mhz, n_phases, offset, alpha, float(t_ref), rejected.copy(), rms)


def group_delay(row_frequency_mhz: np.ndarray, fundamental: np.ndarray, frequencies_mhz: np.ndarray) -> float:
    """Delay ``tau`` (ns, relative to ``t_ref``) whose phase ramp ``exp(i 2 pi f tau)`` best explains the fundamentals.

    ``argmax_tau |sum_m alpha_m exp(-i 2 pi f_m tau)|`` over ``|tau| < 1 / (2 df)`` (``df`` the frequency
    step: the range without aliasing), on a 0.05 ns grid then refined. Rejected rows are filled after
    removing this ramp, so that what is interpolated varies slowly with frequency.
    """
    freqs = np.asarray(frequencies_mhz, float)
    if len(freqs) < 2 or len(fundamental) == 0:
        return 0.0
    df_ghz = float(np.min(np.diff(np.unique(freqs)))) * 1e-3
    half = 0.5 / df_ghz
    f = np.asarray(row_frequency_mhz, float) * 1e-3

    def power(tau):
        return np.abs(np.exp(-1j * 2 * np.pi * np.outer(tau, f)) @ fundamental)

    grid = np.arange(-half, half, 0.05)
    best = float(grid[np.argmax(np.concatenate([power(g) for g in np.array_split(grid, max(1, len(grid) // 2000))]))])
    fine = np.linspace(best - 0.05, best + 0.05, 101)
    return float(fine[np.argmax(power(fine))])


def singular_spectrum(correlation: np.ndarray) -> tuple[np.ndarray, float]:
    """Singular values (descending) of ``C`` and its condition number ``s_max / s_min`` (inf if singular)."""
    s = np.linalg.svd(np.asarray(correlation, np.float64), compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    return s, cond


@dataclass
class CorrelationEstimate:
    """The result of :func:`estimate_correlation`."""

    correlation: np.ndarray          # (M, T) DN per electron, the chosen model
    measured: np.ndarray             # (M, T) from the samples (rejected rows filled from the harmonic fit)
    harmonic: np.ndarray             # (M, T) the harmonic model's bin means
    fit: HarmonicFit
    samples: SweepSamples
    covered: np.ndarray              # (T,) bins inside the sweep (+- one bin)
    singular_values: np.ndarray
    condition_number: float
    model: str


def estimate_correlation(samples: SweepSamples, frequencies_mhz: np.ndarray, n_phases: int,
                         time_ns: np.ndarray, step_ns: float, model: str = "measured") -> CorrelationEstimate:
    """``C`` on the rig's bins from sweep samples: ``model`` ``"measured"`` (spline bin means) or ``"harmonic"``."""
    if model not in ("measured", "harmonic"):
        raise ValueError(f"model must be 'measured' or 'harmonic', got {model!r}")
    fit = fit_harmonics(samples.tau_ns, samples.values, frequencies_mhz, n_phases, samples.rejected)
    measured, covered = bin_means(samples.tau_ns, samples.values, time_ns, step_ns)
    harmonic = fit.binned(time_ns, step_ns)
    harmonic[:, ~covered] = 0.0
    measured[samples.rejected] = harmonic[samples.rejected]
    chosen = measured if model == "measured" else harmonic
    s, cond = singular_spectrum(chosen)
    return CorrelationEstimate(chosen, measured, harmonic, fit, samples, covered, s, cond, model)


def relative_frobenius_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """``||estimate - truth||_F / ||truth||_F``."""
    return float(np.linalg.norm(estimate - truth) / np.linalg.norm(truth))
