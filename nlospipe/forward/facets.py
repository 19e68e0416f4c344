r"""``P`` for oriented facets: each voxel is a small tilted Lambertian surface, not a point.

The paper's model (:mod:`nlospipe.forward.operator`) treats voxel ``x`` as a point at its centre
whose generalised albedo absorbs the hidden surface's own cosines. That is right for a surface
that faces the wall. For a tilted one it is wrong twice: the surface's light leaves towards the
wall unevenly (its cosines), and it spans a range of depths across the voxel's face (a staircase of
points cannot say that). Here voxel ``j`` with slope ``(g_x, g_y) = (dz/dx, dz/dy)`` is the facet
through its centre ``c_j``

.. math::

    p_{ab} = c_j + (u_a, v_b, g_x u_a + g_y v_b), \qquad
    u_a = \Big(\frac{a + 1/2}{S} - \frac12\Big) \Delta x, \;
    v_b = \Big(\frac{b + 1/2}{S} - \frac12\Big) \Delta y, \quad a, b = 0 .. S-1,

sampled at ``S x S`` points, with the unit normal ``n = (g_x, g_y, -1) / |(g_x, g_y, -1)|``
(facing the wall). Each sample carries the four-cosine weight of a Lambertian facet
(``docs/simulator.md``, the simulator's own radiometry) and the linear time kernel of ``P``,
averaged over the paths its sub-square spans (its *footprint* in time):

.. math::

    P_{(w, k), j} = \frac{K \Delta x \Delta y}{S^2 |n_z|} \sum_{a,b}
        \frac{\cos_l \cos_{in} \cos_{out} \cos_w}{|p - l|^2 |p - w|^2} \,
        \bar\Lambda_k(\tau(p, w), h), \qquad
    \bar\Lambda_k(\tau, h) = \frac{1}{2h} \int_{\tau - h}^{\tau + h} \Lambda_k(t)\, dt,

``cos_in = n.(l - p)/|l - p|`` and ``cos_out = n.(w - p)/|w - p|`` (samples with either cosine
<= 0 see or light nothing), ``1 / |n_z|`` the facet's area per unit of column footprint, ``K``
the rig's signal constant, ``tau`` the path in bins and ``Lambda_k(t) = max(0, 1 - |t - k|)``
the linear kernel's tent. Over the sub-square ``tau`` changes as
``tau_u u + tau_v v`` with ``tau_u = (e_l + e_w).(1, 0, g_x) / (c dt)`` and
``tau_v = (e_l + e_w).(0, 1, g_y) / (c dt)`` (``e`` the unit vectors from ``l`` and ``w`` to
``p``), so the paths it spans are spread as the convolution of two boxes of widths
``a = |tau_u| dx / S`` and ``b = |tau_v| dy / S``. ``h = sqrt(a^2 + b^2) / 2`` is the half-width of
the box of the same variance (``h <= 10^-3`` bins: the two taps of ``Lambda`` at ``tau``).

Why the footprint: a tilted facet spans several bins of path (3-4 at 5 cm and a slope of 0.7),
so point samples make its response a comb in time where the render's is smooth. With the
validation's tilted board at its true depth and slope, the truth's relative residual through P
was 0.285 for 2 x 2 point samples, 0.205 for 3 x 3 and 0.114 for 5 x 5, and 0.090 with the
footprint at S = 1, 2 or 3 (docs/reconstruct.md item 7).

:func:`build_facet_sparse` writes the CSR matrix of :func:`nlospipe.forward.operator.build_sparse`'s
layout (row ``p T + k``, column = voxel index, columns increasing within a row) in two compiled
passes in parallel over wall patches: count the entries per row, then fill them in place.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from nlospipe.forward.kernels import _INT32_MAX, _LAUNCH_LOCK
from nlospipe.forward.operator import TransportGeometry

FACET_SAMPLES = 1
"""Samples per axis of a facet (``S``). With the footprint in time (module docstring) the truth of
the validation's tilted board leaves the same relative residual through P at S = 1, 2 and 3
(0.090), against 0.285 for 2 x 2 point samples without it (docs/reconstruct.md item 7)."""


@njit(cache=True, nogil=True, inline="always")
def _tent_integral(s):  # pragma: no cover - compiled
    """``int_{-inf}^{s} max(0, 1 - |t|) dt``."""
    if s <= -1.0:
        return 0.0
    if s <= 0.0:
        return 0.5 * (s + 1.0) * (s + 1.0)
    if s < 1.0:
        return 1.0 - 0.5 * (1.0 - s) * (1.0 - s)
    return 1.0


@njit(cache=True, nogil=True, inline="always")
def _facet_into(buf, j, p, x, slopes, normals, inv_nz, w, nw, spot, spot_normal, path_const, inv_c, start_ns, step_ns,
                n_bins, dx, dy, samples, scale, footprint):  # pragma: no cover - compiled
    """Add facet ``j``'s taps for patch ``p`` into ``buf`` (n_bins + 1); return the range of bins touched."""
    k_lo, k_hi = n_bins + 1, -1
    for a in range(samples):
        u = ((a + 0.5) / samples - 0.5) * dx
        for b in range(samples):
            v = ((b + 0.5) / samples - 0.5) * dy
            px = x[j, 0] + u
            py = x[j, 1] + v
            pz = x[j, 2] + slopes[j, 0] * u + slopes[j, 1] * v
            lx, ly, lz = px - spot[0], py - spot[1], pz - spot[2]
            d1 = np.sqrt(lx * lx + ly * ly + lz * lz)
            wx, wy, wz = px - w[p, 0], py - w[p, 1], pz - w[p, 2]
            d2 = np.sqrt(wx * wx + wy * wy + wz * wz)
            if d1 <= 0.0 or d2 <= 0.0:
                continue
            cos_l = (lx * spot_normal[0] + ly * spot_normal[1] + lz * spot_normal[2]) / d1
            cos_w = (wx * nw[p, 0] + wy * nw[p, 1] + wz * nw[p, 2]) / d2
            cos_in = -(lx * normals[j, 0] + ly * normals[j, 1] + lz * normals[j, 2]) / d1
            cos_out = -(wx * normals[j, 0] + wy * normals[j, 1] + wz * normals[j, 2]) / d2
            if cos_l <= 0.0 or cos_w <= 0.0 or cos_in <= 0.0 or cos_out <= 0.0:
                continue
            amp = scale * inv_nz[j] * cos_l * cos_w * cos_in * cos_out / (d1 * d1 * d2 * d2)
            f = ((d1 + d2 + path_const[p]) * inv_c - start_ns) / step_ns
            if footprint:
                # the path's range over this sample's sub-square, in bins: tau(u, v) ~ f + g_u u + g_v v
                ez = lz / d1 + wz / d2
                g_u = ((lx / d1 + wx / d2) + slopes[j, 0] * ez) * inv_c / step_ns
                g_v = ((ly / d1 + wy / d2) + slopes[j, 1] * ez) * inv_c / step_ns
                width_u = abs(g_u) * dx / samples
                width_v = abs(g_v) * dy / samples
                # half-width of the box with the trapezoid's variance
                h = 0.5 * np.sqrt(width_u * width_u + width_v * width_v)
                if h > 1e-3:
                    k_first = int(np.floor(f - h - 1.0))
                    k_last = int(np.ceil(f + h + 1.0))
                    for k in range(max(k_first, 0), min(k_last, n_bins - 1) + 1):
                        weight = (_tent_integral(f + h - k) - _tent_integral(f - h - k)) / (2.0 * h)
                        if weight > 0.0:
                            buf[k] += amp * weight
                            k_lo = min(k_lo, k)
                            k_hi = max(k_hi, k)
                    continue
            k0 = np.floor(f)
            frac = f - k0
            k = int(k0)
            if 0 <= k < n_bins:
                buf[k] += amp * (1.0 - frac)
                k_lo = min(k_lo, k)
                k_hi = max(k_hi, k)
            if 0 <= k + 1 < n_bins:
                buf[k + 1] += amp * frac
                k_lo = min(k_lo, k + 1)
                k_hi = max(k_hi, k + 1)
    return k_lo, k_hi


