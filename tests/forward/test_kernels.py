"""The threaded CSR kernel against scipy, its row blocks, and SparseTransport on top of it."""

import multiprocessing as mp
import threading

import numba
import numpy as np
import pytest
import scipy.sparse as sp

from nlospipe.forward.kernels import CsrKernel, _index_array, balanced_row_blocks, csr_matvec_blocks
from nlospipe.forward.operator import SparseTransport
from nlospipe.solvers.linop import dot_test


def random_csr(rng, n_rows, n_cols, density, empty_rows=0.0):
    m = sp.random(n_rows, n_cols, density, format="csr", dtype=np.float32, random_state=rng,
                  data_rvs=lambda n: rng.standard_normal(n))
    if empty_rows and n_rows:
        keep = (rng.random(n_rows) >= empty_rows).astype(np.float32)
        m = (sp.diags(keep) @ m).tocsr()
        m.eliminate_zeros()
    m.sort_indices()  # canonical order up front: some scipy operations sort in place, which changes the sums
    return sp.csr_matrix((m.data.astype(np.float32), m.indices.astype(np.int32), m.indptr.astype(np.int32)),
                         shape=m.shape)


def reference(m, x):
    """float64 product and the scale ``|A| |x|`` of its float32 rounding error."""
    return m.astype(np.float64) @ x.astype(np.float64), abs(m).astype(np.float64) @ np.abs(x.astype(np.float64))


def float32_bound(m, x):
    """``gamma_{n_i + 1} (|A| |x|)_i``: the error bound of any float32 summation order of row ``i``
    (``n_i`` non-zeros), plus the final rounding."""
    u = 2.0**-24
    n = np.diff(m.indptr).astype(np.float64) + 1
    return n * u / (1 - n * u) * reference(m, x)[1]


def assert_close_to_exact(y, m, x):
    assert np.all(np.abs(y.astype(np.float64) - reference(m, x)[0]) <= float32_bound(m, x))


@pytest.mark.parametrize("n_rows, n_cols, density, empty_rows", [
    (300, 200, 0.05, 0.0),     # ordinary
    (300, 200, 0.05, 0.7),     # most rows empty, like the forward P
    (1, 500, 0.3, 0.0),        # a single row: one thread gets it all
    (3, 50, 0.5, 0.0),         # more threads (blocks) than rows when run with 8 blocks below
    (40, 30, 0.0, 0.0),        # zero non-zeros
    (0, 30, 0.0, 0.0),         # no rows
    (25, 0, 0.0, 0.0),         # no columns
])
def test_matches_scipy(n_rows, n_cols, density, empty_rows):
    rng = np.random.default_rng(n_rows * 7 + n_cols)
    m = random_csr(rng, n_rows, n_cols, density, empty_rows)
    x = rng.standard_normal(n_cols).astype(np.float32)
    y = CsrKernel(m).matvec(x)  # small: the serial kernel
    assert y.dtype == np.float32 and y.shape == (n_rows,)
    np.testing.assert_array_equal(CsrKernel(m, parallel_min_cost=0).matvec(x), y)  # threads: the same sums
    assert_close_to_exact(y, m, x)
    assert np.all(np.abs(y - (m @ x)) <= 2 * float32_bound(m, x))  # scipy is within the same bound
    if empty_rows:
        assert np.all(y[np.diff(m.indptr) == 0] == 0)
    for n_blocks in (1, 2, 8, 3 * max(1, n_rows)):
        out = np.full(n_rows, np.nan, np.float32)
        csr_matvec_blocks(m.indptr, m.indices, m.data, x, balanced_row_blocks(m.indptr, n_blocks), out)
        np.testing.assert_array_equal(out, y)  # rows never split: the same sum whatever the blocks


def test_unsorted_and_duplicate_indices_are_summed():
    m = sp.csr_matrix((np.array([1.0, 2.0, 4.0, 8.0], np.float32), np.array([2, 0, 2, 1], np.int32),
                       np.array([0, 3, 4], np.int32)), shape=(2, 3))
    y = CsrKernel(m).matvec(np.array([1.0, 10.0, 100.0], np.float32))
    np.testing.assert_array_equal(y, [502.0, 80.0])


