"""Threaded CSR matrix-vector product for the stored transport matrix ``P`` (numba).

scipy's CSR product runs on one core, and a sparse product is bound by memory traffic:
every apply of ``P`` streams ``nnz (4 + 4) + (R + 1) 4`` bytes (float32 values, int32
column indices, int32 row pointer) for ``y = A x`` with ``A`` of shape ``(R, C)``, and
gathers from ``x``. :class:`CsrKernel` splits the rows into contiguous blocks, one per
numba thread, so every core streams its own part of the arrays. The adjoint uses the
same kernel on the CSR matrix of ``A^T`` (a row of ``A^T`` is a column of ``A``), so each
output entry is written by exactly one thread and no atomics are needed.

Row blocks
----------
A row ``i`` costs about ``8 nnz_i + 8`` bytes (values and indices, its row pointer and
its output), so with the cumulative cost ``c_i = indptr[i] + i`` (in units of 8 bytes;
``c_0 = 0``, ``c_R = nnz + R``) the boundaries of ``B`` blocks are

.. math::

    r_b = \\min \\{ i : c_i \\ge b \\, c_R / B \\},  \\quad b = 0 .. B,

and every block's cost is within one row of ``c_R / B``. Rows are never split, and empty
rows cost one unit, so a matrix like the forward ``P`` (three quarters of its rows are
bins no light reaches) is balanced by non-zeros, not by rows.

Accumulation (float32, measured)
--------------------------------
Each row sum ``y_i = sum_j a_ij x_j`` is accumulated in float32, with the summation order
left to the compiler (fastmath flags ``reassoc`` and ``contract`` only, so NaN and
infinity still propagate): it splits the row into ``p`` interleaved partial sums held in
SIMD lanes (``p = 32`` on the AVX-512 Xeon of ``docs/benchmarks.md``: 4 registers of 8
lanes, fused multiply-add) and adds them at the end. The rounding error is bounded by

.. math::

    |\\hat y_i - y_i| \\le \\gamma_{\\lceil n_i / p \\rceil + \\log_2 p + 1}
                        \\sum_j |a_{ij} x_j|, \\quad \\gamma_n = n u / (1 - n u),
                        \\; u = 2^{-24},

with ``n_i`` the non-zeros of row ``i``; for ``p = 1`` (no vectorisation) it is the bound
of scipy's sequential float32 sum. On the paper operator (31.1 M non-zeros, up to 2001 per
row of ``P`` and 864 per row of ``P^T``) we measured, against a float64 product and with
standard-normal inputs, a relative error ``||y_hat - y|| / ||y||`` of 1.9e-7 forward and
1.3e-7 adjoint (scipy: 8.9e-7 and 5.5e-7). Float64 accumulation lowers that to 2.5e-8 (the final rounding to
float32) but halves the SIMD width: with two threads it was up to 30 % slower (forward
15-17 GB/s against 21-24 GB/s; adjoint 14-21 against 20-22). Both errors are far below the
shot noise of any capture, so float32 it is.

Threads
-------
The number of blocks follows :func:`numba.get_num_threads` at call time (set it with
:func:`numba.set_num_threads` or ``NUMBA_NUM_THREADS``). Matrices below
:data:`PARALLEL_MIN_COST` (``nnz + rows``) run on the calling thread, where waking the
workers would cost more than it saves; that serial kernel is the same loop. Unless ``NUMBA_THREADING_LAYER``
is set, importing this module asks numba for a fork-safe threading layer (TBB when
installed, else numba's ``workqueue``): the default on Linux is GNU OpenMP, whose worker
threads do not survive ``fork``, and ``nlospipe bench`` runs each configuration in a
forked child (with GNU OpenMP the child hangs). ``workqueue`` is not safe for launches
from two Python threads at once, so every launch holds a module lock; each launch already
uses all threads.
"""

from __future__ import annotations

import os
import threading

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange

if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "forksafe"

