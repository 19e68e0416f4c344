"""The light-transport operator ``P`` of Heide et al., "Diffuse Mirrors" (CVPR 2014).

A laser at ``l0`` lights a spot ``l`` on a diffuse wall (normal ``n_l``); camera pixel
``n`` at ``c`` sees the wall sample ``w_n`` (normal ``n_w``). Light scattered once by the
hidden volume at voxel centre ``x`` reaches pixel ``n`` after (paper Eq. 9)

.. math::

    \\tau_n(x) = (|l_0 - l| + |l - x| + |x - w_n| + |w_n - c|) / c_{light}  \\quad [ns]

with the geometry weight (paper Eq. 6; cosines clipped at 0, so points behind the wall
contribute nothing)

.. math::

    g_n(x) = \\frac{\\max(0, \\cos\\angle(x - l, n_l)) \\, \\max(0, \\cos\\angle(x - w_n, n_w))}
                  {|x - l|^2 \\, |x - w_n|^2}  \\quad [1/m^4]

and the amplitude ``a_n(x) = scale * g_n(x) * dx * dy`` (``dx dy`` is the voxel face area,
so the unknown ``v`` of Eq. 7 is a per-area generalised albedo). The contribution
``a_n(x) v(x)`` is spread over the time bins ``t_k = start_ns + k step_ns`` by a kernel
``h(t_k - tau)`` whose weights sum to one:

``"linear"``
    linear interpolation between the two bins around ``tau``;
``"gaussian"``
    a Gaussian pulse of full width at half maximum ``pulse_fwhm_ns``, truncated at
    ``+-3 sigma``, renormalised to unit mass over the truncated support, integrated over
    each bin ``[t_k - step/2, t_k + step/2]`` (with ``erf``).

Contributions that fall outside the bin range are dropped. The discrete model is
``i = P v`` (Eq. 10) with ``v`` of shape ``(nz, ny, nx)`` and ``i`` of shape ``(N, T)``;
row ``n * T + k`` of the matrix is pixel ``n``, bin ``k``; column ``(iz * ny + iy) * nx + ix``
is voxel ``(iz, iy, ix)``. Inactive voxels (``active`` mask) are zero columns.

Two implementations share one per-pixel-chunk kernel (:func:`_chunk_taps`), so they agree
to float32 rounding: :func:`build_sparse` / :class:`SparseTransport` (stored CSR matrix)
and :class:`ProceduralTransport` (matrix-free, recomputed per call).
:func:`brute_force_transient` is an independent pure-Python loop over the equations,
for tests on tiny grids.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.special import erf

from nlospipe.forward.kernels import _LAUNCH_LOCK, CsrKernel, transpose_in_row_order
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid
from nlospipe.solvers.linop import Linop, MatrixLinop

KERNELS = ("linear", "gaussian")
GAUSSIAN_TRUNCATION_SIGMAS = 3.0
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
_INT32_MAX = np.iinfo(np.int32).max
# frozen: the package was called transport when the format was fixed; changing it would orphan every cached P
_HASH_VERSION = b"nlospipe.transport.geometry/v1"
_DEFAULT_PAIRS_PER_CHUNK = 1 << 21


# --------------------------------------------------------------------------------------
# geometry containers
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TimeBins:
    """Time bins ``k = 0 .. count-1`` centred at ``start_ns + k * step_ns`` (nanoseconds)."""

    start_ns: float
    step_ns: float
    count: int

    def __post_init__(self):
        start, step, count = float(self.start_ns), float(self.step_ns), int(self.count)
        if not math.isfinite(start):
            raise ValueError(f"TimeBins.start_ns must be finite, got {self.start_ns!r}")
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"TimeBins.step_ns must be positive, got {self.step_ns!r}")
        if count <= 0:
            raise ValueError(f"TimeBins.count must be positive, got {self.count!r}")
        object.__setattr__(self, "start_ns", start)
        object.__setattr__(self, "step_ns", step)
        object.__setattr__(self, "count", count)

    def centres_ns(self) -> np.ndarray:
        """Bin centres in nanoseconds, shape ``(count,)``."""
        return self.start_ns + self.step_ns * np.arange(self.count)


def _frozen_array(value, name: str, shape: tuple, dtype=np.float64) -> np.ndarray:
    """Read-only contiguous copy of ``value``; ``shape`` entries of -1 match any length."""
    arr = np.array(value, dtype=dtype, copy=True)
    if arr.ndim != len(shape) or any(want not in (-1, got) for got, want in zip(arr.shape, shape)):
        raise ValueError(f"{name} must have shape {shape} (-1: any length), got {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
        arr = arr + 0.0  # -0.0 -> 0.0, so equal geometries hash equally
    arr = np.ascontiguousarray(arr)
    arr.flags.writeable = False
    return arr


def _unit_rows(arr: np.ndarray, name: str, atol: float = 1e-6) -> None:
    norms = np.linalg.norm(np.atleast_2d(arr), axis=-1)
    if np.any(np.abs(norms - 1.0) > atol):
        raise ValueError(f"{name} must be unit vectors (|norm - 1| <= {atol}); worst norm "
                         f"{norms.flat[np.argmax(np.abs(norms - 1))]:.6g}")


@dataclass(frozen=True, eq=False)
class TransportGeometry:
    """Everything that defines the transport operator ``P`` (pure arrays, no I/O).

    Parameters
    ----------
    wall_points, wall_normals
        ``(N, 3)`` wall sample ``w_n`` seen by each valid camera pixel and its unit normal, metres.
    camera_position, laser_origin, laser_spot, laser_normal
        ``c``, ``l0``, ``l`` (metres) and the unit wall normal ``n_l`` at ``l``, each ``(3,)``.
    grid
        The :class:`VoxelGrid` of the hidden volume.
    bins
        The :class:`TimeBins` of the transient.
    active
        Optional boolean mask ``(nz, ny, nx)`` of voxels that can contribute; ``None``: all.
        Inactive voxels are zero columns of ``P``.
    kernel
        ``"linear"`` or ``"gaussian"`` (see the module docstring).
    pulse_fwhm_ns
        Gaussian pulse full width at half maximum, ns; required for ``"gaussian"`` only.
    scale
        Radiometric constant multiplying every amplitude (dimensionless here).
    c_light
        Speed of light, metres per nanosecond.

    Arrays are copied to read-only float64 (mask: bool) on construction. Equality is by
    identity; compare :meth:`geometry_hash` values instead.
    """

    wall_points: np.ndarray
    wall_normals: np.ndarray
    camera_position: np.ndarray
    laser_origin: np.ndarray
    laser_spot: np.ndarray
    laser_normal: np.ndarray
    grid: VoxelGrid
    bins: TimeBins
    active: np.ndarray | None = None
    kernel: str = "linear"
    pulse_fwhm_ns: float | None = None
    scale: float = 1.0
    c_light: float = C_LIGHT_M_PER_NS
    _hash: list = field(default_factory=list, init=False, repr=False)

    def __post_init__(self):
        wp = _frozen_array(self.wall_points, "wall_points", (-1, 3))
        n = wp.shape[0]
        if n == 0:
            raise ValueError("wall_points must hold at least one pixel")
        wn = _frozen_array(self.wall_normals, "wall_normals", (n, 3))
        _unit_rows(wn, "wall_normals")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("wall_points", wp)
        set_("wall_normals", wn)
        for name in ("camera_position", "laser_origin", "laser_spot", "laser_normal"):
            set_(name, _frozen_array(getattr(self, name), name, (3,)))
        _unit_rows(self.laser_normal, "laser_normal")
        if not isinstance(self.grid, VoxelGrid):
            raise TypeError(f"grid must be a VoxelGrid, got {type(self.grid).__name__}")
        if not isinstance(self.bins, TimeBins):
            raise TypeError(f"bins must be a TimeBins, got {type(self.bins).__name__}")
        if self.active is not None:
            act = np.asarray(self.active)
            if act.dtype != np.bool_:
                raise ValueError(f"active must be a boolean mask, got dtype {act.dtype}")
            set_("active", _frozen_array(act, "active", self.grid.shape, dtype=np.bool_))
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.kernel == "gaussian":
            if self.pulse_fwhm_ns is None or not (math.isfinite(self.pulse_fwhm_ns) and self.pulse_fwhm_ns > 0):
                raise ValueError(f"pulse_fwhm_ns must be positive for the gaussian kernel, got {self.pulse_fwhm_ns!r}")
            set_("pulse_fwhm_ns", float(self.pulse_fwhm_ns))
        elif self.pulse_fwhm_ns is not None:
            raise ValueError("pulse_fwhm_ns is only used by kernel='gaussian'; leave it None for 'linear'")
        if not math.isfinite(self.scale):
            raise ValueError(f"scale must be finite, got {self.scale!r}")
        if not (math.isfinite(self.c_light) and self.c_light > 0):
            raise ValueError(f"c_light must be positive, got {self.c_light!r}")
        set_("scale", float(self.scale))
        set_("c_light", float(self.c_light))

    # -- derived sizes ----------------------------------------------------------------
    @property
    def n_pixels(self) -> int:
        return int(self.wall_points.shape[0])

    @property
    def n_bins(self) -> int:
        return self.bins.count

    @property
    def oshape(self) -> tuple[int, int]:
        """Transient shape ``(N, T)``."""
        return (self.n_pixels, self.n_bins)

    @property
    def ishape(self) -> tuple[int, int, int]:
        """Volume shape ``(nz, ny, nx)``."""
        return self.grid.shape

    def active_mask(self) -> np.ndarray:
        """The active mask, all ``True`` when none was given; shape ``(nz, ny, nx)``."""
        if self.active is None:
            return np.ones(self.grid.shape, dtype=bool)
        return np.asarray(self.active)

    def active_indices(self) -> np.ndarray:
        """Flat (C-order) indices of the active voxels, int64, increasing."""
        return np.flatnonzero(self.active_mask().ravel())

    def geometry_hash(self) -> str:
        """SHA-256 hex digest of all arrays (dtype, shape, bytes) and settings.

        Stable across runs and machines (little-endian bytes, ``repr`` of floats).
        ``active=None`` and an all-``True`` mask hash equally (same operator).
        """
        if self._hash:
            return self._hash[0]
        h = hashlib.sha256(_HASH_VERSION)

        def add_array(name: str, arr: np.ndarray) -> None:
            arr = np.ascontiguousarray(arr)
            arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
            h.update(f"{name}:{arr.dtype.str}:{arr.shape};".encode())
            h.update(arr.tobytes())

        for name in ("wall_points", "wall_normals", "camera_position", "laser_origin", "laser_spot",
                     "laser_normal"):
            add_array(name, getattr(self, name))
        add_array("active", self.active_mask())
        settings = (
            ("grid.origin", self.grid.origin), ("grid.voxel_size", self.grid.voxel_size),
            ("grid.shape", self.grid.shape),
            ("bins", (self.bins.start_ns, self.bins.step_ns, self.bins.count)),
            ("kernel", self.kernel), ("pulse_fwhm_ns", self.pulse_fwhm_ns),
            ("scale", self.scale), ("c_light", self.c_light),
        )
        h.update(repr(settings).encode())
        self._hash.append(h.hexdigest())
        return self._hash[0]


# --------------------------------------------------------------------------------------
# the shared per-chunk kernel
# --------------------------------------------------------------------------------------
class _Precomputed:
    """Per-voxel and per-pixel factors of tau and g that do not depend on the pair."""

    def __init__(self, geom: TransportGeometry):
        self.geom = geom
        self.cols = geom.active_indices()
        x = geom.grid.centres().reshape(-1, 3)[self.cols]  # (M_act, 3)
        self.x = x
        self.x_sq = np.einsum("ij,ij->i", x, x)
        spot = geom.laser_spot
        d_lx = x - spot
        self.r_l = np.sqrt(np.einsum("ij,ij->i", d_lx, d_lx))  # |l - x|
        cos_l = np.clip(d_lx @ geom.laser_normal / np.where(self.r_l > 0, self.r_l, 1.0), 0.0, None)
        cos_l[self.r_l == 0] = 0.0
        dx, dy, _ = geom.grid.voxel_size
        # laser-side factor of the amplitude: scale dx dy cos(x - l, n_l) / |x - l|^2
        self.amp_l = geom.scale * dx * dy * cos_l / np.where(self.r_l > 0, self.r_l**2, 1.0)
        w = geom.wall_points
        nw = geom.wall_normals
        self.w = w
        self.nw = nw
        self.w_sq = np.einsum("ij,ij->i", w, w)
        self.w_dot_nw = np.einsum("ij,ij->i", w, nw)
        # per-pixel path constant |l0 - l| + |w - c|
        self.path_const = float(np.linalg.norm(geom.laser_origin - spot)) + np.linalg.norm(
            w - geom.camera_position, axis=1)
        self.n_taps = 2 if geom.kernel == "linear" else _gaussian_taps(geom)

    @property
    def n_active(self) -> int:
        return int(self.cols.size)


def _gaussian_sigma(geom: TransportGeometry) -> float:
    return geom.pulse_fwhm_ns / _FWHM_PER_SIGMA


def _gaussian_taps(geom: TransportGeometry) -> int:
    """Most bins an interval of length ``6 sigma`` can overlap."""
    width = 2.0 * GAUSSIAN_TRUNCATION_SIGMAS * _gaussian_sigma(geom) / geom.bins.step_ns
    return int(math.floor(width)) + 2


def _chunk_taps(pre: _Precomputed, p0: int, p1: int) -> tuple[np.ndarray, np.ndarray]:
    """Time bins and weights of all (pixel, active voxel) pairs of pixels ``p0:p1``.

    Returns
    -------
    k : int64 array ``(p1 - p0, M_act, n_taps)``
        Time-bin index of each tap (may lie outside ``0 .. T-1``; such taps are dropped).
    weight : float64 array, same shape
        ``amplitude * kernel weight``; zero where the pair does not contribute.
    """
    geom = pre.geom
    w = pre.w[p0:p1]
    nw = pre.nw[p0:p1]
    # |x - w|^2 = |x|^2 - 2 x.w + |w|^2 and (x - w).n_w by matrix products (float64)
    d_sq = pre.x_sq[None, :] - 2.0 * (w @ pre.x.T)
    d_sq += pre.w_sq[p0:p1, None]
    np.maximum(d_sq, 0.0, out=d_sq)
    d = np.sqrt(d_sq)
    proj = (nw @ pre.x.T) - pre.w_dot_nw[p0:p1, None]  # (x - w).n_w = |x - w| cos
    np.maximum(proj, 0.0, out=proj)
    # amplitude = amp_l * cos_w / d^2 = amp_l * proj / d^3
    with np.errstate(divide="ignore", invalid="ignore"):
        amp = proj / (d_sq * d)
    amp[~np.isfinite(amp)] = 0.0
    amp *= pre.amp_l[None, :]
    # arrival time in units of bins, relative to bin 0
    tau = d
    tau += pre.r_l[None, :]
    tau += pre.path_const[p0:p1, None]
    tau *= 1.0 / geom.c_light  # ns
    f = (tau - geom.bins.start_ns) / geom.bins.step_ns
    if geom.kernel == "linear":
        k0 = np.floor(f)
        frac = f - k0
        k0 = k0.astype(np.int64)
        k = np.stack([k0, k0 + 1], axis=-1)
        weight = np.stack([amp * (1.0 - frac), amp * frac], axis=-1)
        return k, weight
    # gaussian: taps kstart .. kstart + n_taps - 1, kstart the bin holding tau - 3 sigma
    step = geom.bins.step_ns
    half = GAUSSIAN_TRUNCATION_SIGMAS * _gaussian_sigma(geom) / step  # in bins
    s = _gaussian_sigma(geom) / step * math.sqrt(2.0)  # sigma sqrt 2, in bins
    norm = math.erf(GAUSSIAN_TRUNCATION_SIGMAS / math.sqrt(2.0))  # truncated mass
    kstart = np.floor(f - half + 0.5)
    j = np.arange(pre.n_taps, dtype=np.float64)
    kf = kstart[..., None] + j  # (c, M, taps)
    rel = kf - f[..., None]  # bin centre minus tau, in bins
    lo = np.maximum(rel - 0.5, -half)
    hi = np.minimum(rel + 0.5, half)
    hi = np.maximum(hi, lo)
    weight = (erf(hi / s) - erf(lo / s)) * (0.5 / norm)
    weight *= amp[..., None]
    return kf.astype(np.int64), weight


def _default_chunk(pre: _Precomputed, chunk_pixels: int | None) -> int:
    if chunk_pixels is None:
        pairs = _DEFAULT_PAIRS_PER_CHUNK // max(1, pre.n_taps // 2)
        chunk_pixels = max(1, pairs // max(1, pre.n_active))
    chunk_pixels = int(chunk_pixels)
    if chunk_pixels <= 0:
        raise ValueError(f"chunk_pixels must be positive, got {chunk_pixels}")
    return min(chunk_pixels, pre.geom.n_pixels)


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(p0, min(n, p0 + size)) for p0 in range(0, n, size)]


def _sparse_entries(pre: _Precomputed, p0: int, p1: int):
    """Kept taps of a chunk, in (pixel, voxel, tap) order: local row, column, float32 weight."""
    T = pre.geom.n_bins
    k, weight = _chunk_taps(pre, p0, p1)
    w32 = weight.astype(np.float32)
    keep = (k >= 0) & (k < T) & (w32 != 0)
    pix = np.broadcast_to(np.arange(p1 - p0, dtype=np.int64)[:, None, None], k.shape)
    rows = pix[keep] * T + k[keep]
    cols = np.broadcast_to(pre.cols[None, :, None], k.shape)[keep]
    return rows, cols, w32[keep]


# --------------------------------------------------------------------------------------
# sparse matrix
# --------------------------------------------------------------------------------------
def estimate_sparse_nnz(geom: TransportGeometry, sample_pixels: int = 64) -> int:
    """Estimated number of stored entries of :func:`build_sparse`.

    Method: the exact per-pixel entry count (taps inside the bin range with a non-zero
    float32 weight, the same rule :func:`build_sparse` uses) is computed for
    ``sample_pixels`` pixels evenly spaced over the pixel list, and the mean count is
    multiplied by ``N``. Exact when ``sample_pixels >= N``; costs
    ``sample_pixels / N`` of a full build.
    """
    pre = _Precomputed(geom)
    n = geom.n_pixels
    if sample_pixels >= n:
        idx = np.arange(n)
    else:
        idx = np.unique(np.linspace(0, n - 1, int(sample_pixels)).round().astype(np.int64))
    count = 0
    for i in idx:
        rows, _, _ = _sparse_entries(pre, int(i), int(i) + 1)
        count += rows.size
    return int(round(count * n / idx.size))


def estimate_sparse_bytes(geom: TransportGeometry, sample_pixels: int = 64) -> int:
    """Estimated memory of the CSR matrix of :func:`build_sparse`, bytes.

    ``nnz * (4 + 4)`` (float32 data, int32 column indices) plus ``(N T + 1) * 4`` for the
    row pointer (int32: :func:`build_sparse` refuses matrices whose nnz needs int64),
    with ``nnz`` from :func:`estimate_sparse_nnz` (sampled pixels, extrapolated).
    """
    nnz = estimate_sparse_nnz(geom, sample_pixels)
    return int(nnz * 8 + (geom.n_pixels * geom.n_bins + 1) * 4)


def build_sparse(geom: TransportGeometry, chunk_pixels: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> sp.csr_matrix:
    """Build ``P`` as a CSR matrix of shape ``(N T, nz ny nx)``, float32 data, int32 indices.

    Vectorised over chunks of ``chunk_pixels`` pixels (default: about 2 million
    pixel-voxel pairs per chunk); ``progress(done_pixels, total_pixels)`` is called after
    each chunk. Column indices are sorted within rows; no duplicates, no explicit zeros.

    Raises
    ------
    ValueError
        If the row count, column count or nnz does not fit int32 indices.
    """
    n_rows = geom.n_pixels * geom.n_bins
    n_cols = geom.grid.size
    if n_cols > _INT32_MAX or n_rows > _INT32_MAX:
        raise ValueError(f"P of shape ({n_rows}, {n_cols}) does not fit int32 indices; use fewer "
                         "pixels/bins/voxels or ProceduralTransport")
    pre = _Precomputed(geom)
    if geom.kernel == "linear" and chunk_pixels is None:
        return _build_linear_csr(pre, n_rows, n_cols, progress)
    chunk_pixels = _default_chunk(pre, chunk_pixels)
    T = geom.n_bins
    datas, indices, indptrs = [], [], [np.zeros(1, dtype=np.int64)]
    nnz = 0
    n = geom.n_pixels
    for p0, p1 in _chunks(n, chunk_pixels):
        rows, cols, vals = _sparse_entries(pre, p0, p1)
        nnz += rows.size
        if nnz > _INT32_MAX:
            raise ValueError(f"P has more than {_INT32_MAX} non-zeros (int32 overflow) after {p1} of {n} "
                             f"pixels (estimate: {estimate_sparse_nnz(geom)}); use fewer pixels/voxels, a "
                             "narrower time window or ProceduralTransport")
        # sort by row, stable so columns stay increasing within each row; a chunk's local rows fit
        # 16 bits in practice, where numpy's stable sort is a radix sort (linear, 0.76 s -> 0.1 s
        # over the validation tilted scene's 27 M entries)
        small = (p1 - p0) * T < np.iinfo(np.int16).max
        order = np.argsort(rows.astype(np.int16) if small else rows, kind="stable")
        counts = np.bincount(rows, minlength=(p1 - p0) * T)
        datas.append(vals[order])
        indices.append(cols[order].astype(np.int32))
        indptrs.append(np.cumsum(counts, dtype=np.int64) + indptrs[-1][-1])
        if progress is not None:
            progress(p1, n)
    data = np.concatenate(datas) if datas else np.zeros(0, np.float32)
    idx = np.concatenate(indices) if indices else np.zeros(0, np.int32)
    indptr = np.concatenate(indptrs).astype(np.int32)
    mat = sp.csr_matrix((data, idx, indptr), shape=(n_rows, n_cols), copy=False)
    mat.has_sorted_indices = True
    return mat


def _linear_args(pre: _Precomputed) -> tuple:
    """The compiled linear-kernel loops' arguments (:mod:`nlospipe.forward.kernels`)."""
    geom = pre.geom
    return (pre.x, pre.x_sq, pre.r_l, pre.amp_l, np.ascontiguousarray(pre.w, np.float64), pre.w_sq,
            np.ascontiguousarray(pre.nw, np.float64), pre.w_dot_nw, np.asarray(pre.path_const, np.float64),
            1.0 / geom.c_light, float(geom.bins.start_ns), float(geom.bins.step_ns), int(geom.n_bins))


