"""The PMD measurement as operators: ``C`` applied to every wall patch, and the data term ``C P``.

A capture's measurements of patch ``b`` are ``h_b = C i_b`` (paper Eqs. 11-12), with ``C``
(M measurements x T time bins, dimensionless) from calibration and ``i_b`` the patch's transient
(electrons per bin). Over the patches, ``C`` acts on the (B, T) transients row by row; composed
with the transport ``P`` (volume -> (B, T)) it is the operator ``C P`` of the joint data term
(paper Eq. 13). Any other matrix on the time axis (a time response, a blur) is applied the same way.
"""

from __future__ import annotations

import numpy as np

from nlospipe.solvers.linop import Compose, Linop


class CorrelationLinop(Linop):
    """``C`` applied to every patch's transient: (B, T) -> (B, M), ``h_b = C i_b``."""

    def __init__(self, correlation: np.ndarray, patches: int):
        m, t = correlation.shape
        super().__init__((patches, m), (patches, t), np.float32)
        self.c = np.ascontiguousarray(correlation, np.float32)
        self.ct = np.ascontiguousarray(self.c.T)

    def _forward(self, x):
        return x @ self.ct

    def _adjoint(self, y):
        return y @ self.c


def measurement_operator(correlation: np.ndarray, transport: Linop) -> Linop:
    """``C P``: ``correlation`` (M, T) after ``transport`` (volume -> (B, T)); volume -> (B, M)."""
    return Compose([CorrelationLinop(correlation, transport.oshape[0]), transport])