_INT32_MAX = np.iinfo(np.int32).max
_LAUNCH_LOCK = threading.Lock()
# Below this cost (non-zeros + rows) one thread is faster: waking numba's workqueue threads took
# 0.1-0.25 ms on the benchmark machine, and the serial kernel runs about 3 non-zeros per ns; at
# 3 M non-zeros the threaded call won in some processes and lost in others, from 6 M on always.
PARALLEL_MIN_COST = 1 << 22


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def csr_matvec_rows(indptr, indices, data, x, row_start, row_stop, out):  # pragma: no cover - compiled
    """``out[i] = sum_{j = indptr[i]}^{indptr[i+1]-1} data[j] x[indices[j]]`` for rows
    ``row_start <= i < row_stop``, on the calling thread; float32 accumulation.

    Indices are not checked: ``0 <= indices < x.size`` is the caller's promise.
    """
    for i in range(row_start, row_stop):
        acc = np.float32(0.0)
        # unsigned indices: no negative-index wrap-around in the loop, so it vectorises
        for j in range(np.uintp(indptr[i]), np.uintp(indptr[i + 1])):
            acc += data[j] * x[np.uintp(indices[j])]
        out[i] = acc


@njit(parallel=True, cache=True, nogil=True)
def csr_matvec_blocks(indptr, indices, data, x, block_starts, out):  # pragma: no cover - compiled
    """:func:`csr_matvec_rows` on every row, block ``b`` (rows ``block_starts[b] ..
    block_starts[b+1] - 1``) on one numba thread; ``block_starts`` is non-decreasing from 0 to
    the row count. Rows are never split, so the result does not depend on the blocks."""
    for b in prange(block_starts.size - 1):
        csr_matvec_rows(indptr, indices, data, x, block_starts[b], block_starts[b + 1], out)


@njit(cache=True, nogil=True, inline="always")
def _linear_taps(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, p, j):
    """The two taps of the linear kernel for (pixel ``p``, active voxel ``j``): the arithmetic of
    ``operator._chunk_taps`` one pair at a time. Returns (k0, weight of k0, weight of k0 + 1)."""
    dot_xw = x[j, 0] * w[p, 0] + x[j, 1] * w[p, 1] + x[j, 2] * w[p, 2]
    d_sq = max(x_sq[j] - 2.0 * dot_xw + w_sq[p], 0.0)
    d = np.sqrt(d_sq)
    proj = max(nw[p, 0] * x[j, 0] + nw[p, 1] * x[j, 1] + nw[p, 2] * x[j, 2] - w_dot_nw[p], 0.0)
    amp = proj / (d_sq * d) if d_sq > 0.0 else 0.0
    if not np.isfinite(amp):
        amp = 0.0
    amp *= amp_l[j]
    f = ((d + r_l[j] + path_const[p]) * inv_c - start_ns) / step_ns
    k0 = np.floor(f)
    frac = f - k0
    return int(k0), amp * (1.0 - frac), amp * frac


@njit(cache=True, nogil=True, inline="always")
def _tap_count(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, n_bins, p,
               j):  # pragma: no cover - compiled
    """How many of the pair's two taps fall inside 0..T-1 with a non-zero float32 weight."""
    k0, a, b = _linear_taps(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, p, j)
    return int(0 <= k0 < n_bins and np.float32(a) != 0) + int(0 <= k0 + 1 < n_bins and np.float32(b) != 0)


@njit(parallel=True, cache=True, nogil=True)
def linear_tap_counts(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, n_bins,
                      per_voxel):  # pragma: no cover - compiled
    """Entries of the linear-kernel P per pixel, or with ``per_voxel`` per active voxel (the rows of ``P^T``)."""
    n_pix, m = w.shape[0], x.shape[0]
    by_voxel = 1 if per_voxel else 0
    outer = m if per_voxel else n_pix
    inner = n_pix if per_voxel else m
    counts = np.zeros(outer, np.int64)
    for o in prange(outer):
        c = 0
        for i in range(inner):
            p = by_voxel * i + (1 - by_voxel) * o
            j = by_voxel * o + (1 - by_voxel) * i
            c += _tap_count(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, n_bins,
                            p, j)
        counts[o] = c
    return counts


@njit(parallel=True, cache=True, nogil=True)
def linear_csr_fill(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, n_bins,
                    cols, offsets, indptr, indices, data):  # pragma: no cover - compiled
    """Fill the CSR arrays of the linear-kernel P: row ``p T + k``, columns increasing within a row
    (voxels visited in column order, then a stable counting sort by bin within each pixel)."""
    n_pix, m = w.shape[0], x.shape[0]
    for p in prange(n_pix):
        per_bin = np.zeros(n_bins + 1, np.int64)
        for j in range(m):
            k0, a, b = _linear_taps(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns,
                                    step_ns, p, j)
            if 0 <= k0 < n_bins and np.float32(a) != 0:
                per_bin[k0 + 1] += 1
            if 0 <= k0 + 1 < n_bins and np.float32(b) != 0:
                per_bin[k0 + 2] += 1
        for k in range(n_bins):
            per_bin[k + 1] += per_bin[k]
        base = offsets[p]
        for k in range(n_bins):
            indptr[p * n_bins + k + 1] = base + per_bin[k + 1]
        cursor = per_bin[:n_bins].copy()
        for j in range(m):
            k0, a, b = _linear_taps(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns,
                                    step_ns, p, j)
            if 0 <= k0 < n_bins and np.float32(a) != 0:
                i = base + cursor[k0]
                indices[i] = cols[j]
                data[i] = np.float32(a)
                cursor[k0] += 1
            if 0 <= k0 + 1 < n_bins and np.float32(b) != 0:
                i = base + cursor[k0 + 1]
                indices[i] = cols[j]
                data[i] = np.float32(b)
                cursor[k0 + 1] += 1