def build_linear_transpose(geom: TransportGeometry) -> sp.csr_matrix:
    """``P^T`` of the linear kernel in the bin-major column order of :func:`bin_major_transpose`,
    built directly by compiled loops in parallel over voxels (the same taps as :func:`build_sparse`),
    so the transpose pass over P is not needed: on the validation tilted scene (26.7 M non-zeros)
    0.16 s against 0.38 s. A row's entries are in pixel order, not sorted by column (the product
    does not need it; measured 13.1 against 12.6 ms per adjoint)."""
    from nlospipe.forward.kernels import linear_csr_t_fill, linear_tap_counts

    if geom.kernel != "linear":
        raise ValueError(f"build_linear_transpose: the {geom.kernel!r} kernel has no compiled transpose")
    pre = _Precomputed(geom)
    n_rows, n_cols = geom.n_pixels * geom.n_bins, geom.grid.size
    args = _linear_args(pre)
    if not np.all(np.diff(pre.cols) > 0):  # the rows are filled in the order of pre.cols
        raise AssertionError("build_linear_transpose: active voxels must be in increasing order")
    with _LAUNCH_LOCK:
        counts = linear_tap_counts(*args, True)
    nnz = int(counts.sum())
    if nnz > _INT32_MAX or n_rows > _INT32_MAX:
        raise ValueError(f"P^T with {nnz} non-zeros and {n_rows} columns does not fit int32 indices")
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    indices = np.empty(nnz, np.int32)
    data = np.empty(nnz, np.float32)
    with _LAUNCH_LOCK:
        linear_csr_t_fill(*args, offsets, indices, data)
    row_counts = np.zeros(n_cols, np.int64)
    row_counts[pre.cols] = counts
    indptr = np.concatenate([[0], np.cumsum(row_counts)]).astype(np.int32)
    mat = sp.csr_matrix((data, indices, indptr), shape=(n_cols, n_rows), copy=False)
    mat.has_sorted_indices = False
    return mat


