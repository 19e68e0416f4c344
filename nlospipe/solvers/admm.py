r"""Algorithm 1 of Heide et al. 2014: linearised ADMM for the height-field NLOS objective, and IRL1.

Objective (paper Eq. 14) for a data operator ``A`` (``C P`` or ``P``) and data ``b``:

.. math::

    \min_v \tfrac12 \|A v - b\|^2 + \lambda \sum_z \|\nabla_{xy} v_z\|_1
           + \theta \|W v\|_1 + \omega\, \mathrm{ind}_C(v) \;[+\ \mathrm{ind}_{v \ge 0}(v)]

written as ``f(v) + g(K v)`` with ``K = [D_x; D_y; I; I]`` and
``g(j) = lambda ||j_D||_1 + theta ||W j_1||_1 + ind_C(j_2)``. The IRL1 weights ``W``
live in the weighted-L1 prox rather than in ``K`` (the objective is the same; ``||K||``
then does not change between IRL1 rounds).

Linearised ADMM (Parikh and Boyd, Proximal Algorithms, 4.4.2; the paper's Alg. 1 writes
the step ``mu`` where its inverse belongs), with penalty ``rho`` and
``mu = 0.5 / (rho ||K||^2)``:

.. math::

    v^{k+1} &= (A^T A + I/\mu)^{-1} \big(A^T b + v^k/\mu - \rho K^T (K v^k - j^k + u^k)\big)
             \quad\text{(CG, warm-started)}\\
    j^{k+1} &= \mathrm{prox}_{g/\rho}(K v^{k+1} + u^k)\\
    u^{k+1} &= u^k + K v^{k+1} - j^{k+1}

``variant="exact"`` instead solves the standard ADMM v-step
``(A^T A + rho K^T K) v = A^T b + rho K^T (j - u)`` (no linearisation; fewer iterations,
each CG harder). Residuals: primal ``r = ||K v - j||``, dual ``s = rho ||K^T (j - j_prev)||``;
the solver stops when ``r <= eps_abs sqrt(m) + eps_rel max(||K v||, ||j||)`` and
``s <= eps_abs sqrt(n) + eps_rel ||rho K^T u||`` or after ``max_iter`` iterations.

Scale: ``A`` is divided by its norm and ``b`` by ``s = ||A^T b||_inf`` (the smallest L1 weight
at which v = 0 is optimal), with ``lambda``, ``theta`` given relative to ``s``. Every iterate is
then of order one whatever the data's units, so one set of parameters, and the absolute part
``eps_abs`` of the stopping test, fit data of any units: data scaled by ``c`` give the same
iterations and ``c`` times the volume (to rounding). The recorded objective and residuals are
those of the scaled problem. IRL1 (Eq. 17): ``W = 1 / (|v| / max|v| + eps)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from nlospipe import strict
from nlospipe.solvers.cg import conjugate_gradient
from nlospipe.solvers.gradient import GradientXY
from nlospipe.solvers.linop import Identity, Linop, Vstack
from nlospipe.solvers.power import operator_norm_squared
from nlospipe.solvers.prox import project_heightfield, project_nonnegative, soft_threshold

VARIANTS = ("linearized", "exact")


@dataclass(frozen=True)
class ADMMSettings:
    """Solver parameters (paper defaults where the paper gives them).

    ``tv_weight`` (lambda) and ``l1_weight`` (theta) are relative to ``||A^T b||_inf``;
    ``heightfield`` turns the omega term on; ``rho`` the initial penalty (the paper's 1.1
    refers to its own data scaling; ours normalises ``||A|| = 1``); ``adaptive_rho``
    balances the residuals (Boyd et al. 2011, 3.4.1: every 5 iterations, ``rho`` doubles
    when ``r > 10 s`` and halves when ``s > 10 r``); ``variant`` ``"linearized"`` (paper
    Alg. 1) or ``"exact"`` (standard ADMM v-step); ``irl1_rounds``
    (paper 3) with ``irl1_eps`` (paper 0.1); ``cg_iterations`` and ``cg_tol`` per v-step;
    ``max_iter`` per round; ``eps_abs``/``eps_rel`` stopping tolerances; ``precondition`` solves
    for the column-normalised variable ``w_j = ||A e_j|| v_j / max_j ||A e_j||`` (Jacobi
    preconditioning, :func:`solve_irl1`; needs the column norms).
    """

    tv_weight: float = strict.field_spec(0.01, lo=0.0, doc="lambda of the TV prior, relative to ||A^T b||_inf")
    l1_weight: float = strict.field_spec(0.05, lo=0.0, doc="theta of the weighted L1 prior, relative to ||A^T b||_inf")
    heightfield: bool = strict.field_spec(True, doc="the omega height-field prior")
    nonnegative: bool = strict.field_spec(True, doc="constrain v >= 0")
    rho: float = strict.field_spec(0.03, lo=0.0, lo_open=True, doc="initial penalty")
    irl1_rounds: int = strict.field_spec(3, lo=1, doc="IRL1 re-weighting rounds (paper: 3)")
    irl1_eps: float = strict.field_spec(0.1, lo=0.0, lo_open=True, doc="IRL1 epsilon (paper: 0.1)")
    max_iter: int = strict.field_spec(30, lo=1, doc="iterations per IRL1 round")
    cg_iterations: int = strict.field_spec(5, doc="CG iterations per v-step")
    cg_tol: float = strict.field_spec(1e-4, doc="CG tolerance per v-step")
    eps_abs: float = strict.field_spec(1e-4, doc="absolute stopping tolerance")
    eps_rel: float = strict.field_spec(1e-3, doc="relative stopping tolerance")
    variant: str = strict.field_spec("exact", choices=VARIANTS, doc="v-step: exact (standard ADMM) or linearized")
    adaptive_rho: bool = strict.field_spec(True, doc="balance the residuals by changing rho")
    precondition: bool = strict.field_spec(False, doc="solve for the column-normalised volume")

    def __post_init__(self):
        strict.check_fields(self)


@dataclass
class IterationRecord:
    """One ADMM iteration: IRL1 round, objective (in normalised units), residuals, CG work, seconds."""

    round: int
    iteration: int
    objective: float
    primal_residual: float
    dual_residual: float
    cg_iterations: int
    seconds: float
    rho: float


@dataclass
class ADMMResult:
    volume: np.ndarray
    history: list[IterationRecord] = field(default_factory=list)
    converged_rounds: list[bool] = field(default_factory=list)
    operator_norm: float = 1.0
    data_scale: float = 1.0


class HeightFieldADMM:
    """One ADMM run for fixed IRL1 weights, exposing ``step`` / ``done`` (see module docstring).

    Parameters
    ----------
    data_op
        Normalised ``A`` (``||A|| ~ 1``), input shape (nz, ny, nx).
    data
        ``b``, shape ``data_op.oshape``.
    weights
        IRL1 weights ``W`` (volume shape).
    tv, l1
        Absolute ``lambda`` and ``theta`` for the normalised problem.
    """

    def __init__(self, data_op: Linop, data: np.ndarray, weights: np.ndarray, tv: float, l1: float,
                 settings: ADMMSettings, k_norm_squared: float, v0: np.ndarray | None = None,
                 support: np.ndarray | None = None):
        self.A, self.b = data_op, data.astype(np.float32)
        self.support = None if support is None else support.astype(np.float32)
        self.settings = settings
        shape = data_op.ishape
        self.D = GradientXY(shape, np.float32)
        self.K = Vstack([self.D, Identity(shape), Identity(shape)])
        self.weights = weights.astype(np.float32)
        self.tv, self.l1 = float(tv), float(l1)
        self.k_norm_squared = k_norm_squared
        self.atb = self.A.adjoint(self.b)
        self.v = np.zeros(shape, np.float32) if v0 is None else v0.astype(np.float32)
        self.j = self.K.forward(self.v)
        self.u = np.zeros_like(self.j)
        self._set_rho(settings.rho)
        self.iteration = 0
        self.primal = np.inf
        self.dual = np.inf
        self._converged = False

    def _set_rho(self, rho: float) -> None:
        """Set the penalty; the scaled dual ``u = y / rho`` is rescaled to keep ``y``."""
        if hasattr(self, "rho"):
            self.u = (self.u * (self.rho / rho)).astype(np.float32)
        self.rho = float(rho)
        self.mu = 0.5 / (self.rho * self.k_norm_squared)
        # the v-step's system matrix: A^T A + I / mu (linearised), A^T A + rho K^T K (exact)
        if self.settings.variant == "linearized":
            self.system = self.A.N + Identity(self.A.ishape) * (1.0 / self.mu)
        else:
            self.system = self.A.N + self.K.N * self.rho

    def _prox_g(self, z: np.ndarray) -> np.ndarray:
        grad, l1_part, hf_part = self.K.split(z)
        out = [soft_threshold(grad, self.tv / self.rho),
               soft_threshold(l1_part, self.l1 * self.weights / self.rho)]
        if self.settings.heightfield:
            hf = project_heightfield(hf_part, nonnegative=self.settings.nonnegative)
        elif self.settings.nonnegative:
            hf = project_nonnegative(hf_part)
        else:
            hf = hf_part
        out.append(hf)
        return np.concatenate([o.ravel() for o in out])

    def objective(self) -> float:
        """``f(v) + g(v)`` without the indicator terms (they hold for j, not v)."""
        residual = self.A.forward(self.v) - self.b
        grad = self.D.forward(self.v)
        return float(0.5 * np.vdot(residual, residual) + self.tv * np.abs(grad).sum()
                     + self.l1 * np.abs(self.weights * self.v).sum())

    def step(self) -> int:
        """One ADMM iteration; returns the CG iterations it used."""
        s = self.settings
        if s.variant == "linearized":
            rhs = self.atb + self.v / self.mu - self.rho * self.K.adjoint(self.K.forward(self.v) - self.j + self.u)
        else:
            rhs = self.atb + self.rho * self.K.adjoint(self.j - self.u)
        self.v, info = conjugate_gradient(self.system, rhs, x0=self.v, tol=s.cg_tol, max_iter=s.cg_iterations)
        if self.support is not None:
            self.v *= self.support  # voxels no data sees stay empty
        kv = self.K.forward(self.v)
        j_prev = self.j
        self.j = self._prox_g(kv + self.u)
        self.u = self.u + kv - self.j
        self.primal = float(np.linalg.norm(kv - self.j))
        self.dual = float(self.rho * np.linalg.norm(self.K.adjoint(self.j - j_prev)))
        m, n = kv.size, self.v.size
        eps_primal = s.eps_abs * np.sqrt(m) + s.eps_rel * max(float(np.linalg.norm(kv)), float(np.linalg.norm(self.j)))
        eps_dual = s.eps_abs * np.sqrt(n) + s.eps_rel * float(self.rho * np.linalg.norm(self.K.adjoint(self.u)))
        self._converged = self.primal <= eps_primal and self.dual <= eps_dual
        self.iteration += 1
        if s.adaptive_rho and not self._converged and self.iteration % 5 == 0:
            if self.primal > 10 * self.dual:
                self._set_rho(2 * self.rho)
            elif self.dual > 10 * self.primal:
                self._set_rho(self.rho / 2)
        return info.iterations

    def done(self) -> bool:
        return self._converged or self.iteration >= self.settings.max_iter

    @property
    def converged(self) -> bool:
        return self._converged


def solve_irl1(data_op: Linop, data: np.ndarray, settings: ADMMSettings = ADMMSettings(), callback=None,
               rng_seed: int = 0, column_norms: np.ndarray | None = None,
               column_norm_max: float | None = None) -> ADMMResult:
    """IRL1 rounds of :class:`HeightFieldADMM` on ``||A v - b||^2`` (Eq. 17); returns v in the units of ``A``.

    ``callback(record)`` is called after every iteration with an :class:`IterationRecord`.
    ``column_norms`` (volume shape), when given, scales the L1 weights by ``||A e_j|| / max_j ||A e_j||``:
    a plain L1 penalty would suppress voxels the data barely sees (far from the wall, at grazing
    angles: ``g`` falls as 1/r^4) in favour of near ones; weighting by the column norm makes the
    penalty act on each voxel's contribution to the data instead of on its albedo.
    ``column_norm_max`` replaces ``max_j ||A e_j||`` in that ratio when larger: a problem restricted
    to part of a grid passes the whole grid's, so its L1 weights stay those of the whole problem.
    """
    data = np.asarray(data, np.float32)
    if not np.all(np.isfinite(data)):
        raise ValueError("solve_irl1: data contains NaN or inf; mask those samples first")
    if settings.precondition and column_norms is not None:
        return _solve_preconditioned(data_op, data, settings, callback, rng_seed, column_norms, column_norm_max)
    a_norm = float(np.sqrt(operator_norm_squared(data_op, iterations=30, tol=1e-4, rng=rng_seed)))
    if a_norm == 0.0:
        return ADMMResult(np.zeros(data_op.ishape, np.float32), operator_norm=0.0)
    op = data_op * (1.0 / a_norm)
    scale = float(np.abs(op.adjoint(data)).max())
    result = ADMMResult(np.zeros(data_op.ishape, np.float32), operator_norm=a_norm, data_scale=scale)
    if scale == 0.0:
        return result
    shape = data_op.ishape
    k_norm_squared = operator_norm_squared(Vstack([GradientXY(shape, np.float32), Identity(shape), Identity(shape)]),
                                           iterations=50, tol=1e-5, rng=rng_seed) * 1.01
    base = np.ones(shape, np.float32)
    support = None
    if column_norms is not None:
        norms = np.asarray(column_norms, np.float64).reshape(shape)
        if norms.max() > 0:
            reference = norms.max() if column_norm_max is None else max(float(column_norm_max), norms.max())
            base = (norms / reference).astype(np.float32)
            support = norms > 0
            base[~support] = 1.0
    weights = base.copy()
    v = None
    # the data divided by their scale: every term is then of order one, so the absolute part of the
    # stopping tolerances (eps_abs) means the same whatever the data's units; v is scaled back below
    unit_data = (data / scale).astype(np.float32)
    for round_index in range(settings.irl1_rounds):
        solver = HeightFieldADMM(op, unit_data, weights, settings.tv_weight, settings.l1_weight,
                                 settings, k_norm_squared, v0=v, support=support)
        while not solver.done():
            start = time.perf_counter()
            cg_iterations = solver.step()
            record = IterationRecord(round_index, solver.iteration, solver.objective(), solver.primal, solver.dual,
                                     cg_iterations, time.perf_counter() - start, solver.rho)
            result.history.append(record)
            if callback is not None:
                callback(record)
        result.converged_rounds.append(solver.converged)
        v = solver.v
        peak = float(np.abs(v).max())
        if peak > 0:
            weights = (base / (np.abs(v) / peak + settings.irl1_eps)).astype(np.float32)
    volume = v * (scale / a_norm)
    if settings.nonnegative:  # v is the v-step's least-squares iterate; the constraint holds on its split
        volume = np.maximum(volume, 0.0)  # copy, so the volume keeps it too (its peaks are unchanged)
    result.volume = volume.astype(np.float32)
    return result


def _solve_preconditioned(data_op: Linop, data: np.ndarray, settings: ADMMSettings, callback, rng_seed: int,
                          column_norms: np.ndarray, column_norm_max: float | None) -> ADMMResult:
    r""":func:`solve_irl1` in the column-normalised variable ``w`` (``settings.precondition``).

    With ``n_j = ||A e_j||`` and ``R`` the reference norm (``column_norm_max``, else
    ``max_j n_j``), ``v_j = (R / n_j) w_j`` on the support (``n_j > 0``), so every column of
    ``A diag(R / n)`` has norm ``R``. The column-weighted L1 term becomes a plain one,
    ``theta sum_j (n_j / R) |v_j| = theta sum_j |w_j|``; the TV and height-field terms act on
    ``w``. Why: the height-field projection keeps each column's largest entry, and early
    conjugate-gradient iterates in ``v`` are roughly ``n_j`` times a correlation, which favours
    the voxels nearest the wall (larger ``n_j``); in ``w`` they are the correlation itself.
    Returns ``v`` (the volume in the units of the unpreconditioned problem).
    """
    from nlospipe.solvers.linop import Compose, Multiply

    shape = data_op.ishape
    norms = np.asarray(column_norms, np.float64).reshape(shape)
    if norms.max() <= 0:
        return solve_irl1(data_op, data, replace(settings, precondition=False), callback, rng_seed)
    reference = norms.max() if column_norm_max is None else max(float(column_norm_max), norms.max())
    support = norms > 0
    to_v = np.where(support, reference / np.where(support, norms, 1.0), 0.0).astype(np.float32)
    op = Compose([data_op, Multiply(shape, to_v)])
    result = solve_irl1(op, data, replace(settings, precondition=False), callback, rng_seed,
                        support.astype(np.float64))
    result.volume = (result.volume * to_v).astype(np.float32)
    return result

