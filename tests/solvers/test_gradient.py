"""GradientXY (the [Dx; Dy] of Eq. 16) against an explicit difference matrix."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nlospipe.solvers.gradient import GradientXY
from nlospipe.solvers.linop import dot_test


def difference_matrix(nz: int, ny: int, nx: int) -> np.ndarray:
    """Dense [Dx; Dy] written entry by entry from the docstring's definition."""
    def vid(z, y, x):
        return (z * ny + y) * nx + x

    m = nz * ny * nx
    d = np.zeros((2 * m, m))
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                row = vid(z, y, x)
                if x < nx - 1:  # g0 = v[z, y, x+1] - v[z, y, x]
                    d[row, vid(z, y, x + 1)] += 1
                    d[row, vid(z, y, x)] -= 1
                if y < ny - 1:  # g1 = v[z, y+1, x] - v[z, y, x]
                    d[m + row, vid(z, y + 1, x)] += 1
                    d[m + row, vid(z, y, x)] -= 1
    return d


SHAPES = [(1, 1, 1), (1, 1, 5), (1, 4, 1), (2, 3, 4), (3, 5, 2)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["f32", "f64"])
def test_matches_dense_difference_matrix(shape, dtype):
    op = GradientXY(shape, dtype)
    assert op.ishape == shape and op.oshape == (2,) + shape
    d = difference_matrix(*shape)
    rng = np.random.default_rng(0)
    v = rng.standard_normal(shape).astype(dtype)
    g = op.forward(v)
    assert g.dtype == np.dtype(dtype)
    np.testing.assert_allclose(g.ravel(), d @ v.ravel().astype(np.float64), rtol=1e-6, atol=1e-6)
    p = rng.standard_normal(op.oshape).astype(dtype)
    a = op.adjoint(p)
    assert a.dtype == np.dtype(dtype)
    np.testing.assert_allclose(a.ravel(), d.T @ p.ravel().astype(np.float64), rtol=1e-6, atol=1e-5)


def test_known_values_and_no_z_difference():
    v = np.zeros((2, 2, 3))
    v[0] = [[0, 1, 3], [2, 2, 2]]
    v[1] = 10.0  # a constant slice has zero lateral gradient, whatever the other slices hold
    g = GradientXY(v.shape, np.float64).forward(v)
    np.testing.assert_array_equal(g[0, 0], [[1, 2, 0], [0, 0, 0]])
    np.testing.assert_array_equal(g[1, 0], [[2, 1, -1], [0, 0, 0]])
    assert np.all(g[:, 1] == 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("shape", [(2, 3, 4), (4, 16, 9)])
def test_dot_test(shape, dtype):
    op = GradientXY(shape, dtype)
    norm = math.sqrt(8.0)  # bound on ||D||
    tol = 1e-6 if dtype == np.float32 else 1e-14
    rng = np.random.default_rng(2)
    for _ in range(3):
        x = rng.standard_normal(op.ishape).astype(dtype)
        y = rng.standard_normal(op.oshape).astype(dtype)
        lhs = np.vdot(op.forward(x).astype(np.float64), y.astype(np.float64))
        rhs = np.vdot(x.astype(np.float64), op.adjoint(y).astype(np.float64))
        assert abs(lhs - rhs) <= tol * norm * np.linalg.norm(x) * np.linalg.norm(y)
    assert dot_test(op) < tol


@pytest.mark.parametrize("shape", [(1, 2, 2), (1, 5, 7), (2, 8, 8), (1, 20, 3)])
def test_norm_bound_and_closed_form(shape):
    """||D||^2 <= 8; with Neumann ends it is 4 sin^2(pi (n-1) / 2n) summed over x and y."""
    d = difference_matrix(*shape)
    norm_sq = np.linalg.norm(d, 2) ** 2
    assert norm_sq <= 8.0
    _, ny, nx = shape
    closed = 4 * math.sin(math.pi * (nx - 1) / (2 * nx)) ** 2 + 4 * math.sin(math.pi * (ny - 1) / (2 * ny)) ** 2
    assert norm_sq == pytest.approx(closed, rel=1e-10)


def test_norm_approaches_8_on_large_slices():
    # the bound is tight: a checkerboard has D^T D eigenvalue close to 8
    shape = (1, 64, 64)
    op = GradientXY(shape, np.float64)
    checker = np.indices(shape).sum(axis=0) % 2 * 2.0 - 1.0
    rayleigh = np.sum(op.forward(checker) ** 2) / np.sum(checker**2)
    assert 7.5 < rayleigh <= 8.0


@pytest.mark.parametrize("bad", [(3, 4), (0, 2, 2), (2, -1, 3), (1, 2, 3, 4)])
def test_bad_shape_raises(bad):
    with pytest.raises(ValueError, match="GradientXY"):
        GradientXY(bad)


def test_wrong_input_shape_raises():
    op = GradientXY((2, 3, 4))
    with pytest.raises(ValueError):
        op.forward(np.zeros((2, 4, 3)))
    with pytest.raises(ValueError):
        op.adjoint(np.zeros((2, 3, 4)))
