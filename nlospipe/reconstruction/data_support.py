r"""The voxels the data allow: a non-negative volume cannot put light where the data hold none.

Every term of ``i = P v`` is non-negative (``P >= 0``, ``v >= 0``), so a voxel ``x`` with
``v(x) > 0`` adds light to every wall patch ``b`` at its arrival time ``tau_b(x)`` (paper Eq. 9),
and nothing else can cancel it. Where the measured transient of some patch is empty at that time,
the voxel must be empty. With noise and model error this becomes a vote: voxel ``x`` is kept when
the data hold signal near its arrival time for at least ``need`` of the patches that see it,

.. math::

    \frac{\#\{b : g_b(x) > 0,\ \max_{|k - k_b(x)| \le r} i_b[k] > \ell\}}{\#\{b : g_b(x) > 0\}} \ge need

with ``k_b(x)`` the bin of ``tau_b(x)``, a tolerance ``r`` bins (the time kernel's two taps, the
depth step and the patch's width) and the signal level ``\ell`` (:func:`signal_level`). For the
independent renders (1 cm bins, 1 cm depth steps) this keeps about 2-3 % of the grid's voxels and
every voxel of the true surfaces (docs/reconstruct.md), and P shrinks by the same factor: the
model holds only the voxels that can contribute, which the data, not only the geometry, decide.

Exact where the data are exact: a voxel is dropped only when more than ``1 - need`` of its patches
see nothing at its arrival time. Applied by ``reconstruct`` where the depth is sampled finely
(time-resolved transients); off for PMD rigs, whose recovered transients ring in time (an empty
bin there is not evidence of no light).
"""

from __future__ import annotations

import math

import numpy as np

from nlospipe.forward.support_kernels import data_votes
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid

NEED_FRACTION = 0.9
"""Fraction of a voxel's patches whose data must hold signal at its arrival time."""

RELATIVE_LEVEL = 1e-3
"""Signal level as a fraction of the data's largest value (the floor of :func:`signal_level`)."""

NOISE_SIGMAS = 4.0
"""Signal level in noise standard deviations (estimated where no path can arrive)."""

OUTLIER_FACTOR = 10.0
"""A sample above this many times the :data:`OUTLIER_RANK`-th brightest patch's peak is an outlier
(a hot pixel, a glitch): it does not set the signal level."""

OUTLIER_RANK = 5
"""The rank of the patch peak that outliers are measured against (the brightest few patches may
each hold one)."""


MIN_OUTLIER_PATCHES = 20
"""Patches below which no sample is called an outlier (with a few patches the fifth-brightest says
little about the brightest)."""


def outliers(data: np.ndarray) -> tuple[np.ndarray, float]:
    """``(mask, above)``: the samples of ``data`` (B, T) that are outliers, and the level they exceed.

    An outlier (a glitch, a cosmic ray, one hot reading) is above ``above`` =
    :data:`OUTLIER_FACTOR` times the :data:`OUTLIER_RANK`-th largest of the patches' peaks, and
    alone in time: above :data:`OUTLIER_FACTOR` times every sample two and three bins away in its
    patch (the import's shift onto the total path time may split a one-bin spike over two bins).
    Light from a surface spreads over more bins (the surface's spread of path lengths), so a bright
    real peak, of a surface beside the wall for instance, is not taken for one; a point-like object
    whose light falls within two bins and outshines the rest tenfold would be. None with fewer than
    :data:`MIN_OUTLIER_PATCHES` patches (``above`` is then ``inf``).
    """
    data = np.asarray(data)
    mask = np.zeros(data.shape, bool)
    if data.ndim != 2 or len(data) < MIN_OUTLIER_PATCHES or data.shape[1] < 3:
        return mask, math.inf
    peaks = np.sort(data.max(axis=1))[::-1]
    reference = float(peaks[OUTLIER_RANK - 1])
    if reference <= 0:
        return mask, math.inf
    above = OUTLIER_FACTOR * reference
    padded = np.pad(np.abs(data), ((0, 0), (3, 3)), constant_values=0.0)
    n = data.shape[1]
    around = np.maximum.reduce([padded[:, 3 + k:3 + k + n] for k in (-3, -2, 2, 3)])
    mask = (data > above) & (data > OUTLIER_FACTOR * around)
    return mask, above


def robust_peak(data: np.ndarray) -> tuple[float, int, float]:
    """``(top, count, above)``: the largest sample of ``data`` (B, T) that is not an outlier
    (:func:`outliers`), the count of outliers, and the level they exceed. On the validation renders
    the brightest patch is at most 1.31 times the fifth, so clean data keep their maximum."""
    data = np.asarray(data)
    if not data.size:
        return 0.0, 0, math.inf
    mask, above = outliers(data)
    count = int(mask.sum())
    return float(np.max(np.where(mask, -np.inf, data))) if count else float(np.max(data)), count, above


MIN_QUIET_BINS = 16
"""Quiet bins a patch needs before its background is estimated from them."""


def background(data: np.ndarray, quiet_bins: np.ndarray | None) -> np.ndarray:
    """Each patch's constant background (ambient light, dark counts): the median of its samples in
    ``quiet_bins`` (bins no path from the box reaches, :meth:`nlospipe.forward.assembly.Support.quiet_bins`).
    Zeros where fewer than :data:`MIN_QUIET_BINS` bins are quiet. The median ignores a peak from
    outside the box (the wall's own first bounce) that covers less than half of those bins. A
    render holds exactly zero there, so it is left as it is."""
    data = np.asarray(data)
    if quiet_bins is None or int(np.sum(quiet_bins)) < MIN_QUIET_BINS:
        return np.zeros(len(data))
    return np.median(data[:, quiet_bins], axis=1)


