"""Dot tests, dense comparisons and shape checks for nlospipe.solvers.linop."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from nlospipe.solvers.linop import (
    Adjoint,
    Compose,
    Identity,
    Linop,
    MatrixLinop,
    Multiply,
    Sum,
    Vstack,
    dot_test,
)

DTYPES = (np.float32, np.float64)
# dot-test tolerance per dtype: |<Ax,y> - <x,A^H y>| <= tol ||A|| ||x|| ||y||
TOL = {np.float32: 1e-5, np.float64: 1e-12}


def rand(rng, shape, dtype):
    return rng.standard_normal(shape).astype(dtype)


def dense_of(op: Linop) -> np.ndarray:
    """The operator as a dense float64 matrix (osize x isize), from forward calls."""
    cols = []
    for j in range(op.isize):
        e = np.zeros(op.isize, dtype=op.dtype)
        e[j] = 1
        cols.append(np.asarray(op.forward(e.reshape(op.ishape)), dtype=np.float64).ravel())
    return np.stack(cols, axis=1)


def dense_adjoint_of(op: Linop) -> np.ndarray:
    cols = []
    for j in range(op.osize):
        e = np.zeros(op.osize, dtype=op.dtype)
        e[j] = 1
        cols.append(np.asarray(op.adjoint(e.reshape(op.oshape)), dtype=np.float64).ravel())
    return np.stack(cols, axis=1)


def check_dot(op: Linop, dtype, n_trials: int = 3):
    """STYLE dot test with ||A|| from the dense matrix, in the operator's own dtype."""
    assert op.dtype == np.dtype(dtype)
    norm = np.linalg.norm(dense_of(op), 2)
    assert norm > 0
    rng = np.random.default_rng(123)
    for _ in range(n_trials):
        x = rand(rng, op.ishape, dtype)
        y = rand(rng, op.oshape, dtype)
        ax = op.forward(x)
        ahy = op.adjoint(y)
        assert ax.shape == op.oshape and ahy.shape == op.ishape
        assert ax.dtype == np.dtype(dtype) and ahy.dtype == np.dtype(dtype)
        lhs = np.vdot(ax.astype(np.float64), y.astype(np.float64))
        rhs = np.vdot(x.astype(np.float64), ahy.astype(np.float64))
        bound = TOL[dtype] * norm * np.linalg.norm(x.astype(np.float64)) * np.linalg.norm(y.astype(np.float64))
        assert abs(lhs - rhs) <= bound, (lhs, rhs, bound)
    assert dot_test(op) < TOL[dtype]
    # and the adjoint is the transpose of the forward matrix
    np.testing.assert_allclose(dense_adjoint_of(op), dense_of(op).T,
                               atol=10 * TOL[dtype] * np.abs(dense_of(op)).max())


def _matrices(dtype, rng):
    a = rand(rng, (6, 12), dtype)  # (2, 3) <- (3, 4)
    b = rand(rng, (12, 5), dtype)  # (3, 4) <- (5,)
    return a, b


