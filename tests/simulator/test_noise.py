"""PMD read-out noise: statistics of many identical pixels against the documented tap model.

Statistical tolerances
----------------------
Each check draws ``N_ENTRIES`` independent, identically distributed measurements with a fixed
seed (so the test is deterministic) and compares

* a sample mean with its expectation to within 4 standard errors, ``4 sqrt(var / n)``;
* a sample variance ``s^2`` with its expectation ``sigma^2`` to within 4 standard errors of
  ``s^2``, ``4 sqrt((mu4 - sigma^4) / n)`` with ``mu4`` the fourth central moment of one entry.
  Away from the clip limits an entry is a sum of Poisson (mean >= 7000), Gaussian and rounding
  terms, i.e. Gaussian to far better than this tolerance, so ``mu4 = 3 sigma^4`` and the bound is
  ``4 sqrt(2 / n) sigma^2`` (4 % for n = 20000). At zero light the taps are clipped at 0 and far
  from Gaussian, so ``mu4`` is computed exactly from the clipped distribution.

A 4-sigma band is exceeded with probability ~6e-5 per check by chance; a model error of the size
that matters (a missing factor, frames vs frames - 1) is many bands away. The rounding term 2/12
is only 0.5 % of the variance at 20000 electrons, so a low-light case with 10x more entries
(band 1.3 %) checks it separately, where it is 2.5 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import gamma
from scipy.stats import norm

from nlospipe.forward.taps import TapModel
from nlospipe.simulator.noise import EXACT_FRAMES, read_out

N_ENTRIES = 20000
S_E = 20000.0          # electrons per frame in both taps together
D_E = 6000.0           # correlated difference: tap means 13000 and 7000 electrons


@pytest.fixture(scope="module")
def taps():
    """The small rig's sensor, typed in: full well 1e5 e-, 12 bits, read noise 30 e-."""
    return TapModel(gain_e_per_dn=100000.0 / 4095, read_noise_e=30.0, full_scale_dn=4095)


def test_tap_model_from_the_rig_sensor(small_rig, taps):
    assert TapModel.from_sensor(small_rig.settings.sensor) == taps
    # (S + 2 sigma^2) / g^2 + 2/12 by hand for S = 20000 e-
    g = 100000.0 / 4095
    assert taps.frame_variance_dn2(S_E) == pytest.approx((20000 + 2 * 900) / g**2 + 1 / 6, rel=1e-12)


def draw(taps, frames, total=S_E, diff=D_E, n=N_ENTRIES, seed=1):
    return read_out(np.full(n, total), np.full(n, diff), frames, taps, np.random.default_rng(seed))


def normal_variance_band(variance, n=N_ENTRIES):
    return 4 * math.sqrt(2.0 / n) * variance


@pytest.mark.parametrize("frames", [1, 4, 16, 64, 500])
def test_mean_and_variance_of_the_averaged_measurement(taps, frames):
    assert (frames <= EXACT_FRAMES) == (frames in (1, 4, 16))         # both code paths are covered
    mean, intensity, variance, saturated = draw(taps, frames)
    frame_var = taps.frame_variance_dn2(S_E)
    expected_var = frame_var / frames
    se = math.sqrt(expected_var / N_ENTRIES)
    assert abs(mean.mean() - D_E / taps.gain_e_per_dn) < 4 * se
    assert abs(intensity.mean() - S_E / taps.gain_e_per_dn) < 4 * se   # Var(A + B) = Var(A - B)
    assert abs(mean.var(ddof=1) - expected_var) < normal_variance_band(expected_var)
    assert not saturated.any()


@pytest.mark.parametrize("frames", [1, 64])
def test_quantisation_term_is_seen_at_low_light(taps, frames):
    # 1000 e- per tap: 41 DN, sd 1.8 DN (23 sd above the clip at 0); the 2/12 DN^2 is 2.5 % of the variance
    n, total = 200000, 2000.0
    mean, _, _, _ = draw(taps, frames, total=total, diff=0.0, n=n)
    expected = taps.frame_variance_dn2(total) / frames
    without_rounding = (total + 2 * taps.read_noise_e**2) / taps.gain_e_per_dn**2 / frames
    band = normal_variance_band(expected, n)
    assert abs(mean.var(ddof=1) - expected) < band
    assert expected - without_rounding > 1.5 * band       # the test can tell the rounding term is there


