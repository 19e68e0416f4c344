r"""Power method for the squared spectral norm of a linear operator."""

from __future__ import annotations

import numpy as np

from .linop import Linop


def operator_norm_squared(
    op: Linop,
    iterations: int = 100,
    tol: float = 1e-5,
    rng: np.random.Generator | int | None = None,
    start: np.ndarray | None = None,
) -> float:
    r"""Estimate ``||A||_2^2 = lambda_max(A^H A)`` by the power method on ``A.N``.

    Starting from a random unit vector ``x_0`` (standard normal, so almost
    surely not orthogonal to the top singular vector),

    .. math::

        \sigma_k = \|A x_k\|^2 = x_k^T A^H A x_k,\qquad
        x_{k+1} = \frac{A^H A x_k}{\|A^H A x_k\|},

    until ``|sigma_k - sigma_{k-1}| <= tol sigma_k`` or ``iterations`` steps.
    The Rayleigh quotient ``sigma_k`` increases towards ``||A||_2^2`` from
    below, so the estimate is a lower bound; callers that need a safe step
    (ADMM's ``mu = 0.5 / (rho ||K||^2)``) keep a margin.

    Parameters
    ----------
    op
        The operator ``A``.
    iterations
        Maximum number of power iterations (each one ``A`` and one ``A^H``).
    tol
        Relative change of the estimate at which to stop.
    rng
        Generator or seed for the random start.
    start
        A start vector (``op.ishape``) instead of the random one. For an operator with
        non-negative entries (``P``, its weighted and column-normalised forms) the top singular
        vector is non-negative (Perron-Frobenius), and a positive start lies close to it: on the
        validation renders the estimate settled in 5-7 steps against 7-13 from a random start.

    Returns
    -------
    float
        Estimate of ``||A||_2^2`` (0 for the zero operator).
    """
    if iterations < 1:
        raise ValueError("operator_norm_squared: iterations must be >= 1")
    if start is None:
        x = np.random.default_rng(rng).standard_normal(op.ishape).astype(op.dtype)
    else:
        x = np.array(np.broadcast_to(start, op.ishape), dtype=op.dtype)
        if not np.any(x):
            raise ValueError("operator_norm_squared: the start vector is zero")
    x /= np.linalg.norm(x)
    estimate = 0.0
    for k in range(iterations):
        y, new = op.residual_gradient(x)  # A^H A x and ||A x||^2
        y_norm = float(np.linalg.norm(y.astype(np.float64, copy=False)))
        if y_norm == 0.0 or not np.isfinite(y_norm):
            return new if np.isfinite(new) else estimate
        x = (y / y_norm).astype(op.dtype, copy=False)
        if k > 0 and abs(new - estimate) <= tol * new:
            return new
        estimate = new
    return estimate
