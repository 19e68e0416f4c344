r"""Transient recovery ("pre-factoring", paper Sec. 5): solve ``h_n = C i_n`` for every pixel ``n`` at once.

Shapes and units: ``C`` (M, T) DN per electron (rows frequency-major then phase, columns time
bins of total path time); measurements ``H`` (N, M) DN; transients ``I`` (N, T) electrons per
frame per bin, so ``H ~ I C^T``. All methods work on the whole (N, T) array at once.

Methods (one module each):

* :mod:`.tikhonov` -- ``argmin ||C i - h||^2 + lambda^2 ||i||^2`` through the SVD of ``C``;
* :mod:`.lin2014` -- Lin et al. 2014: divide by the calibrated fundamental per frequency, window
  (Kaiser), inverse Fourier transform (frequencies below the first are zero-filled);
* :mod:`.heide2013` -- Heide et al. 2013's i-step: data term, Huber priors in time and space,
  non-negativity, solved by the primal-dual algorithm of :mod:`nlospipe.solvers.primal_dual`.

Each returns an :class:`IStepResult` with the transients and the fit's residuals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class IStepResult:
    """Recovered transients and how well they explain the data.

    ``transient`` (N, T) electrons per frame per bin; ``relative_residual`` ``||I C^T - H||_F / ||H||_F``;
    ``chi2`` mean of ``(residual / noise_std)^2`` per measurement (NaN without a noise estimate;
    about 1 means the fit reaches the noise level); ``converged`` None for direct methods;
    ``info`` method-specific numbers (parameters chosen, solver history).
    """

    transient: np.ndarray
    relative_residual: float
    chi2: float
    seconds: float
    converged: bool | None = None
    iterations: int = 0
    info: dict = field(default_factory=dict)


def residual_stats(correlation: np.ndarray, measurements: np.ndarray, transient: np.ndarray,
                   noise_std: np.ndarray | None) -> tuple[float, float]:
    """``(||I C^T - H||_F / ||H||_F, mean chi^2)``; a zero ``H`` gives ``||I C^T||_F`` as the first."""
    r = transient @ correlation.T - measurements
    h_norm = float(np.linalg.norm(measurements))
    rel = float(np.linalg.norm(r)) / h_norm if h_norm > 0 else float(np.linalg.norm(r))
    if noise_std is None:
        return rel, float("nan")
    sd = np.broadcast_to(np.asarray(noise_std, float), r.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        chi = np.where(sd > 0, (r / sd) ** 2, np.nan)
    return rel, float(np.nanmean(chi)) if np.isfinite(chi).any() else float("nan")
