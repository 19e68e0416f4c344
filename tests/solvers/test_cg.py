"""Conjugate gradients on tiny problems with known solutions."""

from __future__ import annotations

import numpy as np
import pytest

from nlospipe.solvers.cg import CGInfo, cg, conjugate_gradient
from nlospipe.solvers.linop import Identity, Linop, MatrixLinop, Multiply, Sum


def spd_matrix(rng, n, cond=100.0):
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = np.geomspace(1.0, cond, n)
    return (q * eig) @ q.T


class Counting(Linop):
    """Wraps an operator and counts forward calls."""

    def __init__(self, op):
        super().__init__(op.oshape, op.ishape, op.dtype)
        self.op = op
        self.calls = 0

    def _forward(self, x):
        self.calls += 1
        return self.op.forward(x)

    def _adjoint(self, y):
        return self.op.adjoint(y)


@pytest.mark.parametrize("n, cond", [(1, 1.0), (5, 10.0), (20, 1e3), (40, 1e2)])
def test_spd_against_numpy_solve_float64(n, cond):
    rng = np.random.default_rng(n)
    a = spd_matrix(rng, n, cond)
    b = rng.standard_normal(n)
    op = Counting(MatrixLinop(a))
    x, info = conjugate_gradient(op, b, tol=1e-12, max_iter=5 * n)
    ref = np.linalg.solve(a, b)
    assert isinstance(info, CGInfo)
    assert info.converged and info.relative_residual <= 1e-12
    np.testing.assert_allclose(x, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    # the reported residual is the true one (to rounding)
    true_rel = np.linalg.norm(b - a @ x) / np.linalg.norm(b)
    assert true_rel <= 1e-10
    assert info.iterations <= 5 * n and op.calls == info.iterations  # no x0: one A p per iteration
    assert x.dtype == np.float64


def test_few_distinct_eigenvalues_converge_in_that_many_steps():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.standard_normal((30, 30)))
    a = (q * np.repeat([1.0, 4.0, 9.0], 10)) @ q.T  # 3 distinct eigenvalues
    b = rng.standard_normal(30)
    x, info = conjugate_gradient(MatrixLinop(a), b, tol=1e-10, max_iter=30)
    assert info.converged and info.iterations <= 4
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-8)