def _build_linear_csr(pre: _Precomputed, n_rows: int, n_cols: int, progress) -> sp.csr_matrix:
    """The linear-kernel ``P`` built by compiled loops (:func:`nlospipe.forward.kernels.linear_csr_fill`):
    the same entries as the chunked numpy path (``chunk_pixels`` given), counted, then written in
    place, in parallel over pixels, with no temporary per-chunk arrays."""
    from nlospipe.forward.kernels import linear_csr_fill, linear_tap_counts

    geom = pre.geom
    args = _linear_args(pre)
    with _LAUNCH_LOCK:
        counts = linear_tap_counts(*args, False)
    nnz = int(counts.sum())
    if nnz > _INT32_MAX:
        raise ValueError(f"P has {nnz} non-zeros (int32 overflow); use fewer pixels/voxels, a narrower time "
                         "window or ProceduralTransport")
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    indptr = np.zeros(n_rows + 1, np.int64)
    indices = np.empty(nnz, np.int32)
    data = np.empty(nnz, np.float32)
    with _LAUNCH_LOCK:
        linear_csr_fill(*args, pre.cols.astype(np.int64), offsets, indptr, indices, data)
    if progress is not None:
        progress(geom.n_pixels, geom.n_pixels)
    mat = sp.csr_matrix((data, indices, indptr.astype(np.int32)), shape=(n_rows, n_cols), copy=False)
    mat.has_sorted_indices = True
    return mat


