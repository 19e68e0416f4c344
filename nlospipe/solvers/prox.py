r"""Proximal operators and projections used by the ADMM solver.

One convention everywhere in nlospipe:

.. math::

    \operatorname{prox}_{\alpha f}(v) = \operatorname{prox}(\alpha, v)
        = \operatorname*{argmin}_x \tfrac12 \|x - v\|_2^2 + \alpha f(x),
    \qquad \alpha > 0.

For an indicator function ``f = ind_S`` the prox is the (Euclidean) projection
onto ``S`` and does not depend on ``alpha``. The maps take the array first:
:func:`soft_threshold` (the prox of a weighted L1 norm, threshold ``alpha w``),
:func:`project_nonnegative` and :func:`project_heightfield`. IRL1 (Eq. 17) changes only
the weights in the threshold handed to :func:`soft_threshold`.

All functions return a new array in the dtype of ``v`` (float inputs).
"""

from __future__ import annotations

import numpy as np


def _float_array(v) -> np.ndarray:
    v = np.asarray(v)
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float64)
    return v


def soft_threshold(v, threshold) -> np.ndarray:
    r"""Point-wise shrinkage, the prox of a (weighted) ``l1`` norm (Eq. 23).

    .. math::

        S_t(v)_i = \operatorname{sign}(v_i) \max(|v_i| - t_i, 0)
                 = (v_i - t_i)_+ - (-v_i - t_i)_+ ,

    which is ``prox(1, f)`` for ``f(x) = sum_i t_i |x_i|``.

    Parameters
    ----------
    v
        Input array.
    threshold
        Non-negative scalar or array broadcastable to ``v`` (per-element
        thresholds give the weighted ``l1`` prox).

    Returns
    -------
    numpy.ndarray
        Shrunk array, same shape and dtype as ``v``.
    """
    v = _float_array(v)
    t = np.asarray(threshold, dtype=v.dtype)
    if np.any(t < 0) or not np.all(np.isfinite(t)):
        raise ValueError("soft_threshold: threshold must be finite and non-negative")
    return (np.sign(v) * np.maximum(np.abs(v) - t, 0)).astype(v.dtype, copy=False)


def project_nonnegative(v) -> np.ndarray:
    r"""Projection onto the non-negative orthant, ``max(v, 0)`` point-wise.

    This is the prox of ``ind_{x >= 0}`` for any ``alpha``.
    """
    v = _float_array(v)
    return np.maximum(v, 0).astype(v.dtype, copy=False)


def project_heightfield(v, nonnegative: bool = False) -> np.ndarray:
    r"""Projection onto the height-field set ``C`` of Eq. (15), column by column.

    For each lateral position ``(x, y)`` of a volume shaped ``(nz, ny, nx)`` the
    column ``p = v[:, y, x]`` is replaced by the closest element of

    .. math::

        C(p) = \{ d \in R^{n_z} : \operatorname{card}(d) \le 1,\;
                  1^T d = 1^T p \},

    i.e. a column with a single non-zero whose value is the column sum
    ``s = sum_z p_z`` (the paper writes ``card(d) = 1``; for ``s = 0`` the only
    candidate is the zero column). Every candidate is ``d = s e_j``, and

    .. math::

        \|s e_j - p\|^2 = s^2 - 2 s p_j + \|p\|^2 ,

    so the closest one takes ``j = argmax_j s p_j``: the largest entry of the
    column when ``s > 0`` and the smallest when ``s < 0``. Ties go to the
    smallest depth index. The map is idempotent and positively homogeneous
    (``P(c v) = c P(v)`` for ``c > 0``); ``C`` is not convex.

    With ``nonnegative=True`` the sum is clipped first, ``s <- max(s, 0)``:
    the candidates become ``max(s, 0) e_j``, all non-negative when ``s > 0``
    (then ``j = argmax_j p_j``), and a column with ``s <= 0`` maps to zero.

    Parameters
    ----------
    v
        Volume, depth along axis 0 (any number of trailing lateral axes).
    nonnegative
        Clip the column sums at zero.

    Returns
    -------
    numpy.ndarray
        Projected volume, same shape and dtype as ``v``: at most one non-zero
        per column.
    """
    v = _float_array(v)
    if v.ndim < 1 or v.shape[0] < 1:
        raise ValueError("project_heightfield: v needs a non-empty depth axis 0")
    s = v.sum(axis=0, dtype=np.float64)
    if nonnegative:
        s = np.maximum(s, 0.0)
    # argmax_j s * v_j, without forming s * v (its sign is all that matters)
    depth = np.where(s >= 0, np.argmax(v, axis=0), np.argmin(v, axis=0))
    out = np.zeros_like(v)
    np.put_along_axis(out, depth[None, ...], s.astype(v.dtype)[None, ...], axis=0)
    return out