@njit(parallel=True, cache=True, nogil=True)
def linear_csr_t_fill(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns, step_ns, n_bins,
                      offsets, indices, data):  # pragma: no cover - compiled
    """Fill the rows of the linear-kernel ``P^T`` (their lengths from :func:`linear_tap_counts` with
    ``per_voxel``) in bin-major column order (column ``k N + p`` is P's row ``p T + k``): active
    voxel ``j``'s entries from ``offsets[j]``, in pixel order (not sorted by column)."""
    n_pix, m = w.shape[0], x.shape[0]
    for j in prange(m):
        i = offsets[j]
        for p in range(n_pix):
            k0, a, b = _linear_taps(x, x_sq, r_l, amp_l, w, w_sq, nw, w_dot_nw, path_const, inv_c, start_ns,
                                    step_ns, p, j)
            if 0 <= k0 < n_bins and np.float32(a) != 0:
                indices[i] = k0 * n_pix + p
                data[i] = np.float32(a)
                i += 1
            if 0 <= k0 + 1 < n_bins and np.float32(b) != 0:
                indices[i] = (k0 + 1) * n_pix + p
                data[i] = np.float32(b)
                i += 1


@njit(cache=True, nogil=True)
def column_square_sums(indices, data, n_cols):  # pragma: no cover - compiled
    """``sum_i data[i]^2`` per column index, float64 (the squared column norms of a CSR matrix)."""
    out = np.zeros(n_cols)
    for i in range(indices.size):
        value = np.float64(data[i])
        out[indices[i]] += value * value
    return out


@njit(cache=True, nogil=True)
def weighted_column_square_sums(indptr, indices, data, row_weights, n_cols):  # pragma: no cover - compiled
    """``sum_i (w_r(i) data[i])^2`` per column index, float64: the squared column norms of
    ``diag(w) A`` for a CSR matrix ``A`` and row weights ``w`` (one per row)."""
    out = np.zeros(n_cols)
    for row in range(indptr.size - 1):
        weight = np.float64(row_weights[row])
        for i in range(indptr[row], indptr[row + 1]):
            value = weight * np.float64(data[i])
            out[indices[i]] += value * value
    return out


@njit(parallel=True, cache=True, nogil=True)
def _copy_threads(src, dst):  # pragma: no cover - compiled
    for i in prange(src.size):
        dst[i] = src[i]


def parallel_copy(src: np.ndarray, dst: np.ndarray) -> None:
    """``dst[:] = src`` (1-d, same dtype and size) on all numba threads, one contiguous part each.

    The threaded STREAM-like reference for :class:`CsrKernel` (``nlospipe bench``): same
    threads and threading layer; an element loop, compiled like the kernel's.
    """
    if src.ndim != 1 or dst.shape != src.shape or dst.dtype != src.dtype:
        raise ValueError(f"parallel_copy: src {src.dtype} {src.shape} and dst {dst.dtype} {dst.shape} differ")
    with _LAUNCH_LOCK:
        _copy_threads(src, dst)


def balanced_row_blocks(indptr: np.ndarray, n_blocks: int) -> np.ndarray:
    """Row boundaries ``r_0 = 0 <= r_1 <= ... <= r_B = R`` of ``B = n_blocks`` blocks of equal cost.

    The cost of rows ``0 .. i-1`` is ``c_i = indptr[i] + i`` (non-zeros plus rows, see the
    module docstring); ``r_b`` is the first row with ``c_{r_b} >= b c_R / B``. Blocks may be
    empty (more blocks than rows). Returns int64 of shape ``(n_blocks + 1,)``.
    """
    n_blocks = int(n_blocks)
    if n_blocks <= 0:
        raise ValueError(f"n_blocks must be positive, got {n_blocks}")
    indptr = np.asarray(indptr)
    n_rows = indptr.size - 1
    cost = indptr.astype(np.int64) + np.arange(n_rows + 1, dtype=np.int64)
    targets = np.arange(n_blocks + 1, dtype=np.float64) * (float(cost[-1]) / n_blocks)
    starts = np.searchsorted(cost, targets, side="left").astype(np.int64)
    starts[0], starts[-1] = 0, n_rows
    return np.minimum(starts, n_rows)