def sparse_nbytes(matrix: sp.csr_matrix) -> int:
    """Memory of a CSR matrix's three arrays, bytes."""
    return int(matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes)


class SparseTransport(MatrixLinop):
    """``P`` as a stored CSR matrix: ishape ``(nz, ny, nx)``, oshape ``(N, T)``, float32.

    Parameters
    ----------
    geom_or_matrix
        A :class:`TransportGeometry` (the matrix is built with :func:`build_sparse`) or a
        ready matrix from :func:`build_sparse`, which then needs ``oshape`` and ``ishape``.
    chunk_pixels, progress
        Passed to :func:`build_sparse`.
    matrix_t
        ``P^T`` in bin-major order when the caller has it (:func:`build_linear_transpose`); else it
        is formed on first use, from ``matrix`` (:func:`bin_major_transpose`) or from the geometry.
    transpose_geom
        The geometry (linear kernel) that ``matrix`` was built from by the compiled loops: ``P^T``
        is then built from it on first use (:func:`build_linear_transpose`, the same taps). Implied
        for a geometry with the linear kernel when ``chunk_pixels`` is None.

    Forward and adjoint run :class:`~nlospipe.forward.kernels.CsrKernel` (numba, all
    threads, float32 accumulation) on ``matrix`` and on the CSR matrix of its transpose, the
    latter with its columns in bin-major order (:func:`bin_major_transpose`). The transpose is
    formed on the first adjoint (or read of :attr:`matrix_t`), not before: a gradient solver
    calls :meth:`residual_gradient` instead, one pass over ``matrix`` alone
    (:mod:`nlospipe.forward.gradient_kernel`), and never needs it.
    """

    def __init__(self, geom_or_matrix, oshape=None, ishape=None, chunk_pixels: int | None = None,
                 progress: Callable[[int, int], None] | None = None, matrix_t: sp.csr_matrix | None = None,
                 transpose_geom: TransportGeometry | None = None):
        # P^T from the geometry's compiled loops (the same taps as the compiled P), when it is needed
        if transpose_geom is not None and transpose_geom.kernel != "linear":
            raise ValueError(f"SparseTransport: transpose_geom needs the linear kernel, not {transpose_geom.kernel!r}")
        self._transpose_geom = transpose_geom
        if isinstance(geom_or_matrix, TransportGeometry):
            self.geom = geom_or_matrix
            matrix = build_sparse(geom_or_matrix, chunk_pixels=chunk_pixels, progress=progress)
            oshape, ishape = geom_or_matrix.oshape, geom_or_matrix.ishape
            if geom_or_matrix.kernel == "linear" and chunk_pixels is None:
                self._transpose_geom = geom_or_matrix
        else:
            self.geom = None
            matrix = sp.csr_matrix(geom_or_matrix)
            if oshape is None or ishape is None:
                raise ValueError("SparseTransport(matrix) needs oshape=(N, T) and ishape=(nz, ny, nx)")
        super().__init__(matrix.astype(np.float32, copy=False), oshape=oshape, ishape=ishape,
                         dtype=np.float32, transpose=False)
        if matrix_t is not None and matrix_t.shape != (self.matrix.shape[1], self.matrix.shape[0]):
            raise ValueError(f"SparseTransport: matrix_t of shape {matrix_t.shape} is not the transpose's shape")
        if transpose_geom is not None and (transpose_geom.oshape, transpose_geom.ishape) != (self.oshape, self.ishape):
            raise ValueError("SparseTransport: transpose_geom's shapes differ from the matrix's")
        self._matrix_t = matrix_t
        self._kernel = CsrKernel(self.matrix)
        self._kernel_t = None
        self._gradient = None
        self._weights = (None, None)
        self._lazy_lock = threading.RLock()  # P^T and the kernels are made once, whichever thread asks first

    @property
    def matrix_t(self) -> sp.csr_matrix:
        """``P^T`` in bin-major column order (:func:`bin_major_transpose`), formed on first use:
        by :func:`build_linear_transpose` for a geometry with the linear kernel, else from
        ``matrix``. Threads that ask at once wait for the one that builds it."""
        with self._lazy_lock:
            if self._matrix_t is None:
                if self._transpose_geom is not None:
                    self._matrix_t = build_linear_transpose(self._transpose_geom)
                else:
                    self._matrix_t = bin_major_transpose(self.matrix, *self.oshape)
            return self._matrix_t

    def _forward(self, x):
        return self._kernel.matvec(x)

    def _adjoint(self, y):
        with self._lazy_lock:
            if self._kernel_t is None:
                self._kernel_t = CsrKernel(self.matrix_t)
        n, t = self.oshape
        return self._kernel_t.matvec(np.ascontiguousarray(y.reshape(n, t).T, dtype=np.float32))

    def residual_gradient(self, x, b=None):
        """``(P^T (P x - b), ||P x - b||^2)`` in one pass over ``P`` (``b`` None: 0)."""
        return self.weighted_residual_gradient(x, b, None)

    def weighted_residual_gradient(self, x, b, weights):
        """``(P^T W (W P x - b), ||W P x - b||^2)`` with ``W = diag(weights)`` (``weights``
        broadcast to ``oshape``; None: the identity), one pass over ``P``
        (:class:`~nlospipe.forward.gradient_kernel.ResidualGradientKernel`)."""
        x = np.asarray(x)
        if x.shape != self.ishape:
            raise ValueError(f"SparseTransport: input shape {x.shape} != ishape {self.ishape}")
        if b is not None and np.shape(b) != self.oshape:
            raise ValueError(f"SparseTransport: data shape {np.shape(b)} != oshape {self.oshape}")
        gradient, misfit = self.gradient_kernel(x, b, self._flat_weights(weights))
        return gradient.reshape(self.ishape), misfit

    @property
    def gradient_kernel(self):
        """The one-pass :class:`~nlospipe.forward.gradient_kernel.ResidualGradientKernel` of
        ``P``, made on first use."""
        from nlospipe.forward.gradient_kernel import ResidualGradientKernel

        with self._lazy_lock:
            if self._gradient is None:
                self._gradient = ResidualGradientKernel(self.matrix)
            return self._gradient

    def _flat_weights(self, weights) -> np.ndarray | None:
        """``weights`` broadcast to ``oshape`` and flattened (float32), once for the same array."""
        if weights is None:
            return None
        if self._weights[0] is not weights:  # the same weights every iteration: flatten once
            self._weights = (weights, np.ascontiguousarray(np.broadcast_to(weights, self.oshape), np.float32).ravel())
        return self._weights[1]

    def on_active(self):
        """As :meth:`Linop.on_active`: ``P`` on the voxels that have a non-zero
        (:class:`ActiveTransport`), with their flat indices."""
        return ActiveTransport(self), self.gradient_kernel.active


