"""The FISTA non-negative least-squares solver: optimality, scale, empty data, invisible voxels."""

import numpy as np
import pytest
import scipy.optimize

from nlospipe.solvers.linop import MatrixLinop
from nlospipe.solvers.nnls import NNLSSettings, solve_nnls


def _problem(seed=0, rows=60, shape=(2, 3, 4)):
    rng = np.random.default_rng(seed)
    cols = int(np.prod(shape))
    # columns of very different norms, as P's are (1/r^4 fall-off)
    matrix = rng.standard_normal((rows, cols)) * np.logspace(0, -2, cols)[None, :]
    truth = np.where(rng.random(cols) < 0.3, rng.random(cols), 0.0)
    data = matrix @ truth + 0.01 * rng.standard_normal(rows) * np.abs(matrix @ truth).max()
    op = MatrixLinop(matrix.astype(np.float32), oshape=(rows,), ishape=shape, dtype=np.float32)
    norms = np.linalg.norm(matrix, axis=0).reshape(shape)
    return op, matrix, data.astype(np.float32), norms


def test_matches_scipy_nnls():
    op, matrix, data, norms = _problem()
    result = solve_nnls(op, data, norms, NNLSSettings(max_iter=20000, tol=1e-6))
    reference, _ = scipy.optimize.nnls(matrix, data.astype(np.float64))
    residual = np.linalg.norm(matrix @ result.volume.ravel() - data)
    best = np.linalg.norm(matrix @ reference - data)
    assert residual <= best * (1 + 1e-3)
    assert np.all(result.volume >= 0)
    assert result.converged_rounds == [True]


def test_volume_follows_the_data_scale():
    op, _, data, norms = _problem(1)
    settings = NNLSSettings(max_iter=300, l1_weight=0.05)
    base = solve_nnls(op, data, norms, settings).volume
    for factor in (1e-3, 1e3):
        scaled = solve_nnls(op, data * np.float32(factor), norms, settings).volume
        np.testing.assert_allclose(scaled / factor, base, rtol=1e-3, atol=1e-6 * base.max())


def test_empty_data_gives_an_empty_volume():
    op, _, data, norms = _problem(2)
    result = solve_nnls(op, np.zeros_like(data), norms)
    assert not result.volume.any()


def test_voxels_no_data_sees_stay_empty():
    op, matrix, data, norms = _problem(3)
    matrix[:, 5] = 0.0
    norms = np.linalg.norm(matrix, axis=0).reshape(norms.shape)
    op = MatrixLinop(matrix.astype(np.float32), oshape=op.oshape, ishape=op.ishape, dtype=np.float32)
    result = solve_nnls(op, data, norms)
    assert result.volume.ravel()[5] == 0.0


def test_history_reports_residual_and_change():
    op, _, data, norms = _problem(4)
    result = solve_nnls(op, data, norms, NNLSSettings(max_iter=20, tol=0.0))
    assert len(result.history) == 20
    residuals = [h.primal_residual for h in result.history]
    assert residuals[0] == pytest.approx(1.0)  # the first gradient is taken at zero
    assert residuals[-1] < 0.5 * residuals[1]
    assert result.converged_rounds == [False]


def test_the_full_l1_weight_gives_an_empty_volume():
    op, _, data, norms = _problem(6)
    assert not solve_nnls(op, data, norms, NNLSSettings(l1_weight=1.0, max_iter=50)).volume.any()


@pytest.mark.parametrize("bad", [dict(max_iter=0), dict(facet_max_iter=0), dict(tol=-1.0), dict(l1_weight=2.0)])
def test_settings_refuse_nonsense(bad):
    with pytest.raises(ValueError):
        NNLSSettings(**bad)


def test_refuses_non_finite_data():
    op, _, data, norms = _problem(5)
    data[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        solve_nnls(op, data, norms)