def _index_array(arr: np.ndarray) -> np.ndarray:
    """int32 when every value fits (a copy only if it was wider), else int64."""
    if arr.dtype == np.int32:
        return np.ascontiguousarray(arr)
    if arr.size == 0 or (arr.min() >= 0 and arr.max() <= _INT32_MAX):
        return np.ascontiguousarray(arr, dtype=np.int32)
    return np.ascontiguousarray(arr, dtype=np.int64)


class CsrKernel:
    """``y = A x`` for a CSR matrix ``A`` (float32), threaded over balanced row blocks.

    Parameters
    ----------
    matrix
        A scipy CSR matrix (or array) with float32 values; its arrays are shared, not
        copied. int32 indices are the fast path :func:`nlospipe.forward.operator.build_sparse`
        produces; wider index arrays are narrowed to int32 (one copy) when their values
        fit, else kept int64 (compiled on first use).
    blocks_per_thread
        Row blocks per numba thread (each block is a contiguous row range of about equal
        cost); the threads split the blocks into contiguous runs, so 1 is balanced already.
    parallel_min_cost
        Matrices whose ``nnz + rows`` is below this run :func:`csr_matvec_rows` on the
        calling thread (see :data:`PARALLEL_MIN_COST`); 0 always launches the threads.

    Boundaries are computed once per thread count and kept.
    """

    def __init__(self, matrix, blocks_per_thread: int = 1, parallel_min_cost: int = PARALLEL_MIN_COST):
        if not (sp.issparse(matrix) and matrix.format == "csr"):
            raise TypeError(f"CsrKernel needs a scipy CSR matrix, got {type(matrix).__name__}"
                            f"{'' if not sp.issparse(matrix) else ' in format ' + matrix.format}")
        if matrix.dtype != np.float32:
            raise TypeError(f"CsrKernel needs float32 values, got {matrix.dtype}")
        self.blocks_per_thread = int(blocks_per_thread)
        if self.blocks_per_thread <= 0:
            raise ValueError(f"blocks_per_thread must be positive, got {blocks_per_thread}")
        self.shape = tuple(int(s) for s in matrix.shape)
        self.nnz = int(matrix.nnz)
        self.data = np.ascontiguousarray(matrix.data)
        self.indices = _index_array(matrix.indices)
        self.indptr = _index_array(matrix.indptr)
        self.parallel = self.nnz + self.shape[0] >= int(parallel_min_cost)
        self._starts: dict[int, np.ndarray] = {}

    @property
    def nbytes(self) -> int:
        """Bytes of the three CSR arrays (what every apply must stream)."""
        return int(self.data.nbytes + self.indices.nbytes + self.indptr.nbytes)

    def block_starts(self, n_blocks: int | None = None) -> np.ndarray:
        """Row-block boundaries for ``n_blocks`` (default: threads x blocks_per_thread)."""
        if n_blocks is None:
            n_blocks = numba.get_num_threads() * self.blocks_per_thread
        starts = self._starts.get(n_blocks)
        if starts is None:
            starts = self._starts[n_blocks] = balanced_row_blocks(self.indptr, n_blocks)
        return starts

    def matvec(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``A x`` as float32 of shape ``(R,)``; ``x`` is flattened and cast to float32.

        ``out`` (float32, C-contiguous, ``R`` entries) receives the result when given.
        """
        x = np.ascontiguousarray(np.asarray(x).ravel(), dtype=np.float32)
        if x.size != self.shape[1]:
            raise ValueError(f"CsrKernel: x has {x.size} entries, matrix has {self.shape[1]} columns")
        if out is None:
            out = np.empty(self.shape[0], dtype=np.float32)
        elif out.dtype != np.float32 or out.shape != (self.shape[0],) or not out.flags.c_contiguous:
            raise ValueError(f"CsrKernel: out must be C-contiguous float32 of shape ({self.shape[0]},), "
                             f"got {out.dtype} {out.shape}")
        if not self.parallel or numba.get_num_threads() == 1:
            csr_matvec_rows(self.indptr, self.indices, self.data, x, 0, self.shape[0], out)
            return out
        starts = self.block_starts()
        with _LAUNCH_LOCK:
            csr_matvec_blocks(self.indptr, self.indices, self.data, x, starts, out)
        return out


@njit(parallel=True, cache=True, nogil=True)
def _transpose_counts(indptr, indices, order, block_starts, counts):  # pragma: no cover - compiled
    """``counts[b, c]``: entries of column ``c`` among the rows ``order[i]``, ``i`` in block ``b``."""
    for b in prange(block_starts.size - 1):
        for i in range(block_starts[b], block_starts[b + 1]):
            r = order[i]
            for j in range(indptr[r], indptr[r + 1]):
                counts[b, indices[j]] += 1


@njit(parallel=True, cache=True, nogil=True)
def _transpose_fill(indptr, indices, data, order, block_starts, cursor, out_indices, out_data):  # pragma: no cover
    """Block ``b`` writes its entries of column ``c`` from ``cursor[b, c]`` on (the blocks' slots of a
    column follow each other in block order, so every output row stays sorted)."""
    for b in prange(block_starts.size - 1):
        fill = cursor[b]
        for i in range(block_starts[b], block_starts[b + 1]):
            r = order[i]
            for j in range(indptr[r], indptr[r + 1]):
                c = indices[j]
                out_indices[fill[c]] = i
                out_data[fill[c]] = data[j]
                fill[c] += 1


def transpose_in_row_order(matrix: sp.csr_matrix, order: np.ndarray) -> sp.csr_matrix:
    """CSR of ``(Q A)^T`` for the row permutation ``Q`` that puts row ``order[i]`` of ``A`` at ``i``.

    The CSR-to-CSC transpose visiting the rows in ``order``, in parallel over blocks of output
    columns of equal non-zeros (one per numba thread): each block counts its entries per column,
    the counts give every block its own slots in each output row, and the blocks fill them. The
    column indices of every output row come out sorted. Beyond the output (``nnz (4 + 4) +
    (C + 1) 4`` bytes for float32 values and int32 indices) it keeps a few ``(threads, C)`` int64
    tables (counts and cursors). On the 50 M non-zeros of the validation tilted scene's facet P:
    0.92 s on 2 threads, against 1.58 s for the serial version it replaced.
    ``order`` must be a permutation of ``0 .. R-1`` (not checked beyond its length).
    """
    n_rows, n_cols = matrix.shape
    order = np.ascontiguousarray(order, dtype=np.int64)
    if order.size != n_rows:
        raise ValueError(f"order has {order.size} entries, the matrix {n_rows} rows")
    if n_rows > _INT32_MAX or matrix.nnz > _INT32_MAX:
        raise ValueError("transpose_in_row_order: the matrix does not fit int32 indices")
    src_indptr, src_indices = _index_array(matrix.indptr), _index_array(matrix.indices)
    # blocks of output columns i with equal non-zeros: the cumulative count along the order
    row_nnz = np.diff(src_indptr.astype(np.int64))[order]
    cumulative = np.concatenate([[0], np.cumsum(row_nnz)])
    n_blocks = max(1, min(numba.get_num_threads(), n_rows))
    targets = np.arange(n_blocks + 1) * (cumulative[-1] / n_blocks)
    block_starts = np.searchsorted(cumulative, targets, side="left").astype(np.int64)
    block_starts[0], block_starts[-1] = 0, n_rows
    block_starts = np.minimum(np.maximum.accumulate(block_starts), n_rows)
    counts = np.zeros((n_blocks, n_cols), np.int64)
    with _LAUNCH_LOCK:
        _transpose_counts(src_indptr, src_indices, order, block_starts, counts)
    per_column = counts.sum(axis=0)
    indptr = np.concatenate([[0], np.cumsum(per_column)]).astype(np.int32)
    cursor = indptr[:-1].astype(np.int64)[None, :] + np.cumsum(counts, axis=0) - counts
    indices = np.empty(matrix.nnz, np.int32)
    data = np.empty(matrix.nnz, matrix.dtype)
    with _LAUNCH_LOCK:
        _transpose_fill(src_indptr, src_indices, matrix.data, order, block_starts, np.ascontiguousarray(cursor),
                        indices, data)
    out = sp.csr_matrix((data, indices, indptr), shape=(n_cols, n_rows), copy=False)
    out.has_sorted_indices = True
    return out