def signal_level(data: np.ndarray, quiet_bins: np.ndarray | None = None) -> float:
    """The level above which a sample holds signal: the larger of ``RELATIVE_LEVEL`` times the data's
    peak (:func:`robust_peak`, so one hot sample cannot raise it above the object's light) and
    ``NOISE_SIGMAS`` noise standard deviations, the noise estimated (1.4826 times the median
    absolute deviation) over ``quiet_bins`` (bins no path reaches; None or empty: no estimate)."""
    data = np.asarray(data)
    top, _, _ = robust_peak(data)
    level = RELATIVE_LEVEL * max(top, 0.0)
    if quiet_bins is not None and quiet_bins.any():
        quiet = data[:, quiet_bins]
        sigma = 1.4826 * float(np.median(np.abs(quiet - np.median(quiet))))
        level = max(level, NOISE_SIGMAS * sigma)
    return level


def tolerance_bins(depth_step_m: float, time_step_ns: float) -> int:
    """Bins either side of the arrival that count: 2 (the linear kernel's taps and rounding) plus the
    path a depth step adds (about ``dz``, per leg) in bins."""
    return 2 + int(math.ceil(depth_step_m / (C_LIGHT_M_PER_NS * time_step_ns) - 1e-9))


def data_support(data: np.ndarray, time_ns: np.ndarray, patch_points: np.ndarray, patch_normals: np.ndarray,
                 grid: VoxelGrid, laser_origin, laser_spot, laser_normal, camera_position,
                 level: float, tolerance: int, need: float = NEED_FRACTION,
                 candidates: np.ndarray | None = None) -> np.ndarray:
    """Boolean mask (grid shape) of the voxels the data allow (module docstring).

    ``data`` (B, T) the patches' transients on the bins ``time_ns`` (evenly spaced, ns);
    ``candidates`` (grid shape, bool) limits the test to those voxels (others are False).
    """
    data = np.asarray(data)
    time_ns = np.asarray(time_ns, np.float64)
    n_patches, n_bins = data.shape
    step = float(time_ns[1] - time_ns[0]) if n_bins > 1 else 1.0
    signal = data > level
    # dilate along time by the tolerance: a sample counts when any bin within r holds signal
    cumulative = np.concatenate([np.zeros((n_patches, 1), np.int64), np.cumsum(signal, axis=1)], axis=1)
    lo = np.clip(np.arange(n_bins) - tolerance, 0, n_bins)
    hi = np.clip(np.arange(n_bins) + tolerance + 1, 0, n_bins)
    near_signal = (cumulative[:, hi] - cumulative[:, lo]) > 0  # (B, T)
    centres = grid.centres().reshape(-1, 3)
    index = np.arange(len(centres)) if candidates is None else np.flatnonzero(np.asarray(candidates).ravel())
    x = centres[index]
    spot, origin, camera = (np.asarray(v, np.float64) for v in (laser_spot, laser_origin, camera_position))
    to_spot = x - spot
    d1 = np.linalg.norm(to_spot, axis=1)
    lit = (to_spot @ np.asarray(laser_normal, np.float64)) > 0
    fixed = np.linalg.norm(origin - spot) + np.linalg.norm(patch_points - camera, axis=1)  # (B,)
    hits, seen = data_votes(x, d1, lit, patch_points, patch_normals, fixed, C_LIGHT_M_PER_NS, time_ns[0], step,
                            near_signal)
    keep = (seen > 0) & (hits >= need * seen)
    mask = np.zeros(grid.size, bool)
    mask[index[keep]] = True
    return mask.reshape(grid.shape)


def data_support_fine(data: np.ndarray, time_ns: np.ndarray, patch_points: np.ndarray, patch_normals: np.ndarray,
                      grid: VoxelGrid, substeps: int, laser_origin, laser_spot, laser_normal, camera_position,
                      level: float, candidates: np.ndarray | None = None) -> np.ndarray:
    """:func:`data_support` on a grid with ``substeps`` depth steps per voxel edge, in two passes: the
    cubic voxels first, then the depth steps inside the surviving cubic voxels only. The cubic pass
    widens the tolerance by the path between the cubic centre and its farthest depth step (about
    ``edge - dz`` over both legs, plus a bin), so a cubic voxel survives when any of its depth steps
    would."""
    time_step = float(time_ns[1] - time_ns[0]) if len(time_ns) > 1 else 1.0
    geometry = (laser_origin, laser_spot, laser_normal, camera_position)
    fine_candidates = None if candidates is None else np.asarray(candidates, bool)
    if substeps > 1:
        nz, ny, nx = grid.shape
        dz = grid.voxel_size[2]
        cubic = VoxelGrid((grid.origin[0], grid.origin[1], grid.origin[2] + 0.5 * (substeps - 1) * dz),
                          (grid.voxel_size[0], grid.voxel_size[1], substeps * dz), (nz // substeps, ny, nx))
        coarse_candidates = (None if fine_candidates is None
                             else fine_candidates.reshape(nz // substeps, substeps, ny, nx).any(axis=1))
        widening = int(math.ceil((substeps - 1) * dz / (C_LIGHT_M_PER_NS * time_step) - 1e-9)) + 1
        coarse = data_support(data, time_ns, patch_points, patch_normals, cubic, *geometry, level,
                              tolerance_bins(dz, time_step) + widening, candidates=coarse_candidates)
        widened = np.repeat(coarse, substeps, axis=0)
        fine_candidates = widened if fine_candidates is None else widened & fine_candidates
    return data_support(data, time_ns, patch_points, patch_normals, grid, *geometry, level,
                        tolerance_bins(grid.voxel_size[2], time_step), candidates=fine_candidates)