def test_spd_float32_with_shaped_operator():
    """A = 0.5 I + diag(w) on a (3, 4, 5) volume, in float32 (the v-step shape)."""
    rng = np.random.default_rng(2)
    w = rng.random((3, 4, 5)).astype(np.float32) * 3
    op = Sum([Multiply((3, 4, 5), 0.5), Multiply((3, 4, 5), w)])
    b = rng.standard_normal((3, 4, 5)).astype(np.float32)
    x, info = cg(op, b, tol=1e-6, max_iter=200)
    assert info.converged
    assert x.shape == (3, 4, 5) and x.dtype == np.float32
    np.testing.assert_allclose(x, b / (0.5 + w), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("m, n", [(30, 8), (12, 12)])
def test_normal_equation_against_lstsq(m, n):
    rng = np.random.default_rng(m + n)
    a = rng.standard_normal((m, n))
    b = rng.standard_normal(m)
    A = MatrixLinop(a)
    x, info = conjugate_gradient(A.N, A.adjoint(b), tol=1e-12, max_iter=10 * n)
    ref, *_ = np.linalg.lstsq(a, b, rcond=None)
    assert info.converged
    np.testing.assert_allclose(x, ref, rtol=1e-7, atol=1e-9)


def test_regularised_normal_equation_float32():
    """(A^T A + mu I) x = A^T b, the ADMM v-step, against the dense solve."""
    rng = np.random.default_rng(9)
    a = rng.standard_normal((50, 20)).astype(np.float32)
    b = rng.standard_normal(50).astype(np.float32)
    mu = 0.3
    A = MatrixLinop(a)
    op = A.N + Multiply((20,), mu)
    x, info = conjugate_gradient(op, A.adjoint(b), tol=1e-6, max_iter=100)
    a64 = a.astype(np.float64)
    ref = np.linalg.solve(a64.T @ a64 + mu * np.eye(20), a64.T @ b)
    assert info.converged and x.dtype == np.float32
    np.testing.assert_allclose(x, ref, rtol=1e-4, atol=1e-5)


def test_warm_start_from_the_solution_returns_immediately():
    rng = np.random.default_rng(3)
    a = spd_matrix(rng, 10)
    x_true = rng.standard_normal(10)
    b = a @ x_true
    op = Counting(MatrixLinop(a))
    x, info = conjugate_gradient(op, b, x0=x_true, tol=1e-8)
    assert info.iterations == 0 and info.converged
    assert op.calls == 1  # only the initial residual
    np.testing.assert_allclose(x, x_true, rtol=1e-12)


def test_warm_start_near_the_solution_needs_fewer_iterations():
    rng = np.random.default_rng(4)
    a = spd_matrix(rng, 40, cond=1e3)
    b = rng.standard_normal(40)
    ref = np.linalg.solve(a, b)
    _, cold = conjugate_gradient(MatrixLinop(a), b, tol=1e-10, max_iter=400)
    x, warm = conjugate_gradient(MatrixLinop(a), b, x0=ref + 1e-6 * rng.standard_normal(40),
                                 tol=1e-10, max_iter=400)
    assert warm.converged and cold.converged
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(x, ref, rtol=1e-7)


def test_zero_rhs_returns_zero_without_applying_the_operator():
    op = Counting(MatrixLinop(np.eye(4) * 2.0))
    x, info = conjugate_gradient(op, np.zeros(4), x0=np.ones(4))
    np.testing.assert_array_equal(x, np.zeros(4))
    assert info == CGInfo(0, 0.0, True)
    assert op.calls == 0


def test_max_iter_zero_returns_the_warm_start():
    a = np.diag([1.0, 2.0, 3.0])
    x0 = np.array([0.5, -1.0, 2.0])
    x, info = conjugate_gradient(MatrixLinop(a), np.ones(3), x0=x0, max_iter=0)
    np.testing.assert_allclose(x, x0, rtol=1e-15)
    assert info.iterations == 0 and not info.converged
    assert info.relative_residual == pytest.approx(np.linalg.norm(np.ones(3) - a @ x0) / np.sqrt(3))


@pytest.mark.parametrize("scale", [1e-30, 1e30])
def test_scale_of_b_does_not_matter(scale):
    rng = np.random.default_rng(5)
    a = spd_matrix(rng, 8).astype(np.float32)
    b = rng.standard_normal(8).astype(np.float32)
    x1, i1 = conjugate_gradient(MatrixLinop(a), b, tol=1e-5)
    xs, is_ = conjugate_gradient(MatrixLinop(a), (b * np.float32(scale)).astype(np.float32), tol=1e-5)
    assert i1.converged and is_.converged and np.all(np.isfinite(xs))
    np.testing.assert_allclose(xs / scale, x1, rtol=1e-4, atol=1e-5 * np.abs(x1).max())


@pytest.mark.parametrize("a, b", [
    (np.diag([1.0, -1.0]), np.array([1.0, 1.0])),        # indefinite: p^T A p = 0 at step 0
    (-np.eye(3), np.ones(3)),                            # negative definite
    (np.zeros((3, 3)), np.ones(3)),                      # singular: A p = 0
    (np.diag([2.0, -1.0, 1.0]), np.array([1.0, 2.0, 0.5])),  # indefinite, breaks down later
])
def test_non_spd_breakdown_reports_not_converged_without_nans(a, b):
    x, info = conjugate_gradient(MatrixLinop(a), b, tol=1e-10, max_iter=50)
    assert not info.converged
    assert np.all(np.isfinite(x)) and np.isfinite(info.relative_residual)
    assert info.iterations < 50


def test_shape_and_argument_errors():
    op = MatrixLinop(np.eye(3))
    with pytest.raises(ValueError, match="square"):
        conjugate_gradient(MatrixLinop(np.ones((3, 2))), np.ones(3))
    with pytest.raises(ValueError, match="b has shape"):
        conjugate_gradient(op, np.ones(4))
    with pytest.raises(ValueError, match="x0 has shape"):
        conjugate_gradient(op, np.ones(3), x0=np.ones(2))
    with pytest.raises(ValueError, match="not finite"):
        conjugate_gradient(op, np.array([1.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="non-negative"):
        conjugate_gradient(op, np.ones(3), tol=-1.0)
    with pytest.raises(ValueError, match="non-negative"):
        conjugate_gradient(Identity(3, np.float64), np.ones(3), max_iter=-1)
