"""Estimating C from a delay sweep: bin means, harmonic fit, ambient removal, rejection, acceptance."""

from __future__ import annotations

import numpy as np
import pytest

from nlospipe.errors import NlosError
from nlospipe.forward import correlation_fit as cf
from nlospipe.forward.correlation import true_correlation_matrix
from nlospipe.forward.taps import TapModel
from nlospipe.simulator import rig_sim
from nlospipe.stages.calibrate import patch_pixels


def test_bin_means_of_a_cosine_match_the_analytic_bin_average():
    tau = np.arange(0.0, 60.0, 0.33)
    f_ghz = 0.05
    values = np.cos(2 * np.pi * f_ghz * tau)[None, :]
    centres = np.arange(5.0, 50.0, 0.33)
    out, covered = cf.bin_means(tau, values, centres, 0.33)
    expected = np.cos(2 * np.pi * f_ghz * centres) * np.sinc(f_ghz * 0.33)
    assert covered.all()
    np.testing.assert_allclose(out[0], expected, atol=1e-6)


def test_bins_outside_the_sweep_are_zero_and_reported():
    tau = np.linspace(10.0, 20.0, 31)
    out, covered = cf.bin_means(tau, np.ones((1, 31)), np.array([5.0, 15.0, 25.0]), 0.33)
    assert covered.tolist() == [False, True, False]
    assert out[0].tolist()[0] == 0.0 and out[0, 2] == 0.0
    assert out[0, 1] == pytest.approx(1.0)


def test_harmonic_fit_recovers_a_synthetic_row_and_its_exact_bin_means():
    tau = np.arange(22.0, 88.0, 0.33)
    f = np.array([30.0, 35.0])
    rows = []
    for fm in f:
        w = 2 * np.pi * fm * 1e-3
        rows.append(0.01 + 0.3 * np.cos(w * tau - 0.4) + 0.05 * np.sin(2 * w * tau + 1.0) + 0.01 * np.cos(4 * w * tau))
    values = np.repeat(np.stack(rows), 2, axis=0)                     # two "phases" per frequency
    fit = cf.fit_harmonics(tau, values, f, 2)
    np.testing.assert_allclose(fit.sample(tau), values, atol=1e-10)
    centres = np.arange(30.0, 80.0, 0.33)
    fine = centres[:, None] + 0.33 * ((np.arange(400) + 0.5) / 400 - 0.5)
    numeric = fit.sample(fine.ravel()).reshape(len(values), len(centres), 400).mean(axis=2)
    np.testing.assert_allclose(fit.binned(centres, 0.33), numeric, atol=1e-6)


def test_rejected_rows_are_interpolated_from_neighbouring_frequencies():
    tau = np.arange(22.0, 88.0, 0.33)
    f = np.arange(40.0, 61.0, 1.0)
    rows = np.stack([np.cos(2 * np.pi * fm * 1e-3 * (tau - 30.0)) * (1 + fm / 100) for fm in f])
    rejected = np.zeros(len(f), bool)
    rejected[10] = True
    fit = cf.fit_harmonics(tau, np.where(rejected[:, None], 0.0, rows), f, 1, rejected)
    assert fit.filled[10] and np.isnan(fit.rms_residual[10])
    err = np.linalg.norm(fit.sample(tau)[10] - rows[10]) / np.linalg.norm(rows[10])
    assert err < 0.01


def test_every_row_rejected_is_an_error():
    with pytest.raises(NlosError, match="every measurement row is rejected"):
        cf.fit_harmonics(np.arange(10.0), np.zeros((2, 10)), np.array([10.0]), 2, np.ones(2, bool))


