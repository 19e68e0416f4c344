r"""Non-negative least squares by accelerated projected gradient (FISTA), Jacobi-preconditioned.

Problem, for a data operator ``A`` (volume -> data) and data ``b``:

.. math::

    \min_{v \ge 0} \tfrac12 \|A v - b\|^2 \;[+\ \theta \|D v\|_1]

solved in the column-normalised variable ``w = D v / R``, ``D = diag(||A e_j||)`` and ``R`` the
largest column norm, so every column of ``A D^{-1} R`` has norm ``R``: one step size then suits
voxels near the wall and far from it (``||A e_j||`` falls as about ``1/r^4``), and the optional L1
term ``theta ||w||_1`` penalises each voxel's contribution to the data, not its albedo. Voxels no
data sees (zero columns) stay zero.

FISTA (Beck and Teboulle 2009) with step ``1 / L``, ``L = ||A D^{-1} R||^2`` from the power method
(with a 2 % margin, the power method's estimate being a lower bound; started on the support,
near the top singular vector where ``A >= 0``), and adaptive restart
(O'Donoghue and Candes 2015: the momentum is reset when the step goes against the gradient), so
the iteration is monotone in practice. Stops when ``||w_k - w_{k-1}|| <= tol ||w_k||`` or after
``max_iter`` iterations.

The iterate stays 0 on the zero columns of ``A``, so where ``A`` says which columns those are
(:meth:`~nlospipe.solvers.linop.Linop.on_active`: the stored transport's active voxels, with its
row weights, column scales and the zeros of empty patches) the loop runs on the others alone,
and nothing of the whole volume's size is read or written per iteration. The iterates are the
same where ``column_norms`` are 0 on ``A``'s empty columns, as ``reconstruct``'s exact norms are
(the validation volumes came out bit-identical). On the validation ``letters`` (180 000 voxels,
2-5 thousand of them active) the time per iteration outside the compiled product fell from 2.1
to 0.5 ms (cProfile of both solves, 289 products).

Scale: ``b`` is divided by ``||b||_inf`` before the solve and the result multiplied back, and
``theta`` is relative to ``||(A D^{-1} R)^T b||_inf`` (the weight at which ``w = 0`` is optimal), so
the same settings give the same volume, up to the data's scale, for data of any units.

Why this solver for time-resolved transients: with a depth sampling as fine as the data's time
resolution (:func:`nlospipe.rig.geometry.auto_depth_substeps`) the model explains the
independent renders of ``../shared/validation`` to 6-10 % (time blur of 1 cm), and the plain
non-negative fit found the objects there better than the paper's priors did on the same model
(docs/reconstruct.md has the numbers).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from nlospipe.solvers.admm import ADMMResult, IterationRecord
from nlospipe.solvers.linop import Compose, Linop, Multiply
from nlospipe.solvers.power import operator_norm_squared
from nlospipe.strict import check_fields, field_spec


@dataclass(frozen=True, kw_only=True)
class NNLSSettings:
    """``max_iter`` iterations at most (``facet_max_iter`` in the solve on facets of the orientation
    pass, :func:`nlospipe.reconstruction.problem.solve_problem`), ``tol`` relative change at which to
    stop, ``l1_weight`` theta relative to the weight at which the empty volume is optimal (0: plain
    NNLS)."""

    max_iter: int = field_spec(60, lo=1, doc="iterations at most (60: measured, docs/reconstruct.md)")
    facet_max_iter: int = field_spec(200, lo=1,
                                     doc="iterations at most in the orientation pass's solve on facets "
                                         "(200: measured, docs/reconstruct.md)")
    tol: float = field_spec(1e-3, lo=0.0, hi=1.0, hi_open=True, doc="relative change of w at which to stop")
    l1_weight: float = field_spec(0.0, lo=0.0, hi=1.0, doc="L1 weight on the column-normalised volume, relative")

    def __post_init__(self):
        check_fields(self)


def solve_nnls(data_op: Linop, data: np.ndarray, column_norms: np.ndarray,
               settings: NNLSSettings = NNLSSettings(), callback=None) -> ADMMResult:
    """The module's problem; returns the volume ``v`` (units of ``A``) and an iteration record per
    iteration: ``objective`` = ``0.5 ||A y - b||^2`` on the normalised data and ``primal_residual`` =
    ``||A y - b|| / ||b||`` at the point the gradient was taken (the extrapolated ``y``: no extra
    product per iteration), ``dual_residual`` = the relative change of ``w``. ``column_norms`` are the
    caller's ``||A e_j||`` (``reconstruct`` passes those of ``W P``, the noise-weighted P, which equal
    A's up to the time model and the zeros of empty patches)."""
    data = np.asarray(data, np.float32)
    if not np.all(np.isfinite(data)):
        raise ValueError("solve_nnls: data contains NaN or inf; mask those samples first")
    shape = data_op.ishape
    norms = np.asarray(column_norms, np.float64).reshape(shape)
    result = ADMMResult(np.zeros(shape, np.float32))
    scale = float(np.abs(data).max())
    if scale == 0.0 or norms.max() <= 0:
        result.converged_rounds = [True]
        return result
    support = norms > 0
    to_v = np.where(support, norms.max() / np.where(support, norms, 1.0), 0.0).astype(np.float32)
    b = data / np.float32(scale)
    b_norm = float(np.linalg.norm(b))

    normalised = Compose([data_op, Multiply(shape, to_v)])  # w -> A (to_v * w)
    # w stays 0 where A has a zero column, so iterate on the others where A can say which they are
    # (the stored transport: its active voxels), with nothing of the volume's size per iteration
    restricted = normalised.on_active()
    active = None
    if restricted is not None:
        normalised, active = restricted
        support = support.reshape(-1)[active]

    # for A >= 0 (P with row weights and column scales: transient input) a start on the support is
    # near the Perron vector; for other A (C P) it is still a valid start, only not a privileged one
    lipschitz = 1.02 * operator_norm_squared(normalised, iterations=30, tol=1e-4, start=support.astype(np.float32))
    result.operator_norm = float(np.sqrt(lipschitz))
    result.data_scale = scale
    step = np.float32(1.0 / lipschitz)
    threshold = np.float32(0.0)
    if settings.l1_weight > 0:  # A^T b is minus the gradient at w = 0
        zero = np.zeros(normalised.ishape, np.float32)
        threshold = np.float32(settings.l1_weight * max(float((-normalised.residual_gradient(zero, b)[0]).max()), 0.0)
                               / lipschitz)
    w = np.zeros(normalised.ishape, np.float32)
    y = w.copy()
    momentum = 1.0
    converged = False
    for iteration in range(1, settings.max_iter + 1):
        start = time.perf_counter()
        gradient, misfit_sq = normalised.residual_gradient(y, b)  # one pass over P where it is stored
        w_new = np.maximum(y - step * gradient - threshold, 0.0).astype(np.float32)
        change = w_new - w
        if np.vdot(y - w_new, change) > 0:  # adaptive restart: the step went uphill
            momentum = 1.0
        momentum_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * momentum * momentum))
        y = (w_new + ((momentum - 1.0) / momentum_new) * change).astype(np.float32)
        momentum = momentum_new
        w_norm = float(np.linalg.norm(w_new))
        relative_change = float(np.linalg.norm(change)) / w_norm if w_norm > 0 else 0.0
        w = w_new
        misfit = float(np.sqrt(misfit_sq))
        result.history.append(IterationRecord(0, iteration, 0.5 * misfit**2, misfit / b_norm, relative_change, 0,
                                              time.perf_counter() - start, 0.0))
        if callback is not None:
            callback(result.history[-1])
        if iteration > 1 and relative_change <= settings.tol:
            converged = True
            break
    result.converged_rounds = [converged]
    if active is not None:
        w_volume = np.zeros(shape, np.float32)
        w_volume.reshape(-1)[active] = w
        w = w_volume
    result.volume = (w * to_v * np.float32(scale)).astype(np.float32)
    return result
