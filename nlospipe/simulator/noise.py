"""PMD two-tap read-out noise: shot noise, read noise, ADC quantisation and saturation.

A PMD pixel sorts its photo-electrons into taps A and B by the reference signal. With
``S`` electrons per frame in total (modulated signal plus unmodulated ambient) and the
correlated difference ``D = sum_t c(t) e(t)`` (``|D| <= S``), the tap means are

    mu_A = (S + D) / 2,    mu_B = (S - D) / 2      [electrons per frame].

Each frame, each tap gets ``Poisson(mu) + Normal(0, sigma_read^2)`` electrons, is
converted to ``round(e / g)`` DN (``g`` = full well / (2^bits - 1) electrons per DN) and
clipped to ``[0, 2^bits - 1]``; a tap at full scale marks the measurement saturated.
The measurement is ``A - B`` in DN, averaged over ``N`` frames.

``N <= EXACT_FRAMES``: every frame is drawn exactly as above.
``N > EXACT_FRAMES``: the sum over frames is drawn at once (``Poisson(N mu)``,
``Normal(0, N sigma_read^2)`` and ``Normal(0, N / 12)`` DN for the rounding), which has
the exact mean and variance of the per-frame model while no tap is clipped; a tap whose
mean plus three standard deviations reaches full scale is flagged saturated and clipped.
"""

from __future__ import annotations

import numpy as np

from nlospipe.forward.taps import TapModel

EXACT_FRAMES = 16
"""Up to this many frames, each frame is drawn individually."""


def _digitise(electrons: np.ndarray, taps: TapModel) -> tuple[np.ndarray, np.ndarray]:
    dn = np.clip(np.rint(electrons / taps.gain_e_per_dn), 0, taps.full_scale_dn)
    return dn, dn >= taps.full_scale_dn


def read_out(total_e: np.ndarray, difference_e: np.ndarray, frames: int, taps: TapModel,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy averaged measurements for arrays of tap totals ``S`` and differences ``D`` (same shape).

    Returns
    -------
    difference_dn : mean over frames of ``A - B``, DN, float64
    intensity_dn : mean over frames of ``A + B``, DN, float64
    variance_dn2 : per-frame variance of ``A - B`` (sample variance when frames are drawn
        one by one and ``frames > 1``; the model variance otherwise), DN^2
    saturated : bool, a tap hit full scale in some frame
    """
    total_e = np.asarray(total_e, float)
    difference_e = np.clip(np.asarray(difference_e, float), -total_e, total_e)
    mean_a = np.maximum(0.5 * (total_e + difference_e), 0.0)
    mean_b = np.maximum(0.5 * (total_e - difference_e), 0.0)
    if frames <= EXACT_FRAMES:
        sum_diff = np.zeros_like(total_e)
        sum_sq = np.zeros_like(total_e)
        sum_int = np.zeros_like(total_e)
        saturated = np.zeros(total_e.shape, bool)
        for _ in range(frames):
            a, sat_a = _digitise(rng.poisson(mean_a) + rng.normal(0.0, taps.read_noise_e, total_e.shape), taps)
            b, sat_b = _digitise(rng.poisson(mean_b) + rng.normal(0.0, taps.read_noise_e, total_e.shape), taps)
            diff = a - b
            sum_diff += diff
            sum_sq += diff**2
            sum_int += a + b
            saturated |= sat_a | sat_b
        mean = sum_diff / frames
        if frames > 1:
            variance = np.maximum(sum_sq - frames * mean**2, 0.0) / (frames - 1)
        else:
            variance = taps.frame_variance_dn2(total_e)
        return mean, sum_int / frames, variance, saturated
    g, sigma = taps.gain_e_per_dn, taps.read_noise_e
    rounding_sd = np.sqrt(frames / 12.0)
    sums = []
    for mu in (mean_a, mean_b):
        electrons = rng.poisson(frames * mu) + rng.normal(0.0, sigma * np.sqrt(frames), mu.shape)
        sums.append(np.clip(electrons / g + rng.normal(0.0, rounding_sd, mu.shape), 0, frames * taps.full_scale_dn))
    saturated = np.zeros(total_e.shape, bool)
    for mu in (mean_a, mean_b):
        saturated |= (mu + 3 * np.sqrt(mu + sigma**2)) / g >= taps.full_scale_dn
    a, b = (s / frames for s in sums)
    return a - b, a + b, taps.frame_variance_dn2(total_e), saturated
