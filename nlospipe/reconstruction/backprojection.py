"""Filtered backprojection: the baseline the benchmarks score the solvers against."""

from __future__ import annotations

import numpy as np


def filtered_backprojection(data_op, data: np.ndarray) -> np.ndarray:
    """Velten et al. 2012 style FBP: back-project (``A^T b``), then a discrete Laplacian along depth
    (``-d^2/dz^2``, edges replicated), negative values set to zero."""
    back = data_op.adjoint(data).astype(np.float64)
    padded = np.concatenate([back[:1], back, back[-1:]], axis=0)
    filtered = 2 * back - padded[:-2] - padded[2:]
    return np.maximum(filtered, 0.0).astype(np.float32)