@pytest.mark.parametrize("frames", [4, 16])
def test_exact_mode_reports_the_sample_variance_of_one_frame(taps, frames):
    _, _, variance, _ = draw(taps, frames)
    frame_var = taps.frame_variance_dn2(S_E)
    # each entry is a sample variance with frames - 1 degrees of freedom: Var = 2 sigma^4 / (frames - 1)
    band = 4 * frame_var * math.sqrt(2.0 / ((frames - 1) * N_ENTRIES))
    assert abs(variance.mean() - frame_var) < band
    assert np.ptp(variance) > 0                                         # really per entry, not the model


@pytest.mark.parametrize("frames", [1, 64, 500])
def test_single_frame_and_aggregated_modes_report_the_model_variance(taps, frames):
    _, _, variance, _ = draw(taps, frames, n=10)
    np.testing.assert_allclose(variance, taps.frame_variance_dn2(S_E), rtol=1e-12)


def test_variance_falls_as_one_over_frames_across_both_modes(taps):
    v1 = draw(taps, 1)[0].var(ddof=1)
    v500 = draw(taps, 500)[0].var(ddof=1)
    # ratio of two independent sample variances: relative SE sqrt(2/n) each, so 4 sqrt(4/n) on the ratio
    assert abs(v1 / v500 / 500 - 1) < 4 * math.sqrt(4.0 / N_ENTRIES)


def test_saturation_when_the_tap_mean_is_above_full_scale(taps):
    full = taps.full_scale_dn * taps.gain_e_per_dn
    for frames in (4, 100):
        mean, intensity, _, saturated = draw(taps, frames, total=2.5 * full, diff=0.0, n=100)
        assert saturated.all()
        np.testing.assert_array_equal(mean, 0.0)                         # both taps clipped at full scale
        np.testing.assert_array_equal(intensity, 2 * taps.full_scale_dn)


def test_one_saturated_tap_clips_the_difference(taps):
    # tap A mean 125000 e- (above the 100000 e- full scale), tap B 25000 e-
    mean, _, _, saturated = draw(taps, 4, total=150000.0, diff=100000.0, n=2000)
    assert saturated.all()
    g = taps.gain_e_per_dn
    var_b = (25000 + 900) / g**2 + 1 / 12                                # only B still fluctuates
    assert abs(mean.mean() - (taps.full_scale_dn - 25000 / g)) < 4 * math.sqrt(var_b / 4 / 2000)
    assert mean.mean() < 100000.0 / g - 100                                # far below the unclipped D / g


def test_aggregated_saturation_flag_is_mean_plus_three_sigma(taps):
    # per tap: flagged iff (mu + 3 sqrt(mu + sigma_read^2)) / g >= full scale, i.e. mu >= ~99052 e-
    below = draw(taps, 100, total=2 * 98500.0, diff=0.0, n=50)[3]
    above = draw(taps, 100, total=2 * 99500.0, diff=0.0, n=50)[3]
    assert not below.any() and above.all()


def test_results_are_reproducible_from_the_seed(taps):
    for frames in (3, 64):
        first = draw(taps, frames, n=500, seed=42)
        again = draw(taps, frames, n=500, seed=42)
        other = draw(taps, frames, n=500, seed=43)
        for a, b in zip(first, again):
            np.testing.assert_array_equal(a, b)
        assert not np.array_equal(first[0], other[0])


def test_difference_is_limited_to_the_total(taps):
    """|D| > S is unphysical: D is clipped to [-S, S], so tap A gets no light and tap B all of it."""
    frames, total = 500, 10000.0
    mean, _, _, _ = draw(taps, frames, total=total, diff=-3 * total)
    g, sd_dn = taps.gain_e_per_dn, taps.read_noise_e / taps.gain_e_per_dn
    # tap A: a dark tap whose frame sum max(0, Normal(0, F (sd^2 + 1/12))) is clipped at zero
    s_a = math.sqrt(frames * (sd_dn**2 + 1 / 12)) / frames
    mean_a, var_a = s_a / math.sqrt(2 * math.pi), s_a**2 * (0.5 - 0.5 / math.pi)
    var_b = ((total + taps.read_noise_e**2) / g**2 + 1 / 12) / frames
    se = math.sqrt((var_a + var_b) / N_ENTRIES)
    assert abs(mean.mean() - (mean_a - total / g)) < 4 * se


