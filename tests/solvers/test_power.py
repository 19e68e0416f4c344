"""Power method for ||A||^2 against numpy's spectral norm."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nlospipe.solvers.gradient import GradientXY
from nlospipe.solvers.linop import Compose, MatrixLinop, Multiply, Vstack
from nlospipe.solvers.power import operator_norm_squared


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("seed, shape", [(0, (20, 15)), (1, (8, 30)), (2, (40, 40)), (3, (1, 6)), (4, (50, 3))])
def test_random_matrices_against_numpy_norm(seed, shape, dtype):
    a = np.random.default_rng(seed).standard_normal(shape).astype(dtype)
    ref = np.linalg.norm(a.astype(np.float64), 2) ** 2
    est = operator_norm_squared(MatrixLinop(a), rng=seed)  # default iterations and tol
    assert est == pytest.approx(ref, rel=1e-3)
    assert est <= ref * (1 + 1e-5)  # a Rayleigh quotient: a lower bound up to rounding


def test_default_settings_on_a_matrix_with_a_clear_gap():
    rng = np.random.default_rng(7)
    u, _ = np.linalg.qr(rng.standard_normal((30, 30)))
    v, _ = np.linalg.qr(rng.standard_normal((20, 20)))
    s = np.linspace(1.0, 2.0, 20)
    s[0] = 3.0
    a = (u[:, :20] * s) @ v.T
    assert operator_norm_squared(MatrixLinop(a), rng=0) == pytest.approx(9.0, rel=1e-3)


def test_gradient_xy_against_dense_norm_and_closed_form():
    shape = (3, 6, 5)
    op = GradientXY(shape, np.float64)
    dense = np.stack([op.forward(e.reshape(shape)).ravel() for e in np.eye(op.isize)], axis=1)
    ref = np.linalg.norm(dense, 2) ** 2
    closed = 4 * math.sin(math.pi * 5 / 12) ** 2 + 4 * math.sin(math.pi * 4 / 10) ** 2
    assert ref == pytest.approx(closed, rel=1e-12)
    est = operator_norm_squared(op, iterations=2000, tol=1e-9, rng=1)
    assert est == pytest.approx(ref, rel=1e-3)
    assert est <= 8.0


def test_stacked_operator_k_of_the_paper():
    """K = [Dx; Dy; theta W] as in Alg. 1: its norm^2 from the power method vs the dense one."""
    shape = (2, 4, 4)
    rng = np.random.default_rng(3)
    w = rng.random(shape) * 2
    k = Vstack([GradientXY(shape, np.float64), Multiply(shape, w, np.float64)])
    dense = np.stack([k.forward(e.reshape(shape)) for e in np.eye(k.isize)], axis=1)
    ref = np.linalg.norm(dense, 2) ** 2
    assert operator_norm_squared(k, iterations=3000, tol=1e-10, rng=0) == pytest.approx(ref, rel=1e-3)


def test_zero_operator_and_scaling():
    assert operator_norm_squared(MatrixLinop(np.zeros((4, 3)))) == 0.0
    a = np.random.default_rng(0).standard_normal((10, 6))
    base = operator_norm_squared(MatrixLinop(a), iterations=500, tol=1e-12, rng=0)
    scaled = operator_norm_squared(Compose([Multiply((10,), 3.0, np.float64), MatrixLinop(a)]),
                                   iterations=500, tol=1e-12, rng=0)
    assert scaled == pytest.approx(9.0 * base, rel=1e-6)


def test_seeded_runs_are_reproducible_and_iterations_checked():
    op = MatrixLinop(np.random.default_rng(1).standard_normal((9, 9)))
    assert operator_norm_squared(op, rng=5) == operator_norm_squared(op, rng=5)
    assert operator_norm_squared(op, rng=np.random.default_rng(5)) == operator_norm_squared(op, rng=5)
    with pytest.raises(ValueError, match="iterations"):
        operator_norm_squared(op, iterations=0)


def test_a_positive_start_settles_sooner_on_a_non_negative_operator():
    """Perron-Frobenius: for A >= 0 the top singular vector is non-negative, and a positive start
    is near it. Both starts reach ||A||^2; the positive one in fewer steps at the same tolerance."""
    rng = np.random.default_rng(3)
    a = rng.random((300, 200)) ** 4  # non-negative, one dominant direction plus a spread tail
    exact = np.linalg.norm(a, 2) ** 2
    steps = {}
    for name, start in (("random", None), ("ones", np.ones(200))):
        for k in range(1, 40):
            est = operator_norm_squared(MatrixLinop(a), iterations=k, tol=0.0, rng=0, start=start)
            if abs(est - exact) <= 1e-6 * exact:
                steps[name] = k
                break
    assert steps["ones"] < steps["random"]
    with pytest.raises(ValueError, match="zero"):
        operator_norm_squared(MatrixLinop(a), start=np.zeros(200))