def build(name: str, dtype):
    """(operator, its dense matrix computed independently with numpy)."""
    rng = np.random.default_rng(7)
    a, b = _matrices(dtype, rng)
    A = MatrixLinop(a, oshape=(2, 3), ishape=(3, 4), dtype=dtype)
    B = MatrixLinop(b, oshape=(3, 4), ishape=(5,), dtype=dtype)
    w = rand(rng, (3, 4), dtype)
    a64, b64, w64 = (m.astype(np.float64) for m in (a, b, w))
    if name == "identity":
        return Identity((3, 4), dtype), np.eye(12)
    if name == "multiply_array":
        return Multiply((3, 4), w, dtype), np.diag(w64.ravel())
    if name == "multiply_scalar":
        return Multiply((3, 4), -2.5, dtype), -2.5 * np.eye(12)
    if name == "matrix":
        return A, a64
    if name == "matrix_sparse":
        s = sp.random(20, 12, density=0.3, random_state=3, format="csr", dtype=dtype)
        return MatrixLinop(s, ishape=(3, 4), dtype=dtype), s.toarray().astype(np.float64)
    if name == "compose":
        return Compose([A, B]), a64 @ b64
    if name == "compose3":
        return Compose([A, Multiply((3, 4), w, dtype), B]), a64 @ np.diag(w64.ravel()) @ b64
    if name == "matmul":
        return A @ B, a64 @ b64
    if name == "scalar_mul":
        return 3.0 * A, 3.0 * a64
    if name == "sum":
        c = rand(rng, (6, 12), dtype)
        C = MatrixLinop(c, oshape=(2, 3), ishape=(3, 4), dtype=dtype)
        return Sum([A, C, A]), 2 * a64 + c.astype(np.float64)
    if name == "add":
        return A + A, 2 * a64
    if name == "vstack":
        return (Vstack([A, Identity((3, 4), dtype), Multiply((3, 4), w, dtype)]),
                np.vstack([a64, np.eye(12), np.diag(w64.ravel())]))
    if name == "adjoint":
        return Adjoint(A), a64.T
    if name == "H":
        return A.H, a64.T
    if name == "normal":
        return A.N, a64.T @ a64
    if name == "normal_of_compose":
        return (A @ B).N, (a64 @ b64).T @ (a64 @ b64)
    if name == "adjoint_of_vstack":
        return Vstack([A.H, A.H]).H, np.hstack([a64, a64])
    raise KeyError(name)


NAMES = ["identity", "multiply_array", "multiply_scalar", "matrix", "matrix_sparse", "compose",
         "compose3", "matmul", "scalar_mul", "sum", "add", "vstack", "adjoint", "H", "normal",
         "normal_of_compose", "adjoint_of_vstack"]


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize("name", NAMES)
def test_dot_test_and_dense_matrix(name, dtype):
    op, ref = build(name, dtype)
    check_dot(op, dtype)
    rtol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(dense_of(op), ref, rtol=rtol, atol=rtol * np.abs(ref).max())


@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
def test_vstack_split(dtype):
    rng = np.random.default_rng(1)
    A = MatrixLinop(rand(rng, (6, 12), dtype), oshape=(2, 3), ishape=(3, 4), dtype=dtype)
    W = Multiply((3, 4), rand(rng, (3, 4), dtype), dtype)
    eye = Identity((3, 4), dtype)
    V = Vstack([A, eye, W])
    assert V.oshape == (6 + 12 + 12,) and V.ishape == (3, 4)
    x = rand(rng, (3, 4), dtype)
    blocks = V.split(V.forward(x))
    assert [b.shape for b in blocks] == [(2, 3), (3, 4), (3, 4)]
    np.testing.assert_array_equal(blocks[0], A.forward(x))
    np.testing.assert_array_equal(blocks[1], x)
    np.testing.assert_array_equal(blocks[2], W.forward(x))
    # the adjoint is the sum of the block adjoints
    y = rand(rng, V.oshape, dtype)
    ya, yi, yw = V.split(y)
    np.testing.assert_allclose(V.adjoint(y), A.adjoint(ya) + yi + W.adjoint(yw),
                               rtol=1e-6 if dtype == np.float32 else 1e-14)


def test_adjoint_of_adjoint_is_the_operator():
    A = MatrixLinop(np.arange(6.0).reshape(2, 3))
    assert A.H.H is A
    assert isinstance(A.H, Adjoint)
    assert A.H.oshape == (3,) and A.H.ishape == (2,)
    assert A.N.oshape == A.N.ishape == (3,)


def test_matrix_linop_default_shapes_and_dtype():
    m = np.arange(12.0).reshape(4, 3)
    op = MatrixLinop(m)
    assert op.oshape == (4,) and op.ishape == (3,) and op.dtype == np.float64
    op32 = MatrixLinop(m.astype(np.float32))
    assert op32.dtype == np.float32
    np.testing.assert_array_equal(op.forward(np.array([1.0, 0.0, -1.0])), m @ [1.0, 0.0, -1.0])


