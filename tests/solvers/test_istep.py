"""Transient recovery from h = C i: the three methods and their behaviour on hard cases (issue 4, item 5).

``C`` is the simulator's binned version of the real measured matrix (paper rig: 442 x 199,
condition number ~8e4), so "badly conditioned" is the real case, not a constructed one.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from nlospipe.forward.correlation import HarmonicCorrelation, true_correlation_matrix
from nlospipe.forward.correlation_fit import fit_harmonics
from nlospipe.solvers.istep.heide2013 import Heide2013Settings, heide2013
from nlospipe.solvers.istep.lin2014 import kaiser_window, lin2014
from nlospipe.solvers.istep.tikhonov import tikhonov

ROWS, COLS = 6, 8


@pytest.fixture(scope="module")
def paper_c(paper_rig):
    return true_correlation_matrix(paper_rig)


@pytest.fixture(scope="module")
def scene(paper_rig):
    """(pixel_index, transients) of a 6 x 8 image: one 2.5 ns pulse per pixel, 600 electrons, smooth in space."""
    time_ns = paper_rig.settings.pmd.time_ns
    rows, cols = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij")
    index = np.stack([rows.ravel(), cols.ravel()], axis=1)
    centre = 40.0 + 0.4 * index[:, 0] + 0.3 * index[:, 1]
    sigma = 2.5 / 2.3548
    pulses = np.exp(-0.5 * ((time_ns[None, :] - centre[:, None]) / sigma) ** 2)
    return index, 600.0 * pulses / pulses.sum(axis=1, keepdims=True)


def blurred_error(estimate, truth, bins=3.2):
    a, b = gaussian_filter1d(estimate, bins, axis=1), gaussian_filter1d(truth, bins, axis=1)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def measurements(c, transients, noise_dn, seed=0):
    h = transients @ c.T
    return h + np.random.default_rng(seed).normal(0.0, noise_dn, h.shape)


def test_tikhonov_equals_least_squares_on_the_augmented_system(paper_c, scene):
    _, transients = scene
    h = measurements(paper_c, transients[:3], 0.5)
    rel = 1e-3
    result = tikhonov(paper_c, h, rel_lambda=rel)
    lam = rel * np.linalg.norm(paper_c, 2)
    augmented = np.vstack([paper_c, lam * np.eye(paper_c.shape[1])])
    for n in range(3):
        rhs = np.concatenate([h[n], np.zeros(paper_c.shape[1])])
        expected = np.linalg.lstsq(augmented, rhs, rcond=None)[0]
        np.testing.assert_allclose(result.transient[n], expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())


def test_tikhonov_gcv_recovers_pulses_up_to_the_pulse_width(paper_c, scene):
    _, transients = scene
    result = tikhonov(paper_c, measurements(paper_c, transients, 0.3))
    assert 1e-7 < result.info["rel_lambda"] < 1.0
    assert blurred_error(result.transient, transients) < 0.35
    assert result.relative_residual < 1.0


def test_lin2014_puts_a_spike_at_its_time_with_the_predicted_peak(paper_rig):
    pmd = paper_rig.settings.pmd
    model = HarmonicCorrelation(pmd.frequencies_mhz, pmd.phases_deg, 0.4, 0.01, harmonics=1)
    c = model.binned(pmd.time_ns, pmd.time_step_ns)
    spike = np.zeros((1, len(pmd.time_ns)))
    spike[0, 90] = 1000.0
    result = lin2014(c, spike @ c.T, pmd.frequencies_mhz, 2, pmd.time_ns, beta=6.0,
                     harmonics=fit_harmonics(pmd.time_ns, c, pmd.frequencies_mhz, 2))
    out = result.transient[0]
    assert out.argmax() == 90
    assert out[90] == pytest.approx(1000.0 * result.info["peak_gain"], rel=0.05)
    assert out.min() < 0                       # zero-filled below the first frequency: negative side lobes
    assert kaiser_window(np.array([0.0, 120.0]), 6.0)[0] == 1.0


def test_heide2013_recovers_pulses_non_negative_and_reports_its_iterations(paper_c, scene):
    index, transients = scene
    h = measurements(paper_c, transients, 0.3)
    sd = np.full(h.shape, 0.3)
    result = heide2013(paper_c, h, index, Heide2013Settings(), sd)
    assert result.transient.min() >= 0
    assert blurred_error(result.transient, transients) < 0.35
    assert result.iterations <= 50 and len(result.info["history"]) == result.iterations
    assert 0.5 < result.chi2 < 3.0              # data term in chi-square units: fits to the noise level


def test_heide2013_says_when_it_did_not_converge(paper_c, scene):
    index, transients = scene
    h = measurements(paper_c, transients, 0.3)
    result = heide2013(paper_c, h, index, Heide2013Settings(iterations=3, tol=1e-6), np.full(h.shape, 0.3))
    assert result.converged is False and result.info["stopped"] == "max_iter" and result.iterations == 3


# ---- hard cases: finite and bounded results -------------------------------------------------

def run_all(c, h, index, freqs, sd=None):
    return {
        "tikhonov": tikhonov(c, h, noise_std=sd),
        "lin2014": lin2014(c, h, freqs, 2, np.arange(c.shape[1]) * 0.33 + 22.44, noise_std=sd,
                           harmonics=fit_harmonics(np.arange(c.shape[1]) * 0.33 + 22.44, c, freqs, 2)),
        "heide2013": heide2013(c, h, index, Heide2013Settings(iterations=20), sd),
    }


def test_zero_signal_gives_zero_transients(paper_c, scene, paper_rig):
    index, _ = scene
    h = np.zeros((len(index), paper_c.shape[0]))
    for name, result in run_all(paper_c, h, index, paper_rig.settings.pmd.frequencies_mhz).items():
        assert np.all(result.transient == 0), name
        assert result.relative_residual == 0.0


def test_rank_deficient_c_missing_frequencies_stays_finite(paper_c, scene, paper_rig):
    index, transients = scene
    c = paper_c.copy()
    c[100:300] = 0.0                                     # 100 frequencies never measured
    h = measurements(c, transients, 0.3)
    h[:, 100:300] = 0.0
    results = run_all(c, h, index, paper_rig.settings.pmd.frequencies_mhz)
    for name, result in results.items():
        assert np.all(np.isfinite(result.transient)), name
        assert np.abs(result.transient).max() < 10 * transients.max(), name
    assert results["heide2013"].info["zero_rows_of_C"] == 200 and results["tikhonov"].info["zero_rows_of_C"] == 200
    assert results["lin2014"].info["zero_filled_frequencies"] == 100


def test_only_three_frequencies_stays_finite(paper_c, scene, paper_rig):
    index, transients = scene
    c = paper_c[:6]
    results = run_all(c, measurements(c, transients, 0.1), index, paper_rig.settings.pmd.frequencies_mhz[:3])
    for name, result in results.items():
        assert np.all(np.isfinite(result.transient)), name


def test_extreme_noise_is_finite_and_bounded(paper_c, scene, paper_rig):
    index, transients = scene
    noise = 1000.0 * np.abs(transients @ paper_c.T).max()
    h = measurements(paper_c, transients, noise)
    sd = np.full(h.shape, noise)
    results = run_all(paper_c, h, index, paper_rig.settings.pmd.frequencies_mhz, sd)
    tik = results["tikhonov"]
    lam = tik.info["lambda"]
    # the Tikhonov filter s / (s^2 + lambda^2) never exceeds 1 / (2 lambda)
    assert np.all(np.linalg.norm(tik.transient, axis=1) <= np.linalg.norm(h, axis=1) / (2 * lam) * (1 + 1e-9))
    for name, result in results.items():
        assert np.all(np.isfinite(result.transient)), name
        assert np.isfinite(result.relative_residual) and np.isfinite(result.chi2), name
    assert results["heide2013"].transient.min() >= 0