@njit(parallel=True, cache=True, nogil=True)
def _facet_row_counts(x, slopes, normals, inv_nz, w, nw, spot, spot_normal, path_const, inv_c, start_ns, step_ns,
                      n_bins, dx, dy, samples, scale, footprint, row_counts):  # pragma: no cover - compiled
    n_pix, m = w.shape[0], x.shape[0]
    for p in prange(n_pix):
        buf = np.zeros(n_bins + 1)
        for j in range(m):
            k_lo, k_hi = _facet_into(buf, j, p, x, slopes, normals, inv_nz, w, nw, spot, spot_normal, path_const,
                                     inv_c, start_ns, step_ns, n_bins, dx, dy, samples, scale, footprint)
            for k in range(k_lo, k_hi + 1):
                if np.float32(buf[k]) != 0:
                    row_counts[p * n_bins + k] += 1
                buf[k] = 0.0


@njit(parallel=True, cache=True, nogil=True)
def _facet_fill(x, slopes, normals, inv_nz, w, nw, spot, spot_normal, path_const, inv_c, start_ns, step_ns, n_bins,
                dx, dy, samples, scale, footprint, cols, indptr, indices, data):  # pragma: no cover - compiled
    n_pix, m = w.shape[0], x.shape[0]
    for p in prange(n_pix):
        buf = np.zeros(n_bins + 1)
        cursor = indptr[p * n_bins:(p + 1) * n_bins].copy()
        for j in range(m):
            k_lo, k_hi = _facet_into(buf, j, p, x, slopes, normals, inv_nz, w, nw, spot, spot_normal, path_const,
                                     inv_c, start_ns, step_ns, n_bins, dx, dy, samples, scale, footprint)
            for k in range(k_lo, k_hi + 1):
                value = np.float32(buf[k])
                if value != 0:
                    i = cursor[k]
                    indices[i] = cols[j]
                    data[i] = value
                    cursor[k] += 1
                buf[k] = 0.0