class ActiveTransport(Linop):
    """A :class:`SparseTransport` ``P`` on its active voxels only (``S``, those with a non-zero):
    ishape ``(|S|,)``, oshape ``(N, T)``. Its one-pass gradient reads and writes ``|S|`` floats
    (:meth:`~nlospipe.forward.gradient_kernel.ResidualGradientKernel.on_active`), where ``P``'s
    own scatters them into the whole volume; forward and adjoint go through ``P``."""

    def __init__(self, transport: SparseTransport):
        self.transport = transport
        self.active = transport.gradient_kernel.active
        super().__init__(transport.oshape, (self.active.size,), np.float32)

    def _forward(self, x):
        volume = np.zeros(self.transport.isize, np.float32)
        volume[self.active] = x
        return self.transport.forward(volume.reshape(self.transport.ishape))

    def _adjoint(self, y):
        return self.transport.adjoint(y).reshape(-1)[self.active]

    def residual_gradient(self, x, b=None):
        """``(P_S^T (P_S x - b), ||P_S x - b||^2)`` in one pass (``b`` None: 0)."""
        return self.weighted_residual_gradient(x, b, None)

    def weighted_residual_gradient(self, x, b, weights):
        """As :meth:`SparseTransport.weighted_residual_gradient`, on the active voxels."""
        x = np.asarray(x)
        if x.shape != self.ishape:
            raise ValueError(f"ActiveTransport: input shape {x.shape} != ishape {self.ishape}")
        if b is not None and np.shape(b) != self.oshape:
            raise ValueError(f"ActiveTransport: data shape {np.shape(b)} != oshape {self.oshape}")
        return self.transport.gradient_kernel.on_active(x, b, self.transport._flat_weights(weights))