def test_nan_propagates():
    """fastmath is limited to reassociation and contraction: a NaN in x reaches the rows that use it."""
    m = sp.csr_matrix(np.array([[1, 0, 2], [0, 3, 0]], np.float32))
    y = CsrKernel(m).matvec(np.array([1.0, np.nan, 1.0], np.float32))
    assert y[0] == 3.0 and np.isnan(y[1])


def test_long_rows_accuracy():
    """Rows of 20000 entries: error within the float32 bound, and no worse than scipy's sequential sum."""
    rng = np.random.default_rng(3)
    m = random_csr(rng, 8, 20000, 1.0)
    x = rng.standard_normal(20000).astype(np.float32)
    y = CsrKernel(m).matvec(x)
    exact, scale = reference(m, x)
    n, u = 20000, 2.0**-24
    assert np.all(np.abs(y - exact) <= n * u / (1 - n * u) * scale)
    assert np.linalg.norm(y - exact) <= 1.5 * np.linalg.norm((m @ x) - exact)


def test_block_boundaries_balance_nonzeros():
    indptr = np.concatenate([[0], np.cumsum([0] * 50 + [100] * 10 + [0] * 50 + [100] * 10)]).astype(np.int32)
    starts = balanced_row_blocks(indptr, 2)
    assert starts[0] == 0 and starts[-1] == 120
    cost = indptr.astype(np.int64) + np.arange(indptr.size)
    halves = np.diff(cost[starts])
    assert abs(halves[0] - halves[1]) <= 2 * 101  # within one row of equal
    assert np.all(np.diff(balanced_row_blocks(indptr[:4], 10)) >= 0)  # more blocks than rows: empty blocks
    with pytest.raises(ValueError):
        balanced_row_blocks(indptr, 0)


def test_kernel_input_checks_and_int64_indices():
    m = random_csr(np.random.default_rng(1), 20, 10, 0.3)
    wide = sp.csr_matrix((m.data, m.indices.astype(np.int64), m.indptr.astype(np.int64)), shape=m.shape)
    k = CsrKernel(wide)
    assert k.indices.dtype == np.int32 and k.indptr.dtype == np.int32  # narrowed: values fit
    x = np.arange(10, dtype=np.float64)  # cast to float32
    np.testing.assert_array_equal(k.matvec(x), CsrKernel(m).matvec(x.astype(np.float32)))
    out = np.empty(20, np.float32)
    assert k.matvec(x, out=out) is out
    # indices beyond int32 stay int64, and the same kernel runs on them (its int64 specialisation)
    assert _index_array(np.array([0, 2**31], np.int64)).dtype == np.int64
    out64 = np.empty(20, np.float32)
    csr_matvec_blocks(wide.indptr, wide.indices, wide.data, x.astype(np.float32),
                      balanced_row_blocks(wide.indptr, 2), out64)
    np.testing.assert_array_equal(out64, out)
    with pytest.raises(ValueError, match="columns"):
        k.matvec(np.ones(11, np.float32))
    with pytest.raises(ValueError, match="out must be"):
        k.matvec(x, out=np.empty(20, np.float64))
    with pytest.raises(TypeError, match="float32"):
        CsrKernel(m.astype(np.float64))
    with pytest.raises(TypeError, match="CSR"):
        CsrKernel(m.tocsc())


def test_threads_follow_numba_setting():
    m = random_csr(np.random.default_rng(2), 200, 100, 0.1, 0.5)
    x = np.random.default_rng(4).standard_normal(100).astype(np.float32)
    k = CsrKernel(m, parallel_min_cost=0)
    assert k.parallel and not CsrKernel(m).parallel
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = k.matvec(x)
        assert k.block_starts().size == 2
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(k.matvec(x), one)
    assert k.block_starts().size == before + 1


