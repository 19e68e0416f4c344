r"""Compiled loops over (wall patch, voxel) pairs for the two passes that decide which voxels ``P`` models.

Both passes visit every pair once. The numpy passes they replace formed (patches x voxels) arrays in chunks
and took 0.43 s (geometry support) and 0.67 s (data support) on the validation ``tilted`` scene.
These loops run in parallel over voxels and keep no pair arrays. They use the same arithmetic, in
float64: the wall leg ``|x - w| = sqrt(max(|x|^2 - 2 x.w + |w|^2, 0))`` and the projection
``(x - w).n_w = x.n_w - w.n_w``, as the numpy passes did.

* :func:`geometry_reach` gives, per voxel, the largest geometry weight over the patches,

  .. math::

      g = \frac{\cos_l \max(0, (x - w).n_w)}{|x - l|^2 |x - w|^3},

  and the shortest and longest total path among the pairs with ``g > 0`` (metres).
* :func:`data_votes` gives, per voxel, the count of patches that see it (``(x - w).n_w > 0``,
  and the voxel lit by the spot) and the count of those whose data hold signal near its arrival
  bin ``rint((path / c - t_0) / dt)``, read from a (patches, bins) mask.

Every launch holds :data:`nlospipe.forward.kernels._LAUNCH_LOCK` (numba's ``workqueue`` layer
does not allow two launches at once).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from nlospipe.forward.kernels import _LAUNCH_LOCK


@njit(parallel=True, cache=True, nogil=True)
def _geometry_reach(x, x_sq, d1, cos_l, w, w_sq, nw, w_dot_nw, fixed, g_max, path_min, path_max):  # pragma: no cover
    n_vox, n_pat = x.shape[0], w.shape[0]
    for j in prange(n_vox):
        best, lo, hi = g_max[j], path_min[j], path_max[j]
        d1_sq = d1[j] * d1[j]
        for b in range(n_pat):
            dot_xw = x[j, 0] * w[b, 0] + x[j, 1] * w[b, 1] + x[j, 2] * w[b, 2]
            d2 = np.sqrt(max(x_sq[j] - 2.0 * dot_xw + w_sq[b], 0.0))
            proj = nw[b, 0] * x[j, 0] + nw[b, 1] * x[j, 1] + nw[b, 2] * x[j, 2] - w_dot_nw[b]
            if proj <= 0.0 or cos_l[j] <= 0.0:
                continue
            g = cos_l[j] * proj / (d1_sq * d2 * d2 * d2)
            if not np.isfinite(g) or g <= 0.0:
                continue
            best = max(best, g)
            path = fixed[b] + d1[j] + d2
            lo = min(lo, path)
            hi = max(hi, path)
        g_max[j], path_min[j], path_max[j] = best, lo, hi


def geometry_reach(x: np.ndarray, d1: np.ndarray, cos_l: np.ndarray, w: np.ndarray, nw: np.ndarray,
                   fixed: np.ndarray, g_max: np.ndarray, path_min: np.ndarray, path_max: np.ndarray) -> None:
    """Fold the patches ``w``, ``nw`` (B, 3) with fixed legs ``fixed`` (B,) (``|l0 - l| + |w - c|``, m)
    into the running per-voxel ``g_max``, ``path_min`` and ``path_max`` (M,), in place: voxels
    ``x`` (M, 3), their spot leg ``d1 = |x - l|`` and cosine at the spot ``cos_l`` (M,)."""
    x = np.ascontiguousarray(x, np.float64)
    w = np.ascontiguousarray(w, np.float64)
    nw = np.ascontiguousarray(nw, np.float64)
    with _LAUNCH_LOCK:
        _geometry_reach(x, np.einsum("ij,ij->i", x, x), np.ascontiguousarray(d1, np.float64),
                        np.ascontiguousarray(cos_l, np.float64), w, np.einsum("ij,ij->i", w, w), nw,
                        np.einsum("ij,ij->i", w, nw), np.ascontiguousarray(fixed, np.float64), g_max, path_min,
                        path_max)


@njit(parallel=True, cache=True, nogil=True)
def _data_votes(x, x_sq, d1, lit, w, w_sq, nw, w_dot_nw, fixed, c_light, t0, step, near, hits,
                seen):  # pragma: no cover
    n_vox, n_pat = x.shape[0], w.shape[0]
    n_bins = near.shape[1]
    for j in prange(n_vox):
        if not lit[j]:
            continue
        h, s = 0, 0
        for b in range(n_pat):
            proj = nw[b, 0] * x[j, 0] + nw[b, 1] * x[j, 1] + nw[b, 2] * x[j, 2] - w_dot_nw[b]
            if proj <= 0.0:
                continue
            s += 1
            dot_xw = x[j, 0] * w[b, 0] + x[j, 1] * w[b, 1] + x[j, 2] * w[b, 2]
            d2 = np.sqrt(max(x_sq[j] - 2.0 * dot_xw + w_sq[b], 0.0))
            k = np.rint(((fixed[b] + d1[j] + d2) / c_light - t0) / step)
            if 0.0 <= k < n_bins and near[b, int(k)]:
                h += 1
        hits[j] = h
        seen[j] = s


def data_votes(x: np.ndarray, d1: np.ndarray, lit: np.ndarray, w: np.ndarray, nw: np.ndarray, fixed: np.ndarray,
               c_light_m_per_ns: float, t0_ns: float, step_ns: float,
               near: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(hits, seen)`` per voxel (int64, (M,)) of the module docstring: voxels ``x`` (M, 3) with spot
    leg ``d1`` and ``lit`` (bool, lit by the spot); patches ``w``, ``nw`` (B, 3) with fixed legs
    ``fixed`` (B,); bins centred at ``t0_ns + k step_ns``; ``near`` (B, T) bool."""
    x = np.ascontiguousarray(x, np.float64)
    w = np.ascontiguousarray(w, np.float64)
    nw = np.ascontiguousarray(nw, np.float64)
    hits = np.zeros(len(x), np.int64)
    seen = np.zeros(len(x), np.int64)
    with _LAUNCH_LOCK:
        _data_votes(x, np.einsum("ij,ij->i", x, x), np.ascontiguousarray(d1, np.float64),
                    np.ascontiguousarray(lit, np.bool_), w, np.einsum("ij,ij->i", w, w), nw,
                    np.einsum("ij,ij->i", w, nw), np.ascontiguousarray(fixed, np.float64), float(c_light_m_per_ns),
                    float(t0_ns), float(step_ns), np.ascontiguousarray(near, np.bool_), hits, seen)
    return hits, seen
