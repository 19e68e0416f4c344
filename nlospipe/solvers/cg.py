r"""Conjugate gradients for symmetric positive definite operators.

Solves ``A x = b`` for a :class:`~nlospipe.solvers.linop.Linop` ``A`` with
``A = A^H`` and ``A > 0`` (e.g. ``P^T P + (1/mu) I`` in the ADMM v-step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .linop import Linop


@dataclass(frozen=True)
class CGInfo:
    """Outcome of :func:`conjugate_gradient`.

    Attributes
    ----------
    iterations
        Number of CG iterations (operator applications after the first residual).
    relative_residual
        ``||b - A x|| / ||b||`` from the CG recursion at exit (0 for ``b = 0``).
    converged
        ``relative_residual <= tol``.
    """

    iterations: int
    relative_residual: float
    converged: bool


def conjugate_gradient(
    op: Linop,
    b: np.ndarray,
    x0: np.ndarray | None = None,
    tol: float = 1e-6,
    max_iter: int = 100,
) -> tuple[np.ndarray, CGInfo]:
    r"""Solve ``A x = b`` for symmetric positive definite ``A`` by conjugate gradients.

    Standard Hestenes-Stiefel CG started from ``x0``:

    .. math::

        r_0 = b - A x_0,\; p_0 = r_0,\qquad
        \alpha_k = \frac{r_k^T r_k}{p_k^T A p_k},\;
        x_{k+1} = x_k + \alpha_k p_k,\;
        r_{k+1} = r_k - \alpha_k A p_k,\;
        p_{k+1} = r_{k+1} + \frac{r_{k+1}^T r_{k+1}}{r_k^T r_k} p_k ,

    stopped when ``||r_k|| <= tol ||b||`` or after ``max_iter`` iterations.
    The problem is solved for ``b / ||b||`` (and ``x0 / ||b||``) and the
    solution scaled back, so the recursion never sees very large or very small
    numbers whatever the scale of ``b``. ``b = 0`` returns ``x = 0`` (the unique
    solution) without applying ``A``. A breakdown (``p^T A p <= 0`` or a
    non-finite value, i.e. ``A`` not positive definite in floating point) stops
    the iteration at the last finite iterate with ``converged=False``.

    Parameters
    ----------
    op
        Symmetric positive definite operator, ``ishape == oshape``.
    b
        Right-hand side, shape ``op.oshape``.
    x0
        Warm start (zeros if omitted).
    tol
        Relative residual tolerance.
    max_iter
        Maximum number of iterations (0 returns the warm start).

    Returns
    -------
    x : numpy.ndarray
        Solution estimate, shape ``op.ishape``, dtype ``op.dtype``.
    info : CGInfo
        Iterations, relative residual, convergence flag.
    """
    if op.ishape != op.oshape:
        raise ValueError(f"conjugate_gradient: operator must be square, got {op}")
    if tol < 0 or max_iter < 0:
        raise ValueError("conjugate_gradient: tol and max_iter must be non-negative")
    dtype = op.dtype
    b = np.asarray(b)
    if b.shape != op.oshape:
        raise ValueError(f"conjugate_gradient: b has shape {b.shape}, expected {op.oshape}")
    b_norm = float(np.linalg.norm(b.astype(np.float64, copy=False)))
    if not np.isfinite(b_norm):
        raise ValueError("conjugate_gradient: b is not finite")
    if b_norm == 0.0:
        return np.zeros(op.ishape, dtype=dtype), CGInfo(0, 0.0, True)

    b_unit = (b / b_norm).astype(dtype)
    if x0 is None:
        x = np.zeros(op.ishape, dtype=dtype)
        r = b_unit.copy()
    else:
        x0 = np.asarray(x0)
        if x0.shape != op.ishape:
            raise ValueError(f"conjugate_gradient: x0 has shape {x0.shape}, expected {op.ishape}")
        x = (x0 / b_norm).astype(dtype)
        r = b_unit - op.forward(x)
        if not np.all(np.isfinite(r)):
            x = np.zeros(op.ishape, dtype=dtype)
            r = b_unit.copy()

    rr = float(np.vdot(r, r))
    rel = float(np.sqrt(rr))
    p = r.copy()
    iterations = 0
    while rel > tol and iterations < max_iter:
        ap = op.forward(p)
        pap = float(np.vdot(p, ap))
        if not (np.isfinite(pap) and pap > 0.0):
            break
        alpha = rr / pap
        x_new = x + alpha * p
        r_new = r - alpha * ap
        rr_new = float(np.vdot(r_new, r_new))
        if not np.isfinite(rr_new):
            break
        x, r = x_new, r_new
        iterations += 1
        rel = float(np.sqrt(rr_new))
        p = r + (rr_new / rr) * p
        rr = rr_new
    x = (x * b_norm).astype(dtype, copy=False)
    return x, CGInfo(iterations, rel, bool(rel <= tol))


cg = conjugate_gradient