def test_concurrent_python_threads():
    """Launches from several Python threads are serialised (numba's workqueue layer would abort)."""
    m = random_csr(np.random.default_rng(5), 2000, 500, 0.05)
    x = np.ones(500, np.float32)
    k = CsrKernel(m, parallel_min_cost=0)
    want = k.matvec(x)
    results = []
    threads = [threading.Thread(target=lambda: results.append(k.matvec(x))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(np.array_equal(r, want) for r in results)


def _apply_in_child(args):
    m, x = args
    return CsrKernel(m, parallel_min_cost=0).matvec(x)


def test_forked_child_after_parent_used_threads():
    """``bench`` forks children after the parent ran the kernel; GNU OpenMP would hang them."""
    m = random_csr(np.random.default_rng(6), 100, 50, 0.2)
    x = np.ones(50, np.float32)
    want = CsrKernel(m, parallel_min_cost=0).matvec(x)
    with mp.get_context("fork").Pool(1) as pool:
        got = pool.apply_async(_apply_in_child, ((m, x),)).get(timeout=60)
    np.testing.assert_array_equal(got, want)


def test_sparse_transport_dot_test_and_dtype():
    rng = np.random.default_rng(7)
    oshape, ishape = (6, 11), (3, 4, 5)
    m = random_csr(rng, 66, 60, 0.1, 0.4)
    op = SparseTransport(m.astype(np.float64), oshape=oshape, ishape=ishape)
    assert dot_test(op, rtol=1e-6) <= 1e-6
    x = rng.standard_normal(ishape)  # float64 input: result is still float32
    y = op.forward(x)
    assert y.dtype == np.float32 and y.shape == oshape
    np.testing.assert_allclose(y.ravel(), m @ x.ravel().astype(np.float32), rtol=1e-5, atol=1e-6)
    z = op.adjoint(y.astype(np.float64))
    assert z.dtype == np.float32 and z.shape == ishape
    np.testing.assert_allclose(z.ravel(), m.T @ y.ravel(), rtol=1e-5, atol=1e-6)
    assert op.H.forward(y).dtype == np.float32


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("rows", [40, 3])
def test_transpose_in_row_order_matches_scipy(threads, rows):
    """Serial and in parallel blocks; 3 rows with 2 empty: more blocks than rows holding entries."""
    from nlospipe.forward.kernels import transpose_in_row_order

    rng = np.random.default_rng(11)
    m = random_csr(rng, rows, 25, 0.2, 0.3)
    if rows == 3:
        m = sp.csr_matrix(np.vstack([np.zeros(25), m.toarray()[0], np.zeros(25)]).astype(np.float32))
    order = rng.permutation(rows)
    before = numba.get_num_threads()
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        got = transpose_in_row_order(m, order)
    finally:
        numba.set_num_threads(before)
    want = m[order].T.tocsr()
    want.sort_indices()
    assert got.shape == (25, rows) and got.has_sorted_indices
    np.testing.assert_array_equal(got.indptr, want.indptr)
    np.testing.assert_array_equal(got.indices, want.indices)
    np.testing.assert_array_equal(got.data, want.data)
    with pytest.raises(ValueError, match=f"order has {rows - 1} entries"):
        transpose_in_row_order(m, order[:-1])


def test_sparse_transport_keeps_p_transpose_in_bin_major_order():
    """Column k N + n of the stored P^T is row n T + k of P; the adjoint is still P^T y."""
    rng = np.random.default_rng(12)
    n, t = 5, 7
    m = random_csr(rng, n * t, 12, 0.3)
    op = SparseTransport(m, oshape=(n, t), ishape=(12,))
    dense = m.toarray()
    stored = op.matrix_t.toarray()
    for pixel in range(n):
        for k in range(t):
            np.testing.assert_array_equal(stored[:, k * n + pixel], dense[pixel * t + k])
    y = rng.standard_normal((n, t)).astype(np.float32)
    np.testing.assert_allclose(op.adjoint(y), dense.T @ y.ravel(), rtol=1e-5, atol=1e-6)