def facet_normals(slopes: np.ndarray) -> np.ndarray:
    """Unit normals ``(g_x, g_y, -1) / |.|`` (facing the wall, ``-z``) of facets with ``slopes`` (M, 2)."""
    slopes = np.asarray(slopes, np.float64)
    n = np.concatenate([slopes, -np.ones((len(slopes), 1))], axis=1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


class FacetBudgetError(ValueError):
    """The facet P would hold more non-zeros than the caller's budget, or than int32 indices hold
    (``int32``); raised after the counting pass, before anything is allocated."""

    def __init__(self, nnz: int, max_nnz: int, int32: bool = False):
        limit = "int32 indices hold" if int32 else f"the budget of {max_nnz}"
        super().__init__(f"the facet P would hold {nnz} non-zeros, more than {limit}")
        self.nnz, self.max_nnz, self.int32 = nnz, max_nnz, int32


def build_facet_sparse(geom: TransportGeometry, slopes: np.ndarray, samples: int = FACET_SAMPLES,
                       footprint: bool = True, max_nnz: int | None = None) -> sp.csr_matrix:
    """The module's ``P`` as CSR (float32, int32 indices), shape ``(N T, nz ny nx)``.

    ``slopes`` (M, 2): ``(dz/dx, dz/dy)`` of every active voxel of ``geom`` (in the order of
    ``geom.active_indices()``). ``footprint``: each sample spreads over the path range of its
    sub-square (the model); False gives the plain sum over the ``S x S`` point samples. Raises
    :class:`FacetBudgetError` when the exact count of non-zeros (the first pass) exceeds
    ``max_nnz``, before the matrix is allocated. Linear kernel only."""
    if geom.kernel != "linear":
        raise ValueError(f"build_facet_sparse: facets use the linear kernel, not {geom.kernel!r}")
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"build_facet_sparse: samples must be a positive integer, got {samples!r}")
    cols = geom.active_indices()
    slopes = np.ascontiguousarray(slopes, np.float64)
    if slopes.shape != (cols.size, 2) or not np.all(np.isfinite(slopes)):
        raise ValueError(f"build_facet_sparse: slopes must be finite, shape ({cols.size}, 2), got {slopes.shape}")
    x = np.ascontiguousarray(geom.grid.centres().reshape(-1, 3)[cols], np.float64)
    normals = np.ascontiguousarray(facet_normals(slopes))
    inv_nz = 1.0 / np.abs(normals[:, 2])
    w = np.ascontiguousarray(geom.wall_points, np.float64)
    nw = np.ascontiguousarray(geom.wall_normals, np.float64)
    spot = np.asarray(geom.laser_spot, np.float64)
    path_const = float(np.linalg.norm(geom.laser_origin - spot)) + np.linalg.norm(w - geom.camera_position, axis=1)
    dx, dy, _ = geom.grid.voxel_size
    n_rows, n_cols = geom.n_pixels * geom.n_bins, geom.grid.size
    if n_rows > _INT32_MAX or n_cols > _INT32_MAX:
        raise ValueError(f"P of shape ({n_rows}, {n_cols}) does not fit int32 indices")
    scale = float(geom.scale) * dx * dy / samples**2
    args = (x, slopes, normals, inv_nz, w, nw, spot, np.asarray(geom.laser_normal, np.float64), path_const,
            1.0 / geom.c_light, float(geom.bins.start_ns), float(geom.bins.step_ns), int(geom.n_bins), float(dx),
            float(dy), int(samples), scale, bool(footprint))
    row_counts = np.zeros(n_rows, np.int64)
    with _LAUNCH_LOCK:
        _facet_row_counts(*args, row_counts)
    indptr = np.concatenate([[0], np.cumsum(row_counts)]).astype(np.int64)
    nnz = int(indptr[-1])
    if max_nnz is not None and nnz > max_nnz:
        raise FacetBudgetError(nnz, int(max_nnz))
    if nnz > _INT32_MAX:
        raise FacetBudgetError(nnz, _INT32_MAX, int32=True)
    indices = np.empty(nnz, np.int32)
    data = np.empty(nnz, np.float32)
    with _LAUNCH_LOCK:
        _facet_fill(*args, cols.astype(np.int64), indptr, indices, data)
    mat = sp.csr_matrix((data, indices, indptr.astype(np.int32)), shape=(n_rows, n_cols), copy=False)
    mat.has_sorted_indices = True
    return mat
