"""Proximal operators: closed forms, optimality against random points, the height-field projection.

Convention (nlospipe.solvers.prox): prox(alpha, v) = argmin_x 1/2 ||x - v||^2 + alpha f(x).
For convex f the minimiser p satisfies, for every z,
    alpha f(p) + 1/2 ||p - v||^2 <= alpha f(z) + 1/2 ||z - v||^2.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from nlospipe.solvers.prox import (
    project_heightfield,
    project_nonnegative,
    soft_threshold,
)


def prox_objective(f, alpha, v, x):
    return alpha * f(x) + 0.5 * np.sum((np.asarray(x, np.float64) - v) ** 2)


def random_competitors(rng, p, n=200):
    """Points far from and very close to p (close ones are what a wrong prox fails on)."""
    for scale in (1.0, 1e-1, 1e-2, 1e-3):
        for _ in range(n // 4):
            yield p + scale * rng.standard_normal(p.shape)


# --------------------------------------------------------------------------------------
# soft threshold / weighted l1
# --------------------------------------------------------------------------------------
def test_soft_threshold_closed_form():
    v = np.array([-3.0, -1.0, -0.5, 0.0, 0.5, 1.0, 1.0001, 3.0])
    expected = np.array([-2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0001, 2.0])
    np.testing.assert_allclose(soft_threshold(v, 1.0), expected, atol=1e-12)
    # the paper's form (a - t)_+ - (-a - t)_+ (appendix, prox of |.|)
    rng = np.random.default_rng(0)
    v = 3 * rng.standard_normal(1000)
    t = rng.random(1000)
    paper = np.maximum(v - t, 0) - np.maximum(-v - t, 0)
    np.testing.assert_allclose(soft_threshold(v, t), paper, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(soft_threshold(v, 0.0), v)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_soft_threshold_keeps_dtype_and_shape(dtype):
    v = np.random.default_rng(1).standard_normal((3, 4, 5)).astype(dtype)
    out = soft_threshold(v, 0.3)
    assert out.dtype == dtype and out.shape == v.shape
    assert soft_threshold(np.array([1, -2, 3]), 1).dtype.kind == "f"


@pytest.mark.parametrize("bad", [-0.1, np.nan, np.inf, np.array([0.1, -1.0, 0.2])])
def test_soft_threshold_rejects_bad_thresholds(bad):
    with pytest.raises(ValueError, match="threshold"):
        soft_threshold(np.ones(3), bad)


@pytest.mark.parametrize("alpha", [0.05, 0.7, 3.0])
@pytest.mark.parametrize("weighted", [False, True])
def test_soft_threshold_is_the_prox_of_weighted_l1(alpha, weighted):
    rng = np.random.default_rng(int(alpha * 100) + weighted)
    v = 2 * rng.standard_normal(30)
    w = rng.random(30) * 2 if weighted else np.ones(30)
    w[:3] = 0.0 if weighted else 1.0  # zero weights: no shrinkage there
    f = lambda x: np.sum(w * np.abs(x))  # noqa: E731
    p = soft_threshold(v, alpha * w) if weighted else soft_threshold(v, alpha)
    best = prox_objective(f, alpha, v, p)
    for z in random_competitors(rng, p):
        assert best <= prox_objective(f, alpha, v, z) + 1e-12
    # first-order condition: (v - p) / alpha is a subgradient of f at p
    g = (v - p) / alpha
    nz = p != 0
    np.testing.assert_allclose(g[nz], w[nz] * np.sign(p[nz]), atol=1e-12)
    assert np.all(np.abs(g[~nz]) <= w[~nz] + 1e-12)
    if weighted:
        np.testing.assert_array_equal(p[:3], v[:3])


def test_soft_threshold_per_element_thresholds():
    v = np.array([[1.0, -1.0], [2.0, 0.5]])
    w = np.array([[0.5, 2.0], [1.0, 0.0]])
    np.testing.assert_allclose(soft_threshold(v, 0.5 * w), [[0.75, 0.0], [1.5, 0.5]])
    # IRL1 weights 1 / (|v| + eps): large entries shrink less
    eps = 0.1
    u = np.array([0.05, 1.0, 5.0])
    out = soft_threshold(u, 0.02 / (np.abs(u) + eps))
    np.testing.assert_allclose(out, [0.0, 1.0 - 0.02 / 1.1, 5.0 - 0.02 / 5.1])


# --------------------------------------------------------------------------------------
# non-negativity
# --------------------------------------------------------------------------------------
def test_project_nonnegative_closed_form_and_optimality():
    rng = np.random.default_rng(3)
    v = rng.standard_normal((4, 5))
    p = project_nonnegative(v)
    np.testing.assert_array_equal(p, np.where(v > 0, v, 0))
    assert np.all(p >= 0)
    d = np.sum((p - v) ** 2)
    for _ in range(300):
        z = np.abs(p + rng.standard_normal(p.shape) * rng.choice([1.0, 0.01]))  # feasible points
        assert d <= np.sum((z - v) ** 2) + 1e-12
    np.testing.assert_array_equal(project_nonnegative(p), p)  # idempotent
    assert project_nonnegative(v.astype(np.float32)).dtype == np.float32


# --------------------------------------------------------------------------------------
# height-field projection (Eq. 15)
# --------------------------------------------------------------------------------------
def brute_force_heightfield_column(p, nonnegative=False):
    """Closest candidate s e_j (s the column sum, clipped at 0 if asked), smallest j on ties."""
    s = float(np.sum(p, dtype=np.float64))
    if nonnegative:
        s = max(s, 0.0)
    best, best_d = None, np.inf
    for j in range(p.size):
        cand = np.zeros(p.size)
        cand[j] = s
        d = np.sum((cand - p) ** 2)
        if d < best_d - 1e-12:
            best, best_d = cand, d
    return best, best_d


@pytest.mark.parametrize("nonnegative", [False, True])
def test_heightfield_structure(nonnegative):
    rng = np.random.default_rng(4)
    v = rng.standard_normal((6, 5, 7))
    out = project_heightfield(v, nonnegative=nonnegative)
    assert out.shape == v.shape and out.dtype == v.dtype
    s = v.sum(axis=0)
    if nonnegative:
        s = np.maximum(s, 0)
    assert np.all(np.count_nonzero(out, axis=0) <= 1)
    np.testing.assert_allclose(out.sum(axis=0), s, rtol=1e-12, atol=1e-12)
    # the non-zero sits at argmax_j s v_j and holds the column sum
    j = np.argmax(np.sign(s)[None] * v, axis=0)
    picked = np.take_along_axis(out, j[None], axis=0)[0]
    np.testing.assert_allclose(picked, s, rtol=1e-12, atol=1e-12)
    # idempotent, positively homogeneous
    np.testing.assert_array_equal(project_heightfield(out, nonnegative=nonnegative), out)
    np.testing.assert_allclose(project_heightfield(2.5 * v, nonnegative=nonnegative), 2.5 * out, rtol=1e-12)
    if nonnegative:
        assert np.all(out >= 0)
        assert np.all(out[:, s <= 0] == 0)


@pytest.mark.parametrize("nonnegative", [False, True])
def test_heightfield_is_the_closest_candidate(nonnegative):
    rng = np.random.default_rng(5)
    for _ in range(300):
        nz = int(rng.integers(1, 6))
        p = rng.standard_normal(nz) + rng.choice([0.0, 1.0, -1.0])
        got = project_heightfield(p, nonnegative=nonnegative)
        best, best_d = brute_force_heightfield_column(p, nonnegative)
        np.testing.assert_allclose(np.sum((got - p) ** 2), best_d, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got, best, atol=1e-12)


def test_heightfield_closest_over_a_lattice_of_small_columns():
    """Every column with entries in {-2..2} and depth <= 3, with its ties resolved to the smallest j."""
    for nz in (1, 2, 3):
        for entries in itertools.product(range(-2, 3), repeat=nz):
            p = np.array(entries, dtype=float)
            for nonneg in (False, True):
                got = project_heightfield(p, nonnegative=nonneg)
                best, best_d = brute_force_heightfield_column(p, nonneg)
                np.testing.assert_array_equal(got, best, err_msg=f"{p} nonnegative={nonneg}")


def test_heightfield_known_columns_and_ties():
    cols = np.array([
        [1.0, 1.0, 0.0],    # tie between 0 and 1 -> smallest depth, value 2
        [0.0, 3.0, 3.0],    # tie between 1 and 2 -> 1, value 6
        [-1.0, -3.0, 1.0],  # s = -3 < 0 -> the smallest entry, index 1
        [2.0, -2.0, 0.0],   # s = 0 -> zero column
        [-1.0, 4.0, -1.0],  # s = 2 > 0 -> index 1
        [0.0, 0.0, 0.0],
    ]).T  # depth along axis 0, 6 columns
    out = project_heightfield(cols)
    expected = np.array([
        [2.0, 0.0, 0.0],
        [0.0, 6.0, 0.0],
        [0.0, -3.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 2.0, 0.0],
        [0.0, 0.0, 0.0],
    ]).T
    np.testing.assert_array_equal(out, expected)
    out_nn = project_heightfield(cols, nonnegative=True)
    expected_nn = expected.copy()
    expected_nn[:, 2] = 0.0  # negative sum clipped to zero
    np.testing.assert_array_equal(out_nn, expected_nn)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_heightfield_dtype_and_lateral_axes(dtype):
    rng = np.random.default_rng(6)
    v = rng.random((5, 3, 2, 2)).astype(dtype)
    out = project_heightfield(v)
    assert out.dtype == dtype and out.shape == v.shape
    flat = project_heightfield(v.reshape(5, -1)).reshape(v.shape)
    np.testing.assert_array_equal(out, flat)
    np.testing.assert_allclose(out.sum(axis=0), v.sum(axis=0), rtol=1e-6)
    with pytest.raises(ValueError):
        project_heightfield(np.zeros((0, 3)))
