r"""The i-step of Heide et al. 2013: Huber priors in time and space, non-negativity, primal-dual solver.

Objective (REFERENCE.md; all pixels at once, ``u`` (N, T) the normalised transient)
-----------------------------------------------------------------------------------
.. math::

    \min_{u \ge 0}\; \lambda_\mathrm{res} \sum_n w_n \|M u_n - b_n\|^2
      + \sum H_\epsilon(\lambda_t \nabla_t u) + \sum H_\epsilon(\lambda_s \nabla_x u)
      + \sum H_\epsilon(\lambda_s \nabla_y u)

with the Huber function ``H_eps`` (quadratic below ``eps``, linear above), ``nabla_t`` forward
differences along time, ``nabla_x``, ``nabla_y`` differences between horizontally / vertically
neighbouring pixels of the image (only between pixels that are both solved for). Defaults:
``lambda_res = 1``, ``lambda_t = 5``, ``lambda_s = 0.3``, ``eps = 0.05``, 50 iterations.

Scale normalisation (what makes those numbers meaningful)
---------------------------------------------------------
The parameters are dimensionless, so the problem is put in units where they have a fixed meaning:

* **transient in units of its peak**: ``i = s_i u`` with ``s_i`` the 99th percentile over pixels
  of the per-pixel maximum of the (GCV) Tikhonov estimate's positive part, so typical transient
  peaks are ~1 and the Huber threshold ``eps = 0.05`` is 5 % of a peak: smaller steps are smoothed
  quadratically, larger ones kept like total variation;
* **data in units of the noise**: ``b_n = h_n / sigma``, ``M = C s_i / sigma`` and per-pixel weights
  ``w_n = (sigma / sigma_n)^2`` with ``sigma_n`` the pixel's noise standard deviation (from the
  capture's variance over the frames) and ``sigma`` their median, so the data term is
  ``lambda_res`` times the chi-square of the fit. Without a noise estimate ``sigma`` is the RMS
  residual of the Tikhonov fit (a data-driven noise level) and ``w_n = 1``.

Solver
------
``K = [M; lambda_t nabla_t; lambda_s nabla_x; lambda_s nabla_y]``, ``F`` the data term plus the
Huber terms (their conjugate proxes are closed form, :mod:`nlospipe.solvers.primal_dual`),
``G`` the non-negativity indicator (prox: ``max(., 0)``). Diagonal preconditioning
(``tau_j = 1 / sum_i |K_ij|``, ``sigma_i = 1 / sum_j |K_ij|``) balances the ill-conditioned ``M``
against the difference operators. Warm start: the clipped Tikhonov estimate. 50 iterations do not
reach the residual tolerance on the paper rig; the result reports ``converged = False`` then.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from nlospipe import strict
from nlospipe.solvers.istep import IStepResult, residual_stats
from nlospipe.solvers.istep.tikhonov import tikhonov
from nlospipe.solvers.linop import Linop, Vstack
from nlospipe.solvers.primal_dual import ChambollePock, huber, prox_huber_conjugate


@dataclass(frozen=True)
class Heide2013Settings:
    """Weights of the objective (module docstring), iterations and the residual tolerance."""

    lambda_res: float = strict.field_spec(1.0, lo=0.0, lo_open=True, doc="weight of the data term (chi-square units)")
    lambda_t: float = strict.field_spec(5.0, lo=0.0, doc="weight of the temporal Huber prior")
    lambda_s: float = strict.field_spec(0.3, lo=0.0, doc="weight of the spatial Huber prior")
    huber: float = strict.field_spec(0.05, lo=0.0, lo_open=True,
                                     doc="Huber threshold, in units of a typical transient peak")
    iterations: int = strict.field_spec(50, lo=1, doc="primal-dual iterations")
    tol: float = strict.field_spec(1e-3, lo=0.0, doc="relative primal and dual residual to stop at")
    nonnegative: bool = strict.field_spec(True, doc="constrain i >= 0")

    def __post_init__(self):
        strict.check_fields(self)


class RowsTimesMatrix(Linop):
    """``u (N, T) -> u M^T (N, R)``: the same small matrix ``M`` (R, T) applied to every pixel."""

    def __init__(self, matrix: np.ndarray, n: int, dtype=np.float32):
        matrix = np.ascontiguousarray(matrix, dtype)
        super().__init__((n, matrix.shape[0]), (n, matrix.shape[1]), dtype)
        self.m, self.mt = matrix, np.ascontiguousarray(matrix.T)

    def _forward(self, x):
        return x @ self.mt

    def _adjoint(self, y):
        return y @ self.m


class TimeDifference(Linop):
    """``(D u)_{n,t} = w (u_{n,t+1} - u_{n,t})``, shape (N, T) -> (N, T-1)."""

    def __init__(self, n: int, t: int, weight: float, dtype=np.float32):
        super().__init__((n, t - 1), (n, t), dtype)
        self.w = np.dtype(dtype).type(weight)

    def _forward(self, x):
        return self.w * (x[:, 1:] - x[:, :-1])

    def _adjoint(self, y):
        out = np.zeros(self.ishape, self.dtype)
        out[:, 1:] += y
        out[:, :-1] -= y
        return self.w * out


class PairDifference(Linop):
    """``(D u)_{p,t} = w (u_{b_p,t} - u_{a_p,t})`` for pixel pairs ``(a_p, b_p)`` (each pixel at most once in
    ``a`` and in ``b``)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, n: int, t: int, weight: float, dtype=np.float32):
        super().__init__((len(a), t), (n, t), dtype)
        self.a, self.b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        self.w = np.dtype(dtype).type(weight)

    def _forward(self, x):
        return self.w * (x[self.b] - x[self.a])

    def _adjoint(self, y):
        out = np.zeros(self.ishape, self.dtype)
        out[self.b] += y
        out[self.a] -= y
        return self.w * out


