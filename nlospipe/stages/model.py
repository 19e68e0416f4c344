"""The reconstruction's forward model for a rig: wall patches, transport geometry, the operator P.

Wall patches
------------
Neighbouring valid pixels are binned into square patches of ``bin x bin`` pixels (the
paper's Fig. 1a patches ``w``). A patch's data is the mean over its usable pixels and its
wall point the mean of their wall points. Binning is exact to first order (the model is
smooth across a patch) and averages noise; ``auto`` picks the largest bin whose patch is
at most one voxel wide: across such a patch the path to a voxel changes by well under
one time bin (a 5 cm patch changes it by at most ~2 cm of the 10 cm bin on the paper rig).

Per-pixel gain
--------------
The camera's ``cos^4`` fall-off (:func:`nlospipe.simulator.radiometry.vignetting`) is a
known per-pixel gain; data are divided by it before binning, so ``P`` needs no pixel
factor.

Operator
--------
``P`` is the :mod:`nlospipe.transport.operator` model with ``scale = K`` (the rig's
radiometric constant, electrons m^2 per frame), so ``v`` comes out in units of albedo x
(cosine factors) x (covered fraction of the voxel face). It is a stored CSR matrix, cached
in an ``operator`` store keyed by the geometry hash, or procedural (matrix-free).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError, SettingsError, StoreError
from nlospipe.grid import VoxelGrid
from nlospipe.progress import QUIET
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import WallMap, laser_spot_normal, valid_pixel_mask, wall_map
from nlospipe.simulator.radiometry import signal_constant, vignetting
from nlospipe.transport.operator import (
    ProceduralTransport,
    SparseTransport,
    TimeBins,
    TransportGeometry,
    build_sparse,
    estimate_sparse_bytes,
)
from nlospipe.transport.support_kernels import geometry_reach


@dataclass(frozen=True)
class WallPatches:
    """Valid pixels grouped into patches.

    ``label`` (N,) patch index of each valid pixel (row-major order of the valid mask);
    ``points``/``normals`` (B, 3) patch wall points and unit normals; ``bin_px`` patch side.
    """

    label: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    bin_px: int

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    def average(self, data: np.ndarray, usable: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mean of ``data`` (N, ...) over each patch's usable pixels; returns (B, ...) and the pixel counts (B,)."""
        usable = np.ones(data.shape[0], bool) if usable is None else usable
        counts = np.bincount(self.label[usable], minlength=self.count).astype(np.float64)
        flat = data[usable].reshape(int(usable.sum()), -1).astype(np.float64)
        sums = np.zeros((self.count, flat.shape[1]))
        np.add.at(sums, self.label[usable], flat)
        with np.errstate(invalid="ignore", divide="ignore"):
            means = sums / counts[:, None]
        means[counts == 0] = 0.0
        return means.reshape((self.count,) + data.shape[1:]), counts


def capture_wall_map(rig: Rig, capture) -> WallMap:
    """The wall map a capture store was measured through: its own ``wall_points`` / ``wall_normals``
    (height, width, 3) where it holds them (a capture of a transient store, ``simulate capture
    --from-transient``; NaN where no pixel), else the rig's :func:`~nlospipe.rig.geometry.wall_map`."""
    if capture is None or not capture.has("wall_points"):
        return wall_map(rig)
    cam = rig.settings.camera
    points = capture.array("wall_points").astype(np.float64)
    normals = capture.array("wall_normals").astype(np.float64) if capture.has("wall_normals") else None
    expected = (cam.height_px, cam.width_px, 3)
    if points.shape != expected or normals is None or normals.shape != expected:
        raise NlosError(f"{str(capture.path)!r}: its wall_points / wall_normals must both have shape {expected}")
    valid = valid_pixel_mask(rig) & np.isfinite(points).all(axis=-1) & np.isfinite(normals).all(axis=-1)
    return WallMap(points, normals, valid)


def pixel_footprint_m(rig: Rig, wall: WallMap | None = None) -> float:
    """Median distance between horizontally neighbouring pixels' wall points (of ``wall``, default the
    rig's wall map), metres."""
    points = (wall or wall_map(rig)).points
    for axis in (1, 0):  # horizontal neighbours, else vertical ones (a map with every other column)
        steps = np.linalg.norm(np.diff(points, axis=axis), axis=-1)
        steps = steps[np.isfinite(steps) & (steps > 0)]
        if steps.size:
            return float(np.median(steps))
    raise NlosError("the wall map has no two neighbouring pixels with wall points; pass --pixel-bin")


