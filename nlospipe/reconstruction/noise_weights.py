r"""Noise weights of a time-resolved transient: the data term in the metric of the data's own noise.

A transient measured by counting (photons on a SPAD, or paths in a Monte Carlo renderer such as
the independent renders of ``../shared/validation``) has a variance that grows with its mean:
``Var[i_k] = kappa E[i_k]`` for counts (Poisson, ``kappa`` the value of one count), plus a floor
(read-out, dark counts, ambient light). The least-squares data term that matches such noise (the
Gaussian approximation of its likelihood) weighs every sample by the inverse of its standard
deviation:

.. math::

    \min_v \; \| W (P v - i) \|^2, \qquad
    W = \operatorname{diag}(w), \qquad
    w_{b,k} = \frac{1}{\sqrt{s_{b,k} + f \max s}} \Big/ \max w

for patch ``b`` and bin ``k``. Here ``s = max(G * i, 0)`` is the expected signal, estimated from
the data by a Gaussian of :data:`SMOOTH_BINS` bins along time: weights taken from the raw
samples would follow the noise they are meant to weigh. ``f`` is :data:`FLOOR_RELATIVE`, the
floor relative to the strongest signal. ``kappa`` cancels out because the weights are
normalised, so the result does not depend on the data's units: scaling ``i`` by any factor
leaves ``w`` unchanged.

Without the weights, the brightest bins (the early arrivals of the nearest surfaces) set the
fit. Their model error (a surface between depth steps, a patch's spread of path lengths) is then
explained by phantom voxels. Measured on the four validation renders (``docs/reconstruct.md``):
the weights halved the false positives on the tilted board (0.29 to 0.13) and lowered them on
boards (0.097 to 0.075). Floors of 0.02, 0.05 and 0.2 gave the same results to within a few
columns.

``reconstruct`` applies the weights by default (``noise_model`` ``auto``) to time-resolved
transients: transient input whose time model is ``none`` and whose depth is sampled finer than
the voxel edge (imported renders). PMD captures keep their own noise model
(:func:`nlospipe.reconstruction.problem.whitening`). So do transients pre-factored from them,
whose recovered samples ring in time and go negative, so that smoothing them does not
estimate their variance. The simulator's exact transients at a PMD rig's resolution are
noise-free, and they keep uniform weights too: on the small rig's tilted board the weights
moved the median depth error from within 5 cm to 5.8 cm (``tests/cli/test_cli_reconstruct.py``).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

NOISE_MODELS = ("auto", "poisson", "uniform")
"""``poisson``: the weights of the module docstring; ``uniform``: every sample alike; ``auto``: see
:func:`resolve_noise_model`."""

SMOOTH_BINS = 2.0
"""Standard deviation, in time bins, of the Gaussian that estimates the expected signal."""

FLOOR_RELATIVE = 0.05
"""Variance floor as a fraction of the strongest expected signal (measured: 0.02-0.2 alike)."""


def time_resolved(transient_input: bool, time_model: str, depth_substeps: int) -> bool:
    """Whether the input is a time-resolved transient, the data the ``auto`` noise weights and
    orientation pass (:mod:`nlospipe.reconstruction.orientation`) are for: transient input, time model
    ``none``, depth sampled finer than the voxel edge (``depth_substeps > 1``, as for the NNLS
    solver and the data support)."""
    return transient_input and time_model == "none" and depth_substeps > 1


def resolve_noise_model(name: str, time_model: str, transient_input: bool, depth_substeps: int) -> str:
    """The noise model ``name`` stands for: ``auto`` is ``poisson`` for :func:`time_resolved` input,
    else ``uniform``."""
    if name not in NOISE_MODELS:
        raise ValueError(f"noise model must be one of {', '.join(NOISE_MODELS)}, got {name!r}")
    if name != "auto":
        return name
    return "poisson" if time_resolved(transient_input, time_model, depth_substeps) else "uniform"


def poisson_weights(data: np.ndarray, smooth_bins: float = SMOOTH_BINS,
                    floor_relative: float = FLOOR_RELATIVE) -> np.ndarray:
    """``w`` of the module docstring for ``data`` (patches, bins), float32, largest weight 1.

    All ones where the data hold no positive signal, since then no sample is known to be brighter
    than another."""
    data = np.asarray(data, np.float64)
    if data.ndim != 2:
        raise ValueError(f"poisson_weights: data must be (patches, bins), got shape {data.shape}")
    expected = np.maximum(gaussian_filter1d(data, smooth_bins, axis=1, mode="constant"), 0.0)
    top = float(expected.max()) if expected.size else 0.0
    if not np.isfinite(top) or top <= 0.0:
        return np.ones(data.shape, np.float32)
    weights = 1.0 / np.sqrt(expected + floor_relative * top)
    return (weights / weights.max()).astype(np.float32)