def neighbour_pairs(pixel_index: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Index pairs ``(a, b)`` of horizontally (b right of a) and vertically (b below a) adjacent pixels."""
    rc = np.asarray(pixel_index, np.int64)
    if len(rc) == 0:
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        return empty, empty
    width = int(rc[:, 1].max()) + 2
    key = rc[:, 0] * width + rc[:, 1]
    lookup = {int(k): i for i, k in enumerate(key)}
    out = []
    for dr, dc in ((0, 1), (1, 0)):
        a, b = [], []
        for i, (r, c) in enumerate(rc):
            j = lookup.get(int((r + dr) * width + c + dc))
            if j is not None:
                a.append(i)
                b.append(j)
        out.append((np.asarray(a, np.int64), np.asarray(b, np.int64)))
    return out[0], out[1]


def heide2013(correlation: np.ndarray, measurements: np.ndarray, pixel_index: np.ndarray,
              settings: Heide2013Settings = Heide2013Settings(), noise_std: np.ndarray | None = None,
              callback=None) -> IStepResult:
    """Solve the i-step for all pixels (module docstring).

    Parameters
    ----------
    correlation
        ``C`` (M, T), DN per electron.
    measurements
        ``H`` (N, M), DN.
    pixel_index
        (N, 2) image row and column of every pixel (for the spatial prior).
    noise_std
        (N,) or (N, M) noise standard deviation of ``H`` (DN), or None.
    callback
        Called with each :class:`~nlospipe.solvers.primal_dual.PDRecord`.
    """
    t0 = time.perf_counter()
    c = np.asarray(correlation, np.float64)
    h = np.asarray(measurements, np.float64)
    n, t = h.shape[0], c.shape[1]
    start = tikhonov(c, h, noise_std=noise_std)
    peaks = np.maximum(start.transient, 0.0).max(axis=1) if n else np.zeros(0)
    scale = float(np.percentile(peaks, 99)) if n else 0.0
    info: dict = {"warm_start": "tikhonov", "tikhonov_rel_lambda": start.info.get("rel_lambda")}
    if not np.isfinite(scale) or scale <= 0 or not np.any(h):
        transient = np.zeros((n, t))
        rel, chi2 = residual_stats(c, h, transient, noise_std)
        info["note"] = "no signal: the transient is zero"
        return IStepResult(transient, rel, chi2, time.perf_counter() - t0, True, 0, info)
    if noise_std is not None:
        pixel_sd = np.sqrt(np.mean(np.square(np.broadcast_to(noise_std, h.shape)), axis=1))
        good = np.isfinite(pixel_sd) & (pixel_sd > 0)
        sigma = float(np.median(pixel_sd[good])) if good.any() else float("nan")
        pixel_sd = np.where(good, pixel_sd, sigma)
        info["noise"] = "capture variance"
    else:
        pixel_sd = None
        sigma = float(np.sqrt(np.mean((start.transient @ c.T - h) ** 2)))
        info["noise"] = "Tikhonov residual"
    if not np.isfinite(sigma) or sigma <= 0:
        sigma = 1e-3 * float(np.sqrt(np.mean(h**2)))
        info["noise"] += " (floored at 1e-3 of the RMS measurement)"
    weights = np.ones(n) if pixel_sd is None else (sigma / np.maximum(pixel_sd, 1e-3 * sigma)) ** 2
    info.update(transient_scale=scale, noise_sigma_dn=sigma)

    dtype = np.float32
    rows = np.flatnonzero(np.abs(c).sum(axis=1) > 0)        # all-zero rows of C (missing frequencies) carry nothing
    info["zero_rows_of_C"] = int(c.shape[0] - len(rows))
    m_norm = c[rows] * (scale / sigma)
    b = (h[:, rows] / sigma).astype(dtype)
    w_rows = (settings.lambda_res * weights).astype(dtype)[:, None]
    blocks: list[Linop] = [RowsTimesMatrix(m_norm, n, dtype)]
    sig_blocks = [np.broadcast_to(1.0 / np.abs(m_norm).sum(axis=1), (n, len(rows)))]
    col_sum = np.broadcast_to(np.abs(m_norm).sum(axis=0), (n, t)).astype(np.float64)
    if settings.lambda_t > 0 and t > 1:
        blocks.append(TimeDifference(n, t, settings.lambda_t, dtype))
        sig_blocks.append(np.full((n, t - 1), 1.0 / (2 * settings.lambda_t)))
        count = np.full(t, 2.0)
        count[[0, -1]] = 1.0
        col_sum = col_sum + settings.lambda_t * count[None, :]
    if settings.lambda_s > 0:
        for a, bb in neighbour_pairs(pixel_index):
            if len(a) == 0:
                continue
            blocks.append(PairDifference(a, bb, n, t, settings.lambda_s, dtype))
            sig_blocks.append(np.full((len(a), t), 1.0 / (2 * settings.lambda_s)))
            touches = np.bincount(a, minlength=n) + np.bincount(bb, minlength=n)
            col_sum = col_sum + settings.lambda_s * touches[:, None]
        op = Vstack(blocks)
    tau = (1.0 / np.maximum(col_sum, 1e-30)).astype(dtype)
    sigma_steps = np.concatenate([s.ravel() for s in sig_blocks]).astype(dtype)
    eps = settings.huber

    # the data block's prox_squared_distance_conjugate, (q - s b) / (1 + s / (2 w)), with its fixed parts precomputed
    data_steps = op.split(sigma_steps)[0]
    data_gain = (1.0 / (1.0 + data_steps / (2.0 * w_rows))).astype(dtype)
    data_offset = (data_steps * b * data_gain).astype(dtype)

    def prox_fstar(step, q):
        out = np.empty_like(q)
        parts, steps, targets = op.split(q), op.split(step), op.split(out)
        np.multiply(parts[0], data_gain, out=targets[0])
        targets[0] -= data_offset
        for step_k, part, target in zip(steps[1:], parts[1:], targets[1:]):
            target[...] = prox_huber_conjugate(step_k, part, eps)
        return out

    def prox_g(step, v):
        return np.maximum(v, 0) if settings.nonnegative else v

    def objective(x, kx):
        parts = op.split(kx)
        value = float(np.sum(w_rows * (parts[0] - b) ** 2))
        return value + sum(float(huber(p, eps).sum()) for p in parts[1:])

    x0 = np.maximum(start.transient / scale, 0) if settings.nonnegative else start.transient / scale
    solver = ChambollePock(op, prox_g, prox_fstar, tau, sigma_steps, objective, settings.tol, settings.iterations)
    result = solver.run(x0.astype(dtype), callback=callback)
    u = result.x
    if not np.all(np.isfinite(u)):
        u = x0
        info["note"] = "the solver produced non-finite values; returned the warm start"
    transient = np.asarray(u, np.float64) * scale
    rel, chi2 = residual_stats(c, h, transient, noise_std)
    last = result.history[-1] if result.history else None
    info.update(stopped=result.stopped,
                primal_residual=None if last is None else last.primal_residual,
                dual_residual=None if last is None else last.dual_residual,
                objective_first=None if not result.history else result.history[0].objective,
                objective_last=None if last is None else last.objective,
                history=[[r.iteration, r.primal_residual, r.dual_residual, r.objective] for r in result.history])
    return IStepResult(transient, rel, chi2, time.perf_counter() - t0, bool(result.converged and "note" not in info),
                       result.iterations, info)
