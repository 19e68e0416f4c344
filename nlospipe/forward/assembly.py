"""P for a rig: which bins and voxels the geometry reaches, the transport geometry, column norms.

``P`` is the :mod:`nlospipe.forward.operator` model with ``scale = K`` (the rig's radiometric
constant, :func:`nlospipe.forward.radiometry.signal_constant`, electrons m^2 per frame), so ``v``
comes out in units of albedo x (cosine factors) x (covered fraction of the voxel face). It is
built as a stored CSR matrix (cached by :mod:`nlospipe.reconstruction.operator_cache`) or used
procedurally (matrix-free). This module says which time bins and voxels can contribute
(:func:`support`), sets up the geometry of the patches and the grid (:func:`transport_geometry`)
and gives the column norms ``||W P e_j||`` the solvers normalise by (:func:`column_norms`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import SettingsError
from nlospipe.forward.operator import ProceduralTransport, SparseTransport, TimeBins, TransportGeometry
from nlospipe.forward.radiometry import signal_constant
from nlospipe.forward.support_kernels import geometry_reach
from nlospipe.forward.wall_patches import WallPatches
from nlospipe.grid import VoxelGrid
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import laser_spot_normal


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
        from nlospipe.forward.kernels import column_square_sums, weighted_column_square_sums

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
