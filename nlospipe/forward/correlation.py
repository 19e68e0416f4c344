"""The PMD correlation: how a photon arriving at time t contributes to each measurement.

A PMD measurement ``m = (f, phi)`` (modulation frequency, reference phase) of a
transient ``i(t)`` (photo-electrons per frame arriving at time ``t``) is

    h_m = integral c_m(t) i(t) dt,                       (paper Eq. 11, continuous form)

where ``c_m`` is the dimensionless correlation of the sensor's reference with the
light source's waveform (the laser pulse included). Discretised on time bins
``t_k`` of width ``dt`` it becomes ``h = C i`` with ``C[m, k]`` the mean of ``c_m``
over bin ``k`` and ``i_k`` the electrons arriving in bin ``k``.

Two continuous models are provided:

``MeasuredCorrelation``
    The real matrix of the Heide 2013 rig (Lin et al.'s fit, ``calib/correlation``):
    221 frequencies x 199 delays, real part = 0 deg, imaginary = 90 deg. Between its
    samples (0.33 ns apart, at most 1/25 of a period at 120 MHz) it is interpolated
    by a cubic spline in time; outside its delay range it is zero. The laser pulse
    is part of the measurement.
``HarmonicCorrelation``
    ``c_{f,phi}(t) = a / (sum_k k^-2) sum_{k=1..3} k^-2 exp(-(2 pi k f sigma)^2 / 2) cos(2 pi k f t - phi_k)``
    with ``phi_k = k phi`` and ``sigma = FWHM / 2.3548``: a triangle-like reference
    (odd and even harmonics falling as ``k^-2``) convolved with a Gaussian laser pulse,
    whose Fourier transform multiplies harmonic ``k`` by the Gaussian factor.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from nlospipe.errors import SettingsError
from nlospipe.forward.taps import TapModel

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


class CorrelationModel:
    """Continuous correlation ``c_m(t)`` for the measurements (frequency-major, then phase)."""

    frequencies_mhz: np.ndarray
    phases_deg: np.ndarray

    @property
    def measurement_count(self) -> int:
        return len(self.frequencies_mhz) * len(self.phases_deg)

    def sample(self, time_ns: np.ndarray) -> np.ndarray:
        """``c_m(t)`` at the given times, shape (measurements, len(time_ns)), float64."""
        raise NotImplementedError

    def binned(self, time_ns: np.ndarray, step_ns: float, oversample: int = 16) -> np.ndarray:
        """``C[m, k]``: mean of ``c_m`` over bin ``[t_k - dt/2, t_k + dt/2]`` (midpoint rule, ``oversample`` points)."""
        offsets = (np.arange(oversample) + 0.5) / oversample - 0.5
        fine = (np.asarray(time_ns)[:, None] + step_ns * offsets[None, :]).ravel()
        values = self.sample(fine).reshape(self.measurement_count, len(time_ns), oversample)
        return values.mean(axis=2)


class HarmonicCorrelation(CorrelationModel):
    """Synthetic correlation: three harmonics with ``k^-2`` amplitudes times a Gaussian pulse."""

    def __init__(self, frequencies_mhz, phases_deg, contrast: float, pulse_fwhm_ns: float, harmonics: int = 3):
        self.frequencies_mhz = np.asarray(frequencies_mhz, float)
        self.phases_deg = np.asarray(phases_deg, float)
        self.contrast = float(contrast)
        self.sigma_ns = float(pulse_fwhm_ns) / FWHM_PER_SIGMA
        self.harmonics = int(harmonics)
        self._amplitude_sum = sum(k**-2.0 for k in range(1, self.harmonics + 1))

    def sample(self, time_ns):
        t = np.asarray(time_ns, float)[None, None, :]
        f_ghz = self.frequencies_mhz[:, None, None] * 1e-3
        phi = np.radians(self.phases_deg)[None, :, None]
        out = np.zeros((len(self.frequencies_mhz), len(self.phases_deg), t.shape[-1]))
        for k in range(1, self.harmonics + 1):
            envelope = np.exp(-0.5 * (2 * np.pi * k * f_ghz * self.sigma_ns) ** 2) / k**2
            out += envelope * np.cos(2 * np.pi * k * f_ghz * t - k * phi)
        return self.contrast / self._amplitude_sum * out.reshape(self.measurement_count, -1)


class MeasuredCorrelation(CorrelationModel):
    """The measured correlation matrix, spline-interpolated in time, zero outside its range."""

    def __init__(self, frequencies_mhz, tau_ns, correlation_complex, scale: float = 1.0):
        self.frequencies_mhz = np.asarray(frequencies_mhz, float)
        self.phases_deg = np.array([0.0, 90.0])
        self.tau_ns = np.asarray(tau_ns, float)
        corr = np.asarray(correlation_complex) * scale
        rows = np.stack([corr.real, corr.imag], axis=1).reshape(-1, corr.shape[1])  # (F*2, T)
        self._spline = CubicSpline(self.tau_ns, rows, axis=1, extrapolate=False)

    @classmethod
    def from_file(cls, path, frequencies_mhz=None, peak: float | None = None) -> "MeasuredCorrelation":
        """Load ``correlation``, ``frequencies_mhz`` and ``tau_ns`` from an .npz file.

        With ``peak`` given, the whole file's matrix is scaled so that its largest
        magnitude (over all frequencies, phases and delays) equals ``peak`` (the sensor's
        demodulation contrast): the file's units are arbitrary.

        With ``frequencies_mhz`` given, only those rows are kept; each must be one of
        the file's frequencies (to 1 kHz), otherwise a :class:`SettingsError` names it.
        """
        try:
            data = np.load(path)
            corr, freqs, tau = data["correlation"], data["frequencies_mhz"], data["tau_ns"]
        except (OSError, KeyError, ValueError) as exc:
            raise SettingsError(f"correlation file {str(path)!r}: {exc}") from exc
        if frequencies_mhz is not None:
            wanted = np.asarray(frequencies_mhz, float)
            index = np.abs(freqs[None, :] - wanted[:, None]).argmin(axis=1)
            missing = np.abs(freqs[index] - wanted) > 1e-3
            if missing.any():
                raise SettingsError(
                    f"pmd: frequency {wanted[missing][0]:g} MHz is not in the measured correlation "
                    f"({freqs.min():g}-{freqs.max():g} MHz in {freqs[1] - freqs[0]:g} MHz steps)")
        scale = 1.0 if peak is None else peak / max(np.abs(corr.real).max(), np.abs(corr.imag).max())
        if frequencies_mhz is not None:
            corr, freqs = corr[index], freqs[index]
        return cls(freqs, tau, corr, scale)

    def sample(self, time_ns):
        values = self._spline(np.asarray(time_ns, float))
        return np.nan_to_num(values, nan=0.0)


OVERSAMPLE = 10
"""Fine sub-bins per rig time bin (0.033 ns, 1 cm of path, on the paper rig) where C is binned."""


def correlation_for_rig(rig) -> CorrelationModel:
    """The simulator's correlation model named by ``rig.settings.pmd.correlation``."""
    pmd = rig.settings.pmd
    if pmd.correlation == "harmonic":
        return HarmonicCorrelation(pmd.frequencies_mhz, pmd.phases_deg, rig.settings.sensor.demodulation_contrast,
                                   rig.settings.laser.pulse_fwhm_ns)
    if tuple(pmd.phases_deg) != (0.0, 90.0):
        raise SettingsError("pmd.phases_deg must be [0, 90] with correlation = 'measured'")
    return MeasuredCorrelation.from_file(rig.resolve(pmd.correlation_file), pmd.frequencies_mhz,
                                         peak=rig.settings.sensor.demodulation_contrast)


def true_correlation_matrix(rig) -> np.ndarray:
    """The exact binned ``C`` (M, T) in DN per electron: bin means of ``c_m`` over the rig's bins / gain."""
    pmd = rig.settings.pmd
    taps = TapModel.from_sensor(rig.settings.sensor)
    return correlation_for_rig(rig).binned(pmd.time_ns, pmd.time_step_ns, OVERSAMPLE) / taps.gain_e_per_dn