def test_dot_test_detects_a_wrong_adjoint():
    class WrongAdjoint(Linop):
        def __init__(self):
            super().__init__((4,), (4,), np.float64)
            self.m = np.triu(np.ones((4, 4)))

        def _forward(self, x):
            return self.m @ x

        def _adjoint(self, y):  # should be m.T
            return self.m @ y

    op = WrongAdjoint()
    assert dot_test(op) > 1e-3
    with pytest.raises(AssertionError, match="dot test failed"):
        dot_test(op, rtol=1e-6)


# --------------------------------------------------------------------------------------
# shape errors
# --------------------------------------------------------------------------------------
def test_forward_and_adjoint_check_shapes():
    A = MatrixLinop(np.ones((6, 12)), oshape=(2, 3), ishape=(3, 4))
    with pytest.raises(ValueError, match="ishape"):
        A.forward(np.ones(12))
    with pytest.raises(ValueError, match="ishape"):
        A.forward(np.ones((4, 3)))
    with pytest.raises(ValueError, match="oshape"):
        A.adjoint(np.ones((3, 2)))
    with pytest.raises(ValueError, match="ishape"):
        A.H.forward(np.ones((3, 4)))  # A^H takes oshape (2, 3)
    with pytest.raises(ValueError):
        Identity((2, 2)).forward(np.ones(4))


def test_combinations_reject_mismatched_shapes():
    A = MatrixLinop(np.ones((6, 12)), oshape=(2, 3), ishape=(3, 4))
    B = MatrixLinop(np.ones((12, 5)), oshape=(12,), ishape=(5,))  # oshape (12,) != (3, 4)
    with pytest.raises(ValueError, match="compose"):
        Compose([A, B])
    with pytest.raises(ValueError, match="compose"):
        A @ A
    with pytest.raises(ValueError, match="Sum"):
        Sum([A, Identity((3, 4))])
    with pytest.raises(ValueError, match="Sum"):
        A + A.H
    with pytest.raises(ValueError, match="Vstack"):
        Vstack([A, Identity((12,))])
    with pytest.raises(ValueError, match="does not match"):
        MatrixLinop(np.ones((6, 12)), oshape=(2, 3), ishape=(3, 5))
    with pytest.raises(ValueError, match="does not match"):
        MatrixLinop(sp.eye(5, format="csr"), ishape=(2, 2))


@pytest.mark.parametrize("weights_shape", [(5,), (12,), (2, 1, 1), (4, 3), (1, 3, 4)])
def test_multiply_rejects_weights_that_do_not_broadcast_to_its_shape(weights_shape):
    with pytest.raises(ValueError, match="Multiply"):
        Multiply((3, 4), np.ones(weights_shape))


@pytest.mark.parametrize("weights_shape", [(), (4,), (3, 1), (1, 4), (3, 4)])
def test_multiply_accepts_broadcastable_weights(weights_shape):
    w = np.arange(1, 1 + int(np.prod(weights_shape, dtype=int))).reshape(weights_shape).astype(float)
    op = Multiply((3, 4), w, np.float64)
    x = np.random.default_rng(0).standard_normal((3, 4))
    np.testing.assert_array_equal(op.forward(x), (x * w).reshape(3, 4))


def test_a_scaled_operator_rounds_as_the_operator_times_the_scale_in_both_directions():
    """``A * s`` (and ``s * A``) is ``s (A x)`` and ``s (A^H y)`` to the last bit: ADMM divides its
    data operator by its norm this way, and its volumes stay those of the scaling it replaced."""
    rng = np.random.default_rng(4)
    m = sp.random(40, 30, density=0.3, random_state=2, dtype=np.float32).tocsr()
    op = MatrixLinop(m)
    x, y = rng.standard_normal(30).astype(np.float32), rng.standard_normal(40).astype(np.float32)
    scale = 1.0 / 3.7
    for scaled in (op * scale, scale * op):
        np.testing.assert_array_equal(scaled.forward(x), op.forward(x) * np.float32(scale))
        np.testing.assert_array_equal(scaled.adjoint(y), op.adjoint(y) * np.float32(scale))
        assert scaled.oshape == op.oshape and scaled.ishape == op.ishape
        assert dot_test(scaled, rng=rng) < 1e-5
