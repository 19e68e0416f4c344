r"""First-order primal-dual algorithm (Chambolle & Pock 2011) with diagonal preconditioning.

Problem
-------
.. math::

    \min_x \; G(x) + F(K x)

with ``K`` a :class:`~nlospipe.solvers.linop.Linop` and ``G``, ``F`` convex with cheap proximal
maps. The saddle-point form is ``min_x max_y <K x, y> + G(x) - F^*(y)``.

Iteration (Pock & Chambolle 2011, "Diagonal preconditioning for first order primal-dual
algorithms", with diagonal step arrays ``T = diag(tau)``, ``S = diag(sigma)``)::

    x+ = prox_{T G}(x - T K^T y)
    y+ = prox_{S F*}(y + S K (2 x+ - x))

Any ``tau_j = 1 / sum_i |K_ij|`` and ``sigma_i = 1 / sum_j |K_ij|`` (their ``alpha = 1``) guarantee
convergence; scalars with ``tau sigma ||K||^2 < 1`` are the classic choice. The prox maps use the
one convention of :mod:`nlospipe.solvers.prox`, here in the metric of the step array:
``prox_{T G}(v) = argmin_x 1/2 ||x - v||^2_{T^-1} + G(x)``, element-wise for separable ``G``.

Residuals (Goldstein, Li, Yuan 2013, with the preconditioned metric), after every step::

    primal  p = || T^-1 (x - x+) - K^T (y - y+) ||
    dual    d = || S^-1 (y - y+) - K (x - x+) ||

each reported relative to ``||T^-1 x+|| + ||K^T y+||`` and ``||S^-1 y+|| + ||K x+||``. The solver
stops when both relative residuals fall below ``tol``, or after ``max_iter`` steps; ``done()`` and
the result say which (``converged``). Each step applies ``K`` once and ``K^T`` once: ``K x`` and
``K^T y`` of the current iterates are kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .linop import Linop


@dataclass
class PDRecord:
    """One iteration: relative primal and dual residuals, objective (if given) and wall time (s)."""

    iteration: int
    primal_residual: float
    dual_residual: float
    objective: float
    seconds: float


@dataclass
class PDResult:
    x: np.ndarray
    y: np.ndarray
    converged: bool
    iterations: int
    history: list[PDRecord] = field(default_factory=list)
    stopped: str = ""


class ChambollePock:
    """Preconditioned primal-dual solver with setup / step / done (module docstring).

    Parameters
    ----------
    op
        ``K``.
    prox_g
        ``prox_g(tau, v) -> x``: prox of ``G`` with step array ``tau`` (shape of ``x`` or scalar).
    prox_fstar
        ``prox_fstar(sigma, q) -> y``: prox of ``F^*`` with step array ``sigma``.
    tau, sigma
        Step arrays (or scalars); see the module docstring for admissible choices.
    objective
        Optional ``objective(x, Kx) -> float`` evaluated after each step from the kept ``K x``.
    tol, max_iter
        Stopping rule on both relative residuals.
    """

    def __init__(self, op: Linop, prox_g: Callable, prox_fstar: Callable, tau, sigma,
                 objective: Callable | None = None, tol: float = 1e-3, max_iter: int = 100):
        if max_iter < 0 or tol < 0:
            raise ValueError("ChambollePock: max_iter and tol must be non-negative")
        self.op, self.prox_g, self.prox_fstar = op, prox_g, prox_fstar
        self.tau = np.asarray(tau, op.dtype)
        self.sigma = np.asarray(sigma, op.dtype)
        self.objective = objective
        self.tol, self.max_iter = float(tol), int(max_iter)

    def setup(self, x0: np.ndarray | None = None, y0: np.ndarray | None = None) -> None:
        dtype = self.op.dtype
        self.x = np.zeros(self.op.ishape, dtype) if x0 is None else np.asarray(x0, dtype).reshape(self.op.ishape).copy()
        self.y = np.zeros(self.op.oshape, dtype) if y0 is None else np.asarray(y0, dtype).reshape(self.op.oshape).copy()
        self.kx = self.op.forward(self.x)
        self.kty = self.op.adjoint(self.y)
        self.iteration = 0
        self.history: list[PDRecord] = []
        self.last_primal = self.last_dual = np.inf
        self.stopped = ""
        self._t0 = time.perf_counter()

    def step(self) -> PDRecord:
        x_new = self.prox_g(self.tau, self.x - self.tau * self.kty)
        kx_new = self.op.forward(x_new)
        work = np.multiply(kx_new, 2, dtype=self.op.dtype)          # y + S K (2 x+ - x), in one buffer
        work -= self.kx
        work *= self.sigma
        work += self.y
        y_new = self.prox_fstar(self.sigma, work)
        kty_new = self.op.adjoint(y_new)
        primal = float(np.linalg.norm((self.x - x_new) / self.tau - (self.kty - kty_new)))
        p_scale = float(np.linalg.norm(x_new / self.tau) + np.linalg.norm(kty_new))
        np.subtract(self.y, y_new, out=work)                        # S^-1 (y - y+) - K (x - x+)
        work /= self.sigma
        work -= self.kx
        work += kx_new
        dual = float(np.linalg.norm(work))
        np.divide(y_new, self.sigma, out=work)
        d_scale = float(np.linalg.norm(work) + np.linalg.norm(kx_new))
        self.x, self.kx, self.y, self.kty = x_new, kx_new, y_new, kty_new
        self.iteration += 1
        self.last_primal = primal / p_scale if p_scale > 0 else primal
        self.last_dual = dual / d_scale if d_scale > 0 else dual
        obj = float(self.objective(self.x, self.kx)) if self.objective is not None else float("nan")
        record = PDRecord(self.iteration, self.last_primal, self.last_dual, obj, time.perf_counter() - self._t0)
        self.history.append(record)
        if not (np.isfinite(self.last_primal) and np.isfinite(self.last_dual)):
            self.stopped = "non-finite residual"
        return record

    @property
    def converged(self) -> bool:
        return self.last_primal <= self.tol and self.last_dual <= self.tol

    def done(self) -> bool:
        if self.stopped:
            return True
        if self.converged:
            self.stopped = "converged"
            return True
        if self.iteration >= self.max_iter:
            self.stopped = "max_iter"
            return True
        return False

    def run(self, x0=None, y0=None, callback: Callable[[PDRecord], None] | None = None) -> PDResult:
        self.setup(x0, y0)
        while not self.done():
            record = self.step()
            if callback is not None:
                callback(record)
        return PDResult(self.x, self.y, self.converged, self.iteration, self.history, self.stopped)


def huber(z: np.ndarray, threshold: float) -> np.ndarray:
    r"""Huber function ``h_eps(z) = z^2 / (2 eps)`` for ``|z| <= eps``, ``|z| - eps / 2`` beyond, element-wise."""
    a = np.abs(z)
    return np.where(a <= threshold, 0.5 * a * a / threshold, a - 0.5 * threshold)


def prox_huber_conjugate(sigma, q: np.ndarray, threshold: float) -> np.ndarray:
    r"""Prox of the conjugate of the Huber function, ``h_eps^*(p) = eps/2 p^2 + ind(|p| <= 1)``:

    .. math::  \operatorname{argmin}_p \tfrac12 (p - q)^2 / \sigma + \tfrac{\epsilon}{2} p^2
               \text{ s.t. } |p| \le 1 \;=\; \operatorname{clip}(q / (1 + \sigma \epsilon), -1, 1).
    """
    return np.clip(q / (1.0 + sigma * threshold), -1.0, 1.0)


def prox_squared_distance_conjugate(sigma, q: np.ndarray, b: np.ndarray, weight: float) -> np.ndarray:
    r"""Prox of the conjugate of ``F(z) = w ||z - b||^2``, ``F^*(p) = <p, b> + ||p||^2 / (4 w)``:

    .. math::  \operatorname{argmin}_p \tfrac12 \|p - q\|^2_{\Sigma^{-1}} + F^*(p)
               \;=\; (q - \sigma b) / (1 + \sigma / (2 w)).
    """
    return (q - sigma * b) / (1.0 + sigma / (2.0 * weight))