def _sweep(k=30, f=2, p=2, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(-100, 100, (k, f, p))
    return d, np.full((k, f, p), 3000.0), np.zeros((k, f, p))


def test_sweep_samples_remove_the_ambient_level_and_divide_by_the_gain():
    d, total, sat = _sweep()
    s = cf.sweep_samples(d, total, sat, np.arange(30.0), 10.0, gain_e_per_dn=20.0, full_scale_dn=4095,
                         ambient_dn=1000.0)
    expected = d.reshape(30, -1).T / ((3000.0 - 1000.0) * 20.0)
    np.testing.assert_allclose(s.values, expected)
    np.testing.assert_allclose(s.tau_ns, np.arange(30.0) + 10.0)
    assert not s.rejected.any()


def test_sweep_rows_above_the_saturation_limit_or_saturated_or_not_finite_are_rejected():
    d, total, sat = _sweep()
    d[:, 0, 0] = 0.0
    d[5, 0, 0] = 0.62 * 4095 * 2 - 3000.0       # fuller tap (I + |D|) / 2 at 0.62 of full scale: kept
    total[:, 0, 1] = 3400.0                     # tap (3400 + |D|)/2 stays low, but:
    d[7, 0, 1] = 3400.0                         # -> (3400 + 3400)/2 = 0.83 of full scale: rejected
    sat[3, 1, 0] = 0.1                          # a saturated patch pixel: rejected
    d[2, 1, 1] = np.nan                         # not finite: rejected
    s = cf.sweep_samples(d, total, sat, np.arange(30.0), 0.0, 20.0, 4095, 0.0)
    assert s.rejected.tolist() == [False, True, True, True]
    assert "0.83 of full scale" in s.reasons[1]
    assert "saturated" in s.reasons[2] and "not finite" in s.reasons[3]
    assert np.all(np.isfinite(s.values)) and np.all(s.values[s.rejected] == 0)


def _estimate(rig, frames=500, patch_px=8, seed=0):
    cal = rig_sim.simulate_calibration(rig, frames, seed, patch_px=patch_px)
    taps = TapModel.from_sensor(rig.settings.sensor)
    r0, r1, c0, c1 = cal.patch
    _, times = patch_pixels(rig, {"patch_rows": [r0, r1], "patch_cols": [c0, c1]})
    s = cf.sweep_samples(cal.measurements, cal.intensity, cal.saturated_fraction, cal.delays_ns, times.mean(),
                         taps.gain_e_per_dn, taps.full_scale_dn, cal.ambient_intensity)
    pmd = rig.settings.pmd
    return cal, cf.estimate_correlation(s, pmd.frequencies_mhz, len(pmd.phases_deg), pmd.time_ns, pmd.time_step_ns)


def test_acceptance_paper_rig_500_frames_within_2_percent_of_the_true_matrix(paper_rig):
    _, est = _estimate(paper_rig)
    truth = true_correlation_matrix(paper_rig)
    err = cf.relative_frobenius_error(est.correlation, truth)
    assert err < 0.02, err
    assert 1e4 < est.condition_number < 1e6           # the real matrix: badly conditioned (~5e4)
    assert est.singular_values.shape == (199,) and np.all(np.diff(est.singular_values) <= 0)


def test_without_the_ambient_correction_c_would_be_a_quarter_too_small(small_rig):
    cal, est = _estimate(small_rig, patch_px=2)
    truth = true_correlation_matrix(small_rig)
    # interior bins: the simulator's measured correlation is cut to zero outside its table
    # (22.44-87.78 ns), so its first and last bins are half-empty, which a sweep cannot see
    inner = slice(3, -3)
    assert cf.relative_frobenius_error(est.correlation[:, inner], truth[:, inner]) < 0.002
    taps = TapModel.from_sensor(small_rig.settings.sensor)
    naive = cal.measurements.reshape(len(cal.delays_ns), -1).T / (cal.intensity.reshape(len(cal.delays_ns), -1).T
                                                                 * taps.gain_e_per_dn)
    ratio = np.linalg.norm(naive) / np.linalg.norm(truth)
    assert 0.7 < ratio < 0.8          # signal / (signal + ambient) = 1 - 25,485 / 100,000 on axis


def test_the_harmonic_model_is_smooth_but_rank_poor(small_rig):
    _, est = _estimate(small_rig, patch_px=2)
    truth = true_correlation_matrix(small_rig)
    err = cf.relative_frobenius_error(est.harmonic[:, 3:-3], truth[:, 3:-3])
    assert 0.02 < err < 0.15           # the measured matrix is not exactly 4 harmonics (8.5 % here)