def largest_bin(rig: Rig) -> int:
    """The largest patch side (pixels) that leaves more than one patch along the camera's longer side."""
    camera = rig.settings.camera
    return max(1, max(camera.width_px, camera.height_px) // 2)


def auto_bin(rig: Rig, voxel_size_m: float, wall: WallMap | None = None) -> int:
    """Largest patch side (pixels) whose wall patch is at most one voxel wide (at least 1, at most
    :func:`largest_bin`: a small grid of wall points is not binned into a single patch)."""
    return min(largest_bin(rig), max(1, int(np.floor(voxel_size_m / pixel_footprint_m(rig, wall)))))


def wall_patches(rig: Rig, pixel_index: np.ndarray, wall_points: np.ndarray, wall_normals: np.ndarray,
                 bin_px: int) -> WallPatches:
    """Group the valid pixels (``pixel_index`` (N, 2) rows/cols, with their wall points) into patches."""
    if bin_px < 1:
        raise SettingsError("pixel bin must be at least 1")
    camera = rig.settings.camera
    if bin_px > largest_bin(rig):
        raise SettingsError(f"--pixel-bin {bin_px} leaves at most one wall patch per image row or column of the "
                            f"{camera.width_px} x {camera.height_px} px camera, which resolves nothing; use at most "
                            f"{largest_bin(rig)}")
    width = camera.width_px
    block = (pixel_index[:, 0] // bin_px) * ((width + bin_px - 1) // bin_px) + pixel_index[:, 1] // bin_px
    blocks, label = np.unique(block, return_inverse=True)
    counts = np.bincount(label).astype(float)
    points = np.zeros((len(blocks), 3))
    normals = np.zeros((len(blocks), 3))
    np.add.at(points, label, wall_points)
    np.add.at(normals, label, wall_normals)
    points /= counts[:, None]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return WallPatches(label.astype(np.int64), points, normals, bin_px)


NOISE_ONLY_Z2 = 1.5
"""A capture whose mean ``(h / sigma)^2`` is below this holds hardly more than noise: an empty scene
reads 1.26-1.29 (``simulate capture --scene empty``, 10 frames, small and paper rigs; 1 would be
pure white noise), the small rig's letters at 0.192 of its exposure 1.9, at full exposure 5.4,
the paper rig's letters 7.6."""


def signal_warning(measurements: np.ndarray, variance: np.ndarray | None, frames, label: str) -> str | None:
    """A warning when a capture's ``measurements`` (N, M) DN hold no signal: all zero, or (with the
    store's one-frame ``variance`` and ``frames``) a mean ``(h / sigma)^2`` below :data:`NOISE_ONLY_Z2`."""
    usable = np.isfinite(measurements)
    if not np.any(measurements[usable]):
        return f"warning: {label} is all zero: there is no signal to reconstruct"
    if variance is None or not isinstance(frames, (int, float)) or frames < 1:
        return None
    var = variance / float(frames)
    good = usable & np.isfinite(var) & (var > 0)
    if not good.any():
        return None
    z2 = float(np.mean(measurements[good] ** 2 / var[good]))
    if z2 < NOISE_ONLY_Z2:
        return (f"warning: {label} is hardly above its noise (mean (h / sigma)^2 = {z2:.2f}; noise alone reads "
                f"about 1.3): the result will show mostly noise. Check the laser, the exposure and the frames")
    return None


def pixel_gain(rig: Rig, pixel_index: np.ndarray) -> np.ndarray:
    """The known per-pixel gain (cos^4 fall-off) of the valid pixels, (N,)."""
    return vignetting(rig)[pixel_index[:, 0], pixel_index[:, 1]]


def valid_pixels(rig: Rig, wall: WallMap | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row/column (N, 2), wall points (N, 3) and normals (N, 3) of the valid pixels of ``wall``
    (default: the rig's wall map)."""
    wall = wall or wall_map(rig)
    rows, cols = np.nonzero(wall.valid)
    return np.stack([rows, cols], axis=1), wall.valid_points(), wall.valid_normals()


@dataclass(frozen=True)
class Support:
    """What the scene's geometry can reach: the time bins ``bins`` (slice) any (patch, voxel)
    path lands in (one bin of margin each side), and the voxels ``active`` whose strongest
    geometry weight reaches ``prune`` times the strongest of their depth layer (None: all); ``first_ns`` and
    ``last_ns`` the earliest and latest arrival of any pair (ns; NaN when none reaches)."""

    bins: slice
    active: np.ndarray | None
    pruned_voxels: int
    first_ns: float = float("nan")
    last_ns: float = float("nan")

    def quiet_bins(self, time_ns: np.ndarray, margin_ns: float = 0.0) -> np.ndarray:
        """Bins of ``time_ns`` (ns) more than one bin and ``margin_ns`` before the first or after the
        last arrival: no path reaches them, so they hold only noise and ambient light."""
        time_ns = np.asarray(time_ns, float)
        if not np.isfinite(self.first_ns) or len(time_ns) < 2:
            return np.zeros(len(time_ns), bool)
        step = float(time_ns[1] - time_ns[0])
        return (time_ns < self.first_ns - step - margin_ns) | (time_ns > self.last_ns + step + margin_ns)


EARLY_REFUSAL_FACTOR = 2.0
"""The early estimate (:func:`early_operator_gb`) refuses only above this many times ``--max-memory``:
pruning and cropping may remove part of the bound (on the paper rig at 5 cm the bound was 0.50 GB
and the estimate after support 0.50 GB; the factor leaves room for rigs that prune more)."""


def early_operator_gb(patches: int, voxels: int, time_step_ns: float, kernel: str, pulse_fwhm_ns: float) -> float:
    """Upper estimate (GB) of the sparse ``P`` and its transpose before the support pass, which costs
    ``patches x voxels`` itself: every voxel active, each (patch, voxel) pair holding the time
    kernel's taps (2 for ``linear``; the bins ``6 sigma`` of the pulse overlap for ``gaussian``),
    8 bytes per entry (float32 value, int32 index), twice."""
    if kernel == "linear":
        taps = 2
    else:
        taps = int(np.floor(6.0 * pulse_fwhm_ns / 2.3548 / time_step_ns)) + 2
    return 2.0 * patches * voxels * taps * 8 / 1e9


def support(rig: Rig, patches: WallPatches, grid: VoxelGrid, time_ns: np.ndarray, crop_time: bool = True,
            prune: float = 0.0, margin_ns: float = 0.0, pairs_per_chunk: int = 1 << 22,
            progress=None) -> Support:
    """Time bins and voxels that can contribute (paper Eqs. 6 and 9 over every pair, in chunks).

    Pruning by ``g`` removes voxels behind the wall or seen only at grazing angles: a voxel is kept
    when its strongest weight over the patches reaches ``prune`` times the strongest of its depth
    layer (a box that reaches the wall would otherwise be pruned to its first layers); cropping
    removes bins before the earliest and after the latest arrival, plus ``margin_ns`` and one
    bin each side (the time kernel's reach). Cropping leaves the model exact: a cropped bin
    receives nothing from any voxel. ``progress(done, total)`` is called after each chunk of patches.
    """
    s = rig.settings
    x = grid.centres().reshape(-1, 3)
    spot, origin, camera = (np.asarray(v, float) for v in (s.laser.spot, s.laser.origin, s.camera.position))
    n_l = laser_spot_normal(rig)
    to_spot = x - spot
    d1 = np.linalg.norm(to_spot, axis=1)
    cos_l = np.maximum(to_spot @ n_l / d1, 0.0)
    fixed = np.linalg.norm(origin - spot) + np.linalg.norm(patches.points - camera, axis=1)  # (B,)
    g_max = np.zeros(len(x))
    path_min, path_max = np.full(len(x), np.inf), np.full(len(x), -np.inf)
    chunk = max(1, pairs_per_chunk // len(x))
    for b0 in range(0, patches.count, chunk):  # compiled, in parallel over voxels; chunks for progress
        geometry_reach(x, d1, cos_l, patches.points[b0:b0 + chunk], patches.normals[b0:b0 + chunk],
                       fixed[b0:b0 + chunk], g_max, path_min, path_max)
        if progress is not None:
            progress(min(b0 + chunk, patches.count), patches.count)
    t_min, t_max = float(path_min.min()), float(path_max.max())
    from nlospipe.grid import C_LIGHT_M_PER_NS

    time_ns = np.asarray(time_ns, float)
    bins = slice(0, len(time_ns))
    if crop_time and np.isfinite(t_min):
        step = float(time_ns[1] - time_ns[0])
        first = int(np.searchsorted(time_ns, t_min / C_LIGHT_M_PER_NS - step - margin_ns)) - 1
        last = int(np.searchsorted(time_ns, t_max / C_LIGHT_M_PER_NS + step + margin_ns)) + 1
        bins = slice(max(0, first), min(len(time_ns), last))
    active = None
    pruned = 0
    if prune > 0 and g_max.max() > 0:
        # relative to the strongest voxel of the same depth layer: g falls as 1/r^4, so beside the
        # wall one layer would outshine the whole box and a global reference would prune it all
        layer_max = g_max.reshape(grid.shape).max(axis=(1, 2), keepdims=True)
        keep = (g_max.reshape(grid.shape) >= prune * layer_max).ravel() & (g_max > 0)
        pruned = int((~keep).sum())
        active = keep.reshape(grid.shape) if pruned else None
    return Support(bins, active, pruned, t_min / C_LIGHT_M_PER_NS, t_max / C_LIGHT_M_PER_NS)


def transport_geometry(rig: Rig, patches: WallPatches, grid: VoxelGrid, time_ns: np.ndarray,
                       kernel: str = "linear", active: np.ndarray | None = None) -> TransportGeometry:
    """The :class:`TransportGeometry` of ``P`` for these patches, grid and time bins."""
    s = rig.settings
    time_ns = np.asarray(time_ns, float)
    step = float(np.median(np.diff(time_ns)))
    if not np.allclose(np.diff(time_ns), step, rtol=1e-6, atol=1e-9):
        raise SettingsError("time bins must be evenly spaced")
    return TransportGeometry(
        wall_points=patches.points, wall_normals=patches.normals,
        camera_position=np.asarray(s.camera.position, float), laser_origin=np.asarray(s.laser.origin, float),
        laser_spot=np.asarray(s.laser.spot, float), laser_normal=laser_spot_normal(rig),
        grid=grid, bins=TimeBins(float(time_ns[0]), step, len(time_ns)), active=active, kernel=kernel,
        pulse_fwhm_ns=s.laser.pulse_fwhm_ns if kernel == "gaussian" else None, scale=signal_constant(rig))


def column_norms(op, probes: int = 16, seed: int = 0, row_weights: np.ndarray | None = None) -> np.ndarray:
    """``||W P e_j||`` for every voxel ``j`` (volume shape), ``W = diag(row_weights)`` (the output's
    shape; None: the identity): exact for the sparse matrix and the procedural ``P``, a Hutchinson
    estimate ``sqrt(mean_z z * P^T W^2 P z)`` with Rademacher probes for any other operator. (The
    estimate is poor where neighbouring columns overlap, as a voxel's do: on the small rig 16
    probes put some columns at 0.002 of their norm, and the normalised solve then took a step 400
    times too short.)"""
    if isinstance(op, ProceduralTransport):
        return np.sqrt(op.column_square_sums(row_weights))
    if isinstance(op, SparseTransport):
        from nlospipe.transport.kernels import column_square_sums, weighted_column_square_sums

        m = op.matrix
        if row_weights is None:
            squares = column_square_sums(m.indices, m.data, m.shape[1])
        else:
            weights = np.ascontiguousarray(np.broadcast_to(row_weights, op.oshape), np.float32).ravel()
            squares = weighted_column_square_sums(m.indptr, m.indices, m.data, weights, m.shape[1])
        return np.sqrt(squares).reshape(op.ishape)
    if row_weights is not None:
        from nlospipe.solvers.linop import Compose, Multiply

        op = Compose([Multiply(op.oshape, row_weights), op])
    rng = np.random.default_rng(seed)
    total = np.zeros(op.ishape)
    for _ in range(probes):
        z = rng.choice(np.array([-1.0, 1.0], np.float32), size=op.ishape)
        total += z * op.adjoint(op.forward(z))
    estimate = np.sqrt(np.maximum(total / probes, 0.0))
    # a noisy estimate can reach 0 where the true norm is not: keep every voxel in the support
    return np.maximum(estimate, 1e-3 * estimate.max())


def _load_cached(path: Path, geom: TransportGeometry):
    from nlospipe.stores.store import open_store

    store = open_store(path, "operator")
    if store.metadata.get("geometry_hash") != geom.geometry_hash():
        return None
    import scipy.sparse as sp

    matrix = sp.csr_matrix((store.array("data"), store.array("indices"), store.array("indptr")),
                           shape=(geom.n_pixels * geom.n_bins, geom.grid.size))
    return SparseTransport(matrix, oshape=geom.oshape, ishape=geom.ishape)


ONE_PASS_MEMORY_FACTOR = 0.5
"""Memory of the one-pass gradient kernel (:mod:`nlospipe.transport.gradient_kernel`) over the CSR
matrix's own 8 bytes a non-zero: its renumbered column indices, 2 or 4 bytes, counted at 4."""


def build_operator(geom: TransportGeometry, form: str = "sparse", cache_dir: Path | None = None,
                   max_memory_gb: float = 8.0, progress=QUIET, transpose: bool = True, one_pass: bool = False):
    """``P`` as a linear operator: ``form`` is ``"sparse"`` (cached CSR) or ``"procedural"``.

    The sparse form first estimates its memory; above ``max_memory_gb`` it refuses with
    an error that suggests the procedural form or a coarser grid. What the solve will hold
    besides the matrix: ``transpose``, ``P^T`` (ADMM, or a data term ``C P`` or ``B P``: once more
    the matrix); ``one_pass``, the one-pass gradient kernel (a data term that is ``P`` itself with
    row weights: :data:`ONE_PASS_MEMORY_FACTOR` of the matrix). NNLS on a transient with its
    weights holds ``1.5`` times the matrix, ADMM there ``2.5``, a capture's solve ``2``. With
    ``cache_dir`` the matrix is stored as ``P-<hash>.zarr`` there and reused while the geometry
    hash matches.
    Returns ``(operator, info)`` with ``info`` a dict for the volume store's record.
    """
    info = {"form": form, "geometry_hash": geom.geometry_hash(), "kernel": geom.kernel,
            "patches": geom.n_pixels, "bins": geom.n_bins, "voxels": geom.grid.size,
            "active_voxels": int(geom.active_mask().sum())}
    if form == "procedural":
        return ProceduralTransport(geom), info | {"reused": False}
    if form != "sparse":
        raise SettingsError(f"operator form must be 'sparse' or 'procedural', got {form!r}")
    estimate = estimate_sparse_bytes(geom)
    info["estimated_bytes"] = int(estimate)
    factor = 1.0 + (1.0 if transpose else 0.0) + (ONE_PASS_MEMORY_FACTOR if one_pass else 0.0)
    need_gb = factor * estimate / 1e9
    held = [name for name, on in (("its transpose", transpose), ("the gradient kernel's indices", one_pass)) if on]
    progress.note(f"operator P: {geom.n_pixels} patches x {geom.n_bins} bins x {info['active_voxels']} voxels, "
                  f"estimated {estimate / 1e9:.2f} GB (x{factor:g} in the solve"
                  f"{' with ' + ' and '.join(held) if held else ''})")
    if need_gb > max_memory_gb:
        raise NlosError(f"the sparse operator needs about {need_gb:.1f} GB, above --max-memory {max_memory_gb:g} GB; "
                        f"use --operator procedural (matrix-free, slower) or a coarser grid (--voxel-size) "
                        f"or larger wall patches (--pixel-bin)")
    cache = None if cache_dir is None else Path(cache_dir) / f"P-{geom.geometry_hash()[:16]}.zarr"
    if cache is None:
        return _build(geom, None, info, progress)
    from nlospipe.stages.operator_cache import building

    with building(cache, progress):     # one builder per operator; the others wait and reuse it
        return _build(geom, cache, info, progress)


def _build(geom: TransportGeometry, cache: Path | None, info: dict, progress):
    """Load ``P`` from ``cache`` if it holds this geometry's, else build it (and cache it)."""
    if cache is not None and cache.exists():
        try:
            op = _load_cached(cache, geom)
        except StoreError:
            op = None
        if op is not None:
            progress.note(f"reusing cached operator {cache}")
            return op, info | {"reused": True, "cache": str(cache), "nnz": int(op.matrix.nnz)}
    with progress.task("building P", total=geom.n_pixels) as advance:
        last = [0]

        def report(done, total):
            advance(done - last[0])
            last[0] = done

        matrix = build_sparse(geom, progress=report)
    # P^T (for ADMM's adjoint) is built on first use: NNLS takes one pass over P and never needs it
    op = SparseTransport(matrix, oshape=geom.oshape, ishape=geom.ishape,
                         transpose_geom=geom if geom.kernel == "linear" else None)
    if cache is not None:
        from nlospipe.stores.store import create_store

        try:
            with create_store(cache, "operator", rig=None, settings={"kernel": geom.kernel},
                              metadata={"geometry_hash": geom.geometry_hash(), "shape": list(matrix.shape),
                                        "grid": geom.grid.to_dict(), "oshape": list(geom.oshape)},
                              overwrite=True) as out:
                out.put("data", matrix.data)
                out.put("indices", matrix.indices)
                out.put("indptr", matrix.indptr.astype(np.int64))
        except (OSError, StoreError) as exc:  # disk full, a read-only folder: the operator is in memory
            progress.note(f"note: could not cache the operator in {str(cache.parent)!r} "
                          f"({getattr(exc, 'strerror', None) or exc}); continuing without the cache")
            cache = None
    return op, info | {"reused": False, "cache": str(cache) if cache else None, "nnz": int(matrix.nnz)}
