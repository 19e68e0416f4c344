"""The time blur that matches P to a pre-factored transient's resolution."""

from __future__ import annotations

import numpy as np

from nlospipe.forward.pmd import CorrelationLinop
from nlospipe.reconstruction.problem import time_blur_matrix
from nlospipe.solvers.linop import dot_test


def test_blur_conserves_mass_and_has_the_asked_width():
    t = 20.0 + 0.33 * np.arange(199)
    g = time_blur_matrix(t, 2.5)
    np.testing.assert_allclose(g.sum(axis=0), 1.0, rtol=1e-12)
    column = g[:, 100]                      # a sharp arrival in bin 100
    assert column.argmax() == 100
    mean = (column * t).sum()
    sd = np.sqrt((column * (t - mean) ** 2).sum())
    assert abs(mean - t[100]) < 1e-9
    assert abs(sd - 2.5 / 2.3548) < 0.02    # sigma of a 2.5 ns FWHM Gaussian, sampled at 0.33 ns


def test_blur_applied_along_time_passes_the_dot_test():
    t = 20.0 + 0.33 * np.arange(50)
    op = CorrelationLinop(time_blur_matrix(t, 1.5), patches=7)
    assert dot_test(op, np.random.default_rng(2)) < 1e-5


def test_a_blur_far_below_the_bin_width_is_the_identity_without_overflow():
    """A FWHM of 1e-300 ns (a fuzzed --time-blur) squares offsets of 1e300 sigma outside the window."""
    import warnings

    t = np.arange(30) * 0.1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = time_blur_matrix(t, 1e-300)
    np.testing.assert_array_equal(g, np.eye(30))