# --- zero light ----------------------------------------------------------------------------------

def clipped_rounded_normal_pmf(sd_dn, kmax=40):
    """pmf of clip(round(Normal(0, sd^2)), 0, inf) on k = 0..kmax: the documented ADC at zero light."""
    k = np.arange(kmax + 1)
    upper = norm.cdf((k + 0.5) / sd_dn)
    lower = np.where(k == 0, 0.0, norm.cdf((k - 0.5) / sd_dn))
    return k, upper - lower


def difference_moments(m1, m2, m3, m4):
    """Variance and 4th central moment of X - Y for X, Y iid with raw moments m1..m4."""
    var = 2 * (m2 - m1**2)
    mu4 = 2 * m4 - 8 * m3 * m1 + 6 * m2**2
    return var, mu4


def test_zero_light_exact_mode_is_read_noise_and_quantisation_clipped_at_zero(taps):
    """No light: each tap is round(Normal(0, sigma_read / g)) clipped at 0 DN (module docstring).

    The unclipped formula ``frame_variance_dn2(0) = 2 sigma^2 / g^2 + 2/12`` does not describe
    these measurements: the ADC's lower clip removes the negative half of the read noise.
    """
    frames = 1
    mean, intensity, _, saturated = draw(taps, frames, total=0.0, diff=0.0)
    k, pmf = clipped_rounded_normal_pmf(taps.read_noise_e / taps.gain_e_per_dn)
    assert pmf.sum() == pytest.approx(1.0, abs=1e-12)
    m1, m2, m3, m4 = ((k**p * pmf).sum() for p in range(1, 5))
    var, mu4 = difference_moments(m1, m2, m3, m4)
    assert abs(mean.mean()) < 4 * math.sqrt(var / N_ENTRIES)
    assert abs(intensity.mean() - 2 * m1) < 4 * math.sqrt(var / N_ENTRIES)   # Var(A+B) = Var(A-B) (iid taps)
    assert abs(mean.var(ddof=1) - var) < 4 * math.sqrt((mu4 - var**2) / N_ENTRIES)
    assert not saturated.any()
    assert var < taps.frame_variance_dn2(0.0)      # the clip really matters here (by about a factor 2)


def test_zero_light_aggregated_mode_is_a_clipped_gaussian_sum(taps):
    """Aggregated: each tap's frame sum is max(0, Normal(0, F (sigma_read^2 / g^2 + 1/12))), divided by F."""
    frames = 64
    mean, intensity, variance, _ = draw(taps, frames, total=0.0, diff=0.0)
    s = math.sqrt(frames * ((taps.read_noise_e / taps.gain_e_per_dn) ** 2 + 1 / 12)) / frames
    # raw moments of max(0, Z), Z ~ N(0, s^2): E|Z|^p / 2 = s^p 2^(p/2) Gamma((p+1)/2) / (2 sqrt(pi))
    m = [s**p * 2 ** (p / 2) * gamma((p + 1) / 2) / (2 * math.sqrt(math.pi)) for p in range(1, 5)]
    var, mu4 = difference_moments(*m)
    assert var == pytest.approx(s**2 * (1 - 1 / math.pi), rel=1e-12)       # the familiar half-normal result
    assert abs(mean.mean()) < 4 * math.sqrt(var / N_ENTRIES)
    assert abs(intensity.mean() - 2 * m[0]) < 4 * math.sqrt(var / N_ENTRIES)
    assert abs(mean.var(ddof=1) - var) < 4 * math.sqrt((mu4 - var**2) / N_ENTRIES)
    np.testing.assert_allclose(variance, taps.frame_variance_dn2(0.0))       # reported: the model
