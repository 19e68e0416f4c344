r"""Tikhonov-regularised least squares through the SVD of ``C`` (the simplest baseline).

With ``C = U diag(s) V^T`` (thin SVD, ``r = min(M, T)`` singular values), for every pixel

.. math::

    i_\lambda = \operatorname{argmin}_i \|C i - h\|^2 + \lambda^2 \|i\|^2
              = V \operatorname{diag}\!\Big(\frac{s_j}{s_j^2 + \lambda^2}\Big) U^T h ,

the filter factors ``f_j = s^2 / (s^2 + lambda^2)`` damping the directions of small singular
values (``C`` of the paper rig has condition number ~5e4). All pixels share one ``lambda``,
``lambda = rel * s_1``. The default picks ``rel`` by generalised cross-validation over all pixels,

.. math::

    \mathrm{GCV}(\lambda) = \frac{\sum_n \|C i_{\lambda,n} - h_n\|^2}{\big(M - \sum_j f_j\big)^2},

minimised over ``rel`` in ``10^[-7, 0]`` (141 values); it needs no noise estimate. With a noise
estimate, ``rule="discrepancy"`` takes the smallest ``lambda`` whose mean squared residual reaches
the noise variance. The result is linear in ``h`` and may be negative; it is not clipped.
"""

from __future__ import annotations

import time

import numpy as np

from nlospipe.solvers.istep import IStepResult, residual_stats

RULES = ("gcv", "discrepancy", "fixed")


def _filter_curve(s, uth_sq, perp, m, rels):
    lam = rels[:, None] * s[0]
    f = s[None, :] ** 2 / (s[None, :] ** 2 + lam**2)
    residual = ((1 - f) ** 2 * uth_sq[None, :]).sum(axis=1) + perp
    return f, residual


def choose_lambda(s: np.ndarray, uth: np.ndarray, h_sq_total: float, m: int, rule: str = "gcv",
                  noise_var: float | None = None) -> tuple[float, dict]:
    """``rel`` (``lambda / s_1``) by ``rule``; returns it and the curve's summary."""
    rels = 10.0 ** np.linspace(-7, 0, 141)
    uth_sq = (uth**2).sum(axis=0)
    perp = max(h_sq_total - float(uth_sq.sum()), 0.0)
    f, residual = _filter_curve(s, uth_sq, perp, m, rels)
    n = uth.shape[0]
    if rule == "discrepancy":
        if noise_var is None or not np.isfinite(noise_var):
            raise ValueError("the discrepancy rule needs a noise variance")
        mean_sq = residual / (n * m)
        ok = np.flatnonzero(mean_sq >= noise_var)
        index = int(ok[0]) if len(ok) else len(rels) - 1
        return float(rels[index]), {"rule": rule, "mean_square_residual": float(mean_sq[index])}
    dof = m - f.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        gcv = np.where(dof > 1e-9, residual / dof**2, np.inf)
    index = int(np.argmin(gcv))
    return float(rels[index]), {"rule": rule, "gcv": float(gcv[index]), "effective_rank": float(f[index].sum())}


def tikhonov(correlation: np.ndarray, measurements: np.ndarray, rel_lambda: float | None = None,
             rule: str = "gcv", noise_std: np.ndarray | None = None) -> IStepResult:
    """Solve every row of ``measurements`` (N, M) for transients (N, T) (module docstring).

    ``rel_lambda`` fixes ``lambda / s_1``; otherwise ``rule`` chooses it.
    """
    t0 = time.perf_counter()
    c_all = np.asarray(correlation, np.float64)
    h_all = np.asarray(measurements, np.float64)
    rows = np.flatnonzero(np.abs(c_all).sum(axis=1) > 0)    # rows of C that are all zero (missing frequencies)
    c, h = c_all[rows], h_all[:, rows]                      # carry nothing and would bias the GCV count
    u, s, vt = np.linalg.svd(c, full_matrices=False) if len(rows) else (None, np.zeros(1), None)
    uth = h @ u if len(rows) else None                     # (N, r)
    info: dict = {"zero_rows_of_C": int(c_all.shape[0] - len(rows))}
    if s[0] == 0:
        transient = np.zeros((h_all.shape[0], c_all.shape[1]))
        info["rel_lambda"] = float("nan")
    else:
        if rel_lambda is None:
            noise_var = None if noise_std is None else float(np.mean(np.square(noise_std)))
            if rule == "discrepancy" and noise_var is None:
                rule = "gcv"
            rel_lambda, chosen = choose_lambda(s, uth, float((h**2).sum()), c.shape[0], rule, noise_var)
            info.update(chosen)
        else:
            info["rule"] = "fixed"
        lam = rel_lambda * s[0]
        transient = (uth * (s / (s**2 + lam**2))) @ vt
        info["rel_lambda"] = float(rel_lambda)
        info["lambda"] = float(lam)
    rel, chi2 = residual_stats(c_all, h_all, transient, noise_std)
    return IStepResult(transient, rel, chi2, time.perf_counter() - t0, None, 0, info)
