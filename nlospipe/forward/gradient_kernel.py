r"""The least-squares gradient ``A^T W (W A x - b)`` in one pass over a CSR matrix (numba).

A gradient method (FISTA in :mod:`nlospipe.solvers.nnls`) needs, every iteration, the residual
``r = W A x - b`` and the gradient ``g = A^T W r`` for the stored transport ``A = P`` and the
noise weights ``W = diag(w)``. With :class:`~nlospipe.forward.kernels.CsrKernel` that is two
products, one on ``P`` and one on the CSR matrix of ``P^T``, each streaming its own copy of the
values and indices. Here one pass over the rows of ``P`` does both: for row ``i``

.. math::

    r_i = w_i \sum_j a_{ij} x_j - b_i, \qquad g_j \mathrel{+}= a_{ij} w_i r_i
    \quad (a_{ij} \ne 0),

the scatter reading the row's values and indices again while they are still in cache. The
rows are split into contiguous blocks of equal non-zeros, one per numba thread, and each
block adds into its own copy of ``g`` (``threads x n`` floats); the copies are summed at the
end. ``g`` and ``x`` are indexed by the *active* columns only (the voxels the data support
keeps, ``n``), renumbered ``0 .. n-1`` in the order of the matrix's column indices, so both
vectors stay in a core's cache (``n`` = 2-30 thousand on the validation renders), and the
renumbered indices fit 16 bits when ``n <= 65536`` (2 bytes a non-zero instead of 4).

Bytes streamed per gradient: ``nnz (4 + 2)`` (or ``nnz (4 + 4)`` beyond 65536 active columns)
plus ``R`` row pointers, weights and data, against ``2 nnz (4 + 4)`` for the two products.
The transpose is no longer needed at all (``nnz (4 + 4)`` bytes of memory less).

Accumulation: float32 for the row sums (as :class:`~nlospipe.forward.kernels.CsrKernel`),
float32 for each block's copy of ``g``, the copies summed in float64, and ``||r||^2`` in
float64. The gradient differs from the two-product one by rounding only (a test bounds the
difference against a float64 product).
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from nlospipe.forward.kernels import _LAUNCH_LOCK, balanced_row_blocks

U16_MAX_COLUMNS = np.iinfo(np.uint16).max + 1
"""Active columns up to which the renumbered column indices are stored as uint16."""


@njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _residual_gradient_blocks(indptr, cols, data, x, b, w, block_starts, partial, misfit):  # pragma: no cover
    """Block ``k`` (rows ``block_starts[k] .. block_starts[k+1] - 1``) writes its part of the
    gradient into ``partial[k]`` and its part of ``||r||^2`` into ``misfit[k]``."""
    for k in prange(block_starts.size - 1):
        g = partial[k]
        g[:] = 0.0
        total = 0.0
        for i in range(block_starts[k], block_starts[k + 1]):
            lo, hi = np.uintp(indptr[i]), np.uintp(indptr[i + 1])
            acc = np.float32(0.0)
            for j in range(lo, hi):
                acc += data[j] * x[np.uintp(cols[j])]
            r = w[i] * acc - b[i]
            total += np.float64(r) * np.float64(r)
            wr = w[i] * r
            if wr != 0.0:
                for j in range(lo, hi):
                    g[np.uintp(cols[j])] += data[j] * wr
        misfit[k] = total


@njit(cache=True, nogil=True)
def _columns_present(indices, n_cols):  # pragma: no cover
    """Whether each of ``n_cols`` columns holds a non-zero (one pass over the column indices)."""
    present = np.zeros(n_cols, np.bool_)
    for j in range(indices.size):
        c = indices[j]
        if c < 0 or c >= n_cols:  # a damaged matrix: refuse rather than write outside the array
            raise ValueError("ResidualGradientKernel: a column index lies outside the matrix")
        present[c] = True
    return present


@njit(parallel=True, cache=True, nogil=True)
def _renumber_into(indices, renumber, out):  # pragma: no cover
    """``out[j] = renumber[indices[j]]``: the column indices in the active numbering (in place of
    numpy's gather, which took four times as long on 36 M non-zeros)."""
    for j in prange(indices.size):
        out[j] = renumber[indices[j]]


class ResidualGradientKernel:
    """``(A^T W (W A x - b), ||W A x - b||^2)`` for a CSR matrix ``A`` (float32), in one pass.

    Parameters
    ----------
    matrix
        scipy CSR matrix of shape ``(R, C)`` with float32 values (its values and row pointers
        are shared, not copied).
    n_blocks
        Row blocks (default: the numba threads at the first call).

    ``x`` and the gradient have ``C`` entries (the full volume); only the active columns (those
    with a non-zero, :attr:`active`) are read and written, the others of the gradient are 0.
    :meth:`on_active` takes and returns the active entries alone.
    """

    def __init__(self, matrix, n_blocks: int | None = None):
        if not (sp.issparse(matrix) and matrix.format == "csr"):
            raise TypeError(f"ResidualGradientKernel needs a scipy CSR matrix, got {type(matrix).__name__}")
        if matrix.dtype != np.float32:
            raise TypeError(f"ResidualGradientKernel needs float32 values, got {matrix.dtype}")
        self.shape = tuple(int(s) for s in matrix.shape)
        with _LAUNCH_LOCK:
            self.active = np.flatnonzero(_columns_present(matrix.indices, self.shape[1]))
        dtype = np.uint16 if self.active.size <= U16_MAX_COLUMNS else np.int32
        renumber = np.zeros(self.shape[1], dtype)
        renumber[self.active] = np.arange(self.active.size)
        self.cols = np.empty(matrix.indices.size, dtype)
        with _LAUNCH_LOCK:
            _renumber_into(matrix.indices, renumber, self.cols)
        self.data = np.ascontiguousarray(matrix.data)
        self.indptr = np.ascontiguousarray(matrix.indptr)
        self._n_blocks = n_blocks
        self._starts = None
        self._unit_weights = None

    def __call__(self, x: np.ndarray, b: np.ndarray | None = None, weights=None) -> tuple[np.ndarray, float]:
        """The gradient (float32, ``C`` entries) and ``||W A x - b||^2`` (float); ``b`` None is 0,
        ``weights`` None is ``W = I``, else ``R`` row weights (float32, C-contiguous)."""
        x = np.asarray(x, np.float32).ravel()
        if x.size != self.shape[1]:
            raise ValueError(f"ResidualGradientKernel: x has {x.size} entries, matrix has {self.shape[1]} columns")
        active_gradient, misfit = self.on_active(x[self.active], b, weights)
        gradient = np.zeros(self.shape[1], np.float32)
        gradient[self.active] = active_gradient
        return gradient, misfit

    def on_active(self, x_active: np.ndarray, b: np.ndarray | None = None,
                  weights=None) -> tuple[np.ndarray, float]:
        """As the call, with ``x`` and the gradient given on the active columns only
        (:attr:`active`, ``n`` entries): what a solver that iterates on those columns calls, so
        that nothing of the size of the whole volume is read or written per product."""
        x_active = np.ascontiguousarray(x_active, np.float32).ravel()
        if x_active.size != self.active.size:
            raise ValueError(f"ResidualGradientKernel: x has {x_active.size} entries, the matrix has "
                             f"{self.active.size} active columns")
        b = (np.zeros(self.shape[0], np.float32) if b is None
             else np.ascontiguousarray(np.asarray(b, np.float32).ravel()))
        if b.size != self.shape[0]:
            raise ValueError(f"ResidualGradientKernel: b has {b.size} entries, matrix has {self.shape[0]} rows")
        if weights is None:
            if self._unit_weights is None:
                self._unit_weights = np.ones(self.shape[0], np.float32)
            w = self._unit_weights
        else:
            w = np.ascontiguousarray(weights, np.float32).ravel()
            if w.size != self.shape[0]:
                raise ValueError(f"ResidualGradientKernel: {w.size} row weights for {self.shape[0]} rows")
        if self._starts is None:
            self._starts = balanced_row_blocks(self.indptr, self._n_blocks or numba.get_num_threads())
        n_blocks = self._starts.size - 1
        partial = np.empty((n_blocks, self.active.size), np.float32)
        misfit = np.zeros(n_blocks)
        with _LAUNCH_LOCK:
            _residual_gradient_blocks(self.indptr, self.cols, self.data, x_active, b, w, self._starts, partial,
                                      misfit)
        return partial.sum(axis=0, dtype=np.float64).astype(np.float32), float(misfit.sum())
