"""The preconditioned Chambolle-Pock solver and its proximal maps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar, nnls

from nlospipe.solvers.istep.heide2013 import PairDifference, RowsTimesMatrix, TimeDifference, neighbour_pairs
from nlospipe.solvers.linop import MatrixLinop, Vstack, dot_test
from nlospipe.solvers.primal_dual import ChambollePock, huber, prox_huber_conjugate, prox_squared_distance_conjugate


def test_huber_is_quadratic_then_linear_and_continuous():
    eps = 0.05
    z = np.array([0.0, 0.02, 0.05, 0.3, -0.3])
    np.testing.assert_allclose(huber(z, eps), [0.0, 0.02**2 / 0.1, 0.025, 0.275, 0.275])


@pytest.mark.parametrize("q, sigma", [(0.3, 0.5), (-4.0, 0.1), (2.0, 3.0), (0.01, 10.0)])
def test_prox_of_the_huber_conjugate_matches_brute_force(q, sigma):
    eps = 0.05
    brute = minimize_scalar(lambda p: 0.5 * (p - q) ** 2 / sigma + 0.5 * eps * p**2, bounds=(-1, 1),
                            method="bounded", options={"xatol": 1e-10}).x
    assert prox_huber_conjugate(sigma, np.array(q), eps) == pytest.approx(brute, abs=1e-6)


def test_prox_of_the_squared_distance_conjugate_matches_brute_force():
    rng = np.random.default_rng(0)
    q, b, sigma, w = rng.normal(size=5), rng.normal(size=5), rng.uniform(0.1, 2, 5), 0.7
    got = prox_squared_distance_conjugate(sigma, q, b, w)
    for i in range(5):
        # the lambda is only called by minimize_scalar within this iteration, so reading i late is correct
        brute = minimize_scalar(lambda p: 0.5 * (p - q[i]) ** 2 / sigma[i] + p * b[i] + p * p / (4 * w)).x  # noqa: B023
        assert got[i] == pytest.approx(brute, abs=1e-8)


def test_operators_of_the_i_step_pass_the_dot_test_in_float32():
    rng = np.random.default_rng(1)
    pixels = np.array([[0, 0], [0, 1], [0, 2], [1, 0], [1, 2], [2, 1]])
    (ax, bx), (ay, by) = neighbour_pairs(pixels)
    assert sorted(zip(ax, bx)) == [(0, 1), (1, 2)] and sorted(zip(ay, by)) == [(0, 3), (2, 4)]
    ops = [RowsTimesMatrix(rng.normal(size=(7, 9)), 6), TimeDifference(6, 9, 5.0), PairDifference(ax, bx, 6, 9, 0.3),
           PairDifference(ay, by, 6, 9, 0.3)]
    for op in ops + [Vstack(ops)]:
        assert dot_test(op, rng) < 1e-5


def test_chambolle_pock_solves_nonnegative_least_squares_like_nnls():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(30, 12))
    b = a @ np.maximum(rng.normal(size=12), 0) + 0.1 * rng.normal(size=30)
    op = MatrixLinop(a, dtype=np.float64)
    tau = 1.0 / np.abs(a).sum(axis=0)
    sigma = 1.0 / np.abs(a).sum(axis=1)
    solver = ChambollePock(op, lambda t, v: np.maximum(v, 0),
                           lambda s, q: prox_squared_distance_conjugate(s, q, b, 0.5), tau, sigma,
                           objective=lambda x, kx: 0.5 * np.sum((kx - b) ** 2), tol=1e-7, max_iter=20000)
    result = solver.run()
    expected, _ = nnls(a, b)
    assert result.converged and result.stopped == "converged"
    np.testing.assert_allclose(result.x, expected, atol=1e-4)
    objective = [r.objective for r in result.history]
    assert objective[-1] <= objective[0]


def test_chambolle_pock_says_when_it_stops_at_max_iter():
    a = np.random.default_rng(3).normal(size=(10, 5))
    op = MatrixLinop(a, dtype=np.float64)
    solver = ChambollePock(op, lambda t, v: v, lambda s, q: prox_squared_distance_conjugate(s, q, np.ones(10), 0.5),
                           0.1, 0.1, tol=1e-12, max_iter=3)
    result = solver.run()
    assert not result.converged and result.stopped == "max_iter" and result.iterations == 3