def bin_major_transpose(matrix: sp.csr_matrix, n_pixels: int, n_bins: int) -> sp.csr_matrix:
    """``P^T`` as CSR with its columns in bin-major order: column ``k N + n`` is P's row ``n T + k``.

    A row of ``P^T`` (one voxel) has two taps per wall patch, at the bins its path lengths
    reach. Neighbouring patches see a voxel at nearly the same bin, so in bin-major order
    (the transient transposed to (T, N)) consecutive taps gather from neighbouring addresses,
    where in P's patch-major order they are ``T`` floats apart, each on a new cache line. The
    adjoint then reads the transient transposed, ``P^T y = P_bm^T vec(y^T)``. Measured on the
    paper operator (31.1 M non-zeros, 2 threads): 9.7 ms against 10.8 ms per adjoint. Built in
    one counting pass (:func:`~nlospipe.forward.kernels.transpose_in_row_order`).
    """
    order = np.arange(n_pixels * n_bins, dtype=np.int64).reshape(n_pixels, n_bins).T.ravel()
    return transpose_in_row_order(matrix, order)


# --------------------------------------------------------------------------------------
# matrix-free operator
# --------------------------------------------------------------------------------------
class ProceduralTransport(Linop):
    """``P`` computed on the fly (matrix-free): ishape ``(nz, ny, nx)``, oshape ``(N, T)``.

    Each call recomputes the taps of every (pixel, active voxel) pair, chunk by chunk of
    pixels, in float64; forward scatter-adds ``weight * v[x]`` into the chunk's bins and
    the adjoint gathers ``i[n, k] * weight`` into the voxels, both with ``np.bincount``
    (float64 accumulation); results are float32.

    Parameters
    ----------
    geom
        The :class:`TransportGeometry`.
    chunk_pixels
        Pixels per chunk (default: about 2 million pixel-voxel pairs per chunk).
    n_threads
        Worker threads over chunks (numpy releases the GIL in its large operations);
        default ``min(2, os.cpu_count())``; 1 runs serially.
    """

    def __init__(self, geom: TransportGeometry, chunk_pixels: int | None = None,
                 n_threads: int | None = None):
        super().__init__(geom.oshape, geom.ishape, np.float32)
        self.geom = geom
        self._pre = _Precomputed(geom)
        self.chunk_pixels = _default_chunk(self._pre, chunk_pixels)
        self._chunks = _chunks(geom.n_pixels, self.chunk_pixels)
        self.n_threads = int(n_threads) if n_threads is not None else min(2, os.cpu_count() or 1)
        if self.n_threads <= 0:
            raise ValueError(f"n_threads must be positive, got {self.n_threads}")

    def _padded_taps(self, p0: int, p1: int):
        """Flat bin index into a ``(p1 - p0, T + 2)`` buffer (guard bins 0 and T+1) and weights."""
        T = self.geom.n_bins
        k, weight = _chunk_taps(self._pre, p0, p1)
        np.clip(k, -1, T, out=k)
        k += 1 + (T + 2) * np.arange(p1 - p0, dtype=np.int64)[:, None, None]
        return k.ravel(), weight.ravel()

    def _map(self, func):
        if self.n_threads == 1 or len(self._chunks) == 1:
            return [func(c) for c in self._chunks]
        with ThreadPoolExecutor(max_workers=self.n_threads) as pool:
            return list(pool.map(func, self._chunks))

    def _forward(self, x):
        T = self.geom.n_bins
        xa = np.asarray(x, dtype=np.float64).ravel()[self._pre.cols]
        out = np.empty(self.oshape, dtype=np.float32)
        n_taps = self._pre.n_taps

        def run(chunk):
            p0, p1 = chunk
            flat, weight = self._padded_taps(p0, p1)
            weight = weight.reshape(p1 - p0, xa.size, n_taps)
            weight *= xa[None, :, None]
            buf = np.bincount(flat, weights=weight.ravel(), minlength=(p1 - p0) * (T + 2))
            out[p0:p1] = buf.reshape(p1 - p0, T + 2)[:, 1:-1]

        self._map(run)
        return out

    def _adjoint(self, y):
        return self._gather(y, squared=False).astype(np.float32)

    def column_square_sums(self, row_weights: np.ndarray | None = None) -> np.ndarray:
        """``||W P e_j||^2`` for every voxel (volume shape, float64), exact, one pass over the taps
        chunk by chunk: ``W = diag(row_weights)`` ((N, T) or broadcastable; None: the identity)."""
        weights = np.ones(self.oshape) if row_weights is None else np.broadcast_to(row_weights, self.oshape)
        return self._gather(np.square(weights, dtype=np.float64), squared=True).reshape(self.ishape)

    def _gather(self, y, squared: bool) -> np.ndarray:
        """``sum_rows y[row] P[row, j]`` per voxel, or with ``squared`` ``sum_rows y[row] P[row, j]^2``
        (float64, flat); the guard bins, where taps outside the window land, hold 0."""
        T = self.geom.n_bins
        m = self._pre.n_active
        n_taps = self._pre.n_taps
        ypad = np.zeros((self.geom.n_pixels, T + 2), dtype=np.float64)
        ypad[:, 1:-1] = y

        def run(chunk):
            p0, p1 = chunk
            flat, weight = self._padded_taps(p0, p1)
            if squared:
                weight *= weight
            weight *= ypad[p0:p1].ravel()[flat]
            vox = np.broadcast_to(np.arange(m, dtype=np.int64)[None, :, None], (p1 - p0, m, n_taps)).ravel()
            return np.bincount(vox, weights=weight, minlength=m)

        acc = np.sum(self._map(run), axis=0)
        out = np.zeros(self.isize, dtype=np.float64)
        out[self._pre.cols] = acc
        return out


