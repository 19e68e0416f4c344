"""The noise weights of time-resolved transients (``reconstruction/noise_weights.py``) and the weighted
column norms the solvers normalise with."""

import numpy as np
import pytest
import scipy.sparse as sp

from nlospipe.forward.assembly import column_norms
from nlospipe.forward.operator import SparseTransport
from nlospipe.reconstruction.noise_weights import FLOOR_RELATIVE, poisson_weights, resolve_noise_model
from nlospipe.solvers.linop import MatrixLinop


def _pulse_and_tail(n_bins=200):
    """One patch with a bright pulse at bin 50 and a weak plateau from 120 to 180."""
    k = np.arange(n_bins)
    row = 100.0 * np.exp(-0.5 * ((k - 50) / 3.0) ** 2) + np.where((k >= 120) & (k < 180), 4.0, 0.0)
    return np.stack([row, 0.5 * row])


def test_bright_bins_weigh_less_by_the_square_root_of_their_signal():
    data = _pulse_and_tail()
    w = poisson_weights(data, smooth_bins=1e-3)  # (almost) no smoothing: the signal is the data itself
    top = data.max()
    expected = 1.0 / np.sqrt(data + FLOOR_RELATIVE * top)
    np.testing.assert_allclose(w, expected / expected.max(), rtol=1e-5)
    assert w[0, 50] < w[0, 150] < w[0, 10]      # pulse < plateau < empty bins (the floor)
    assert w.max() == pytest.approx(1.0)


def test_weights_do_not_depend_on_the_data_units():
    data = _pulse_and_tail()
    for factor in (1e-6, 1e-3, 1e3):
        np.testing.assert_allclose(poisson_weights(factor * data), poisson_weights(data), rtol=1e-5)


def test_smoothing_keeps_the_weights_from_following_the_noise():
    rng = np.random.default_rng(0)
    clean = _pulse_and_tail()
    noisy = rng.poisson(clean * 50) / 50.0
    # on the plateau the raw samples scatter by ~14 %; the smoothed weights by much less
    plateau = slice(125, 175)
    assert (np.std(poisson_weights(noisy)[0, plateau])
            < 0.5 * np.std(poisson_weights(noisy, smooth_bins=1e-3)[0, plateau]))


def test_data_without_signal_get_uniform_weights():
    assert np.array_equal(poisson_weights(np.zeros((3, 10))), np.ones((3, 10), np.float32))
    assert np.array_equal(poisson_weights(-np.ones((3, 10))), np.ones((3, 10), np.float32))
    with pytest.raises(ValueError, match="patches, bins"):
        poisson_weights(np.ones(10))


@pytest.mark.parametrize(("name", "time_model", "transient", "substeps", "expected"), [
    ("auto", "none", True, 5, "poisson"),
    ("auto", "none", True, 1, "uniform"),     # a PMD rig's resolution (the simulator's exact transients)
    ("auto", "blur", True, 5, "uniform"),
    ("auto", "weighted", True, 5, "uniform"),
    ("auto", "none", False, 5, "uniform"),
    ("uniform", "none", True, 5, "uniform"),
    ("poisson", "blur", True, 1, "poisson"),
])
def test_auto_weighs_time_resolved_transients_only(name, time_model, transient, substeps, expected):
    assert resolve_noise_model(name, time_model, transient, substeps) == expected


def test_an_unknown_noise_model_is_refused():
    with pytest.raises(ValueError, match="poisson, uniform"):
        resolve_noise_model("gauss", "none", True, 5)


def _random_operator(seed=0):
    rng = np.random.default_rng(seed)
    oshape, ishape = (6, 40), (3, 4, 5)
    matrix = sp.random(np.prod(oshape), np.prod(ishape), density=0.05, random_state=seed, format="csr",
                       dtype=np.float32)
    weights = rng.uniform(0.1, 1.0, oshape).astype(np.float32)
    return matrix, oshape, ishape, weights


def test_weighted_column_norms_of_the_sparse_operator_are_exact():
    matrix, oshape, ishape, weights = _random_operator()
    op = SparseTransport(matrix, oshape=oshape, ishape=ishape)
    dense = weights.ravel()[:, None] * matrix.toarray()
    np.testing.assert_allclose(column_norms(op, row_weights=weights).ravel(), np.linalg.norm(dense, axis=0),
                               rtol=1e-5)
    np.testing.assert_allclose(column_norms(op).ravel(), np.linalg.norm(matrix.toarray(), axis=0), rtol=1e-5)


def test_weighted_column_norms_of_other_operators_are_estimated():
    matrix, oshape, ishape, weights = _random_operator(1)
    op = MatrixLinop(matrix.toarray(), oshape=oshape, ishape=ishape, dtype=np.float32)
    exact = np.linalg.norm(weights.ravel()[:, None] * matrix.toarray(), axis=0)
    estimate = column_norms(op, probes=4000, row_weights=weights).ravel()
    live = exact > 0
    np.testing.assert_allclose(estimate[live], exact[live], rtol=0.15)
