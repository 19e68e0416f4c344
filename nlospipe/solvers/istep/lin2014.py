r"""Lin et al. 2014: transients from multi-frequency ToF by a windowed inverse Fourier transform.

Fundamental of ``C``
--------------------
Each row ``m = (f, phi)`` of ``C`` is fitted with the harmonic model of
:mod:`nlospipe.forward.correlation_fit`; its fundamental is ``Re[alpha_m exp(i w (t - t_ref))]``,
``w = 2 pi f``. Keeping only it (Lin et al.'s model),

.. math::

    h_{f,\phi} = \sum_t C_{f,\phi}(t) i(t) \approx \operatorname{Re}[\alpha_{f,\phi} \hat I_f],
    \qquad \hat I_f = \sum_t i(t) e^{i w (t - t_\mathrm{ref})},

so each frequency gives the spectrum sample ``I^_f`` from its phases by least squares
(``P`` real equations ``[Re alpha, -Im alpha] [Re I^; Im I^] = h``; for phases 0 and 90 deg this is
the division of the complex measurement by the calibrated fundamental).

Inverse transform
-----------------
On the measured band ``f_0 .. f_max`` (spacing ``df``; nothing below ``f_0``: zero-filled),

.. math::

    i(t_k) \approx 2\,\Delta t\,\Delta f
    \sum_j W(f_j)\,\operatorname{Re}[\hat I_{f_j} e^{-i w_j (t_k - t_\mathrm{ref})}],

the band-limited inverse (``dt`` the bin width, ns; ``df`` in GHz) with the Kaiser window
``W(f) = I0(beta sqrt(1 - (f / f_max)^2)) / I0(beta)`` tapering towards ``f_max``. A spike of
``q`` electrons becomes a pulse of peak ``q * 2 dt df sum_j W_j`` and width about ``1 / f_max``
(about 10 ns of path time at 120 MHz); the missing low frequencies give it negative side lobes
and zero mean. Fast, linear, and blind to the harmonics and the offset of ``C``.
"""

from __future__ import annotations

import time

import numpy as np

from nlospipe.errors import NlosError
from nlospipe.solvers.istep import IStepResult, residual_stats


def kaiser_window(frequencies_mhz: np.ndarray, beta: float) -> np.ndarray:
    """``I0(beta sqrt(1 - (f / f_max)^2)) / I0(beta)`` (1 at DC, ``1 / I0(beta)`` at ``f_max``)."""
    f = np.asarray(frequencies_mhz, float)
    x = np.clip(1.0 - (f / f.max()) ** 2, 0.0, 1.0)
    return np.i0(beta * np.sqrt(x)) / np.i0(beta)


def lin2014(correlation: np.ndarray, measurements: np.ndarray, frequencies_mhz: np.ndarray, n_phases: int,
            time_ns: np.ndarray, beta: float = 6.0, noise_std: np.ndarray | None = None, *, harmonics) -> IStepResult:
    """Transients (N, T) from measurements (N, M) by Lin et al.'s method (module docstring).

    ``harmonics`` is the harmonic fit of ``correlation``'s rows on ``time_ns``
    (:func:`nlospipe.forward.correlation_fit.fit_harmonics`, a ``HarmonicFit``: ``alpha`` (M, H)
    complex and ``t_ref_ns``); the caller fits it, since the fit is the measurement model's."""
    t0 = time.perf_counter()
    c = np.asarray(correlation, np.float64)
    h = np.asarray(measurements, np.float64)
    freqs = np.asarray(frequencies_mhz, float)
    time_ns = np.asarray(time_ns, float)
    n_freq = len(freqs)
    if c.shape[0] != n_freq * n_phases:
        raise NlosError(f"C has {c.shape[0]} rows, expected {n_freq} frequencies x {n_phases} phases")
    if n_phases < 2:
        raise NlosError("the Fourier method needs at least two phases per frequency")
    fit = harmonics
    alpha = fit.alpha[:, 0].reshape(n_freq, n_phases)
    pinv = np.zeros((n_freq, 2, n_phases))
    conditioning = np.zeros(n_freq)
    for j in range(n_freq):
        a = np.stack([alpha[j].real, -alpha[j].imag], axis=1)            # (P, 2)
        sv = np.linalg.svd(a, compute_uv=False)
        conditioning[j] = sv[-1] / sv[0] if sv[0] > 0 else 0.0
        if sv[-1] > 1e-12 * max(sv[0], 1e-300):                          # else no usable fundamental: zero-filled
            pinv[j] = np.linalg.pinv(a)
    sol = np.einsum("nfp,fkp->nfk", h.reshape(h.shape[0], n_freq, n_phases), pinv)     # least squares per frequency
    spectrum = sol[..., 0] + 1j * sol[..., 1]
    window = kaiser_window(freqs, beta)
    df_ghz = float(np.median(np.diff(freqs))) * 1e-3 if n_freq > 1 else freqs[0] * 1e-3
    dt = float(np.median(np.diff(time_ns)))
    w = 2 * np.pi * freqs * 1e-3
    kernel = np.exp(-1j * w[:, None] * (time_ns[None, :] - fit.t_ref_ns)) * window[:, None]   # (F, T)
    transient = 2.0 * dt * df_ghz * np.real(spectrum @ kernel)
    rel, chi2 = residual_stats(c, h, transient, noise_std)
    info = {"kaiser_beta": beta, "df_mhz": df_ghz * 1e3, "t_ref_ns": fit.t_ref_ns,
            "fundamental_min_over_max": float(np.abs(alpha).min() / max(np.abs(alpha).max(), 1e-300)),
            "peak_gain": float(2.0 * dt * df_ghz * window.sum()),
            "zero_filled_frequencies": int((conditioning <= 1e-12).sum())}
    return IStepResult(transient, rel, chi2, time.perf_counter() - t0, None, 0, info)