# --------------------------------------------------------------------------------------
# reference
# --------------------------------------------------------------------------------------
def brute_force_transient(geom: TransportGeometry, v: np.ndarray) -> np.ndarray:
    """Transient ``i = P v`` by a pure-Python loop over pixels and voxels (tiny grids only).

    Written straight from Eqs. 6 and 9 (explicit vectors, no shared code with the fast
    paths); returns float64 ``(N, T)``.
    """
    v = np.asarray(v, dtype=np.float64)
    if v.shape != geom.ishape:
        raise ValueError(f"v must have shape {geom.ishape}, got {v.shape}")
    nz, ny, nx = geom.grid.shape
    ox, oy, oz = geom.grid.origin
    dx, dy, dz = geom.grid.voxel_size
    t0, step, T = geom.bins.start_ns, geom.bins.step_ns, geom.bins.count
    mask = geom.active_mask()
    l0 = [float(a) for a in geom.laser_origin]
    spot = [float(a) for a in geom.laser_spot]
    nl = [float(a) for a in geom.laser_normal]
    c = [float(a) for a in geom.camera_position]
    out = np.zeros((geom.n_pixels, T))

    def sub(a, b):
        return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    def norm(a):
        return math.sqrt(dot(a, a))

    if geom.kernel == "gaussian":
        sigma = geom.pulse_fwhm_ns / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        cut = 3.0 * sigma
        mass = math.erf(3.0 / math.sqrt(2.0))

    for n in range(geom.n_pixels):
        w = [float(a) for a in geom.wall_points[n]]
        nw = [float(a) for a in geom.wall_normals[n]]
        for iz in range(nz):
            for iy in range(ny):
                for ix in range(nx):
                    if not mask[iz, iy, ix] or v[iz, iy, ix] == 0.0:
                        continue
                    x = [ox + ix * dx, oy + iy * dy, oz + iz * dz]
                    xl, xw = sub(x, spot), sub(x, w)
                    rl, rw = norm(xl), norm(xw)
                    tau = (norm(sub(l0, spot)) + rl + rw + norm(sub(w, c))) / geom.c_light
                    cos_l = max(0.0, dot(xl, nl) / rl)
                    cos_w = max(0.0, dot(xw, nw) / rw)
                    g = cos_l * cos_w / (rl**2 * rw**2)
                    a = geom.scale * g * dx * dy * v[iz, iy, ix]
                    if geom.kernel == "linear":
                        f = (tau - t0) / step
                        k = math.floor(f)
                        frac = f - k
                        for kk, wt in ((k, 1.0 - frac), (k + 1, frac)):
                            if 0 <= kk < T:
                                out[n, kk] += a * wt
                    else:
                        for kk in range(T):
                            lo = max(t0 + (kk - 0.5) * step, tau - cut)
                            hi = min(t0 + (kk + 0.5) * step, tau + cut)
                            if hi > lo:
                                s = sigma * math.sqrt(2.0)
                                out[n, kk] += a * 0.5 * (math.erf((hi - tau) / s) - math.erf((lo - tau) / s)) / mass
    return out
