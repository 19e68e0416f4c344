"""Transient rendering of continuous surfaces, and the PMD measurements it implies.

For every (pixel ``n``, surface sample ``s``) pair the exact path time (paper Eq. 9)

    tau = (|l0 - l| + |l - x_s| + |x_s - w_n| + |w_n - c|) / c_light

and the photo-electrons ``e = K rho_s dA_s G4 cos^4(alpha_n)`` (see
:mod:`nlospipe.forward.radiometry`) are deposited into a *fine* time grid
(``oversample`` sub-bins per rig bin) by linear interpolation between the two nearest
sub-bin centres. From the fine transient

* the rig-resolution transient is the sum of each bin's sub-bins (electrons per bin), and
* the mean PMD difference signal is ``D_m = sum_j c_m(t_j) e_j`` with the *continuous*
  correlation ``c_m`` sampled at the sub-bin centres (not the binned matrix the
  reconstruction uses), so the discretisation of ``h = C i`` is a real model error.

Only the one-bounce path ``l0 -> l -> x -> w -> c`` is simulated; occlusion between
hidden surfaces and inter-reflections are not (the paper's model makes the same
assumption, see ``docs/simulator.md``).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.scenes.surfaces import SurfaceSamples

PAIRS_PER_CHUNK = 1 << 22


@dataclass(frozen=True)
class RenderGeometry:
    """Wall samples (``wall_points``, ``wall_normals`` (N, 3)), per-pixel gain (N,), and the laser and camera
    (metres)."""

    wall_points: np.ndarray
    wall_normals: np.ndarray
    pixel_gain: np.ndarray
    laser_origin: np.ndarray
    laser_spot: np.ndarray
    laser_normal: np.ndarray
    camera_position: np.ndarray


@dataclass(frozen=True)
class FineBins:
    """Sub-bins: ``oversample`` per rig bin of width ``step_ns`` centred at ``start_ns + k step_ns``."""

    start_ns: float
    step_ns: float
    count: int
    oversample: int

    @property
    def fine_step_ns(self) -> float:
        return self.step_ns / self.oversample

    @property
    def fine_count(self) -> int:
        return self.count * self.oversample

    def fine_centres_ns(self) -> np.ndarray:
        j = np.arange(self.fine_count)
        return self.start_ns - 0.5 * self.step_ns + (j + 0.5) * self.fine_step_ns


def _deposit(times_ns: np.ndarray, weights: np.ndarray, rows: np.ndarray, n_rows: int, bins: FineBins) -> np.ndarray:
    """Linear-interpolation splat of ``weights`` at ``times_ns`` into an (n_rows, fine_count) grid."""
    first_centre = bins.start_ns - 0.5 * bins.step_ns + 0.5 * bins.fine_step_ns
    position = (times_ns - first_centre) / bins.fine_step_ns
    lower = np.floor(position)
    frac = position - lower
    lower = lower.astype(np.int64)
    count = bins.fine_count
    out = np.zeros(n_rows * count)
    for index, w in ((lower, weights * (1.0 - frac)), (lower + 1, weights * frac)):
        keep = (index >= 0) & (index < count)
        out += np.bincount(rows[keep] * count + index[keep], w[keep], n_rows * count)
    return out.reshape(n_rows, count)


def _pixel_chunk(geom: RenderGeometry, samples: SurfaceSamples, p0: int, p1: int, bins: FineBins,
                 light_term: np.ndarray, to_spot_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fine transient (p1 - p0, fine_count) of pixels p0..p1 (electrons per frame per sub-bin) and each
    pixel's total."""
    w = geom.wall_points[p0:p1]
    nw = geom.wall_normals[p0:p1]
    x = samples.points
    offset = w[:, None, :] - x[None, :, :]                         # x -> w, (P, S, 3)
    dist = np.sqrt(np.einsum("psk,psk->ps", offset, offset))
    cos_out = np.einsum("psk,sk->ps", offset, samples.normals) / dist
    cos_w = -np.einsum("psk,pk->ps", offset, nw) / dist
    weight = light_term[None, :] * np.maximum(cos_out, 0.0) * np.maximum(cos_w, 0.0) / dist**2
    weight *= geom.pixel_gain[p0:p1, None]
    camera_m = np.linalg.norm(w - geom.camera_position, axis=1)
    fixed_m = float(np.linalg.norm(geom.laser_origin - geom.laser_spot))
    times = (fixed_m + to_spot_m[None, :] + dist + camera_m[:, None]) / C_LIGHT_M_PER_NS
    rows = np.broadcast_to(np.arange(p1 - p0)[:, None], dist.shape)
    live = weight > 0
    return _deposit(times[live], weight[live], rows[live], p1 - p0, bins), weight.sum(axis=1)


def render(geom: RenderGeometry, samples: SurfaceSamples, signal_constant: float, bins: FineBins,
           correlation_fine: np.ndarray | None = None, progress=None, workers: int | None = None):
    """Render the transient and (optionally) the mean PMD difference signal of every pixel.

    Parameters
    ----------
    signal_constant
        ``K`` of :mod:`nlospipe.forward.radiometry`, electrons m^2 per frame.
    correlation_fine
        ``c_m(t_j)`` at the fine sub-bin centres, shape (M, fine_count), or None.
    progress
        Optional callable ``progress(pixels_done)``.

    Returns
    -------
    transient : (N, count) float64, electrons per frame per rig bin
    difference : (N, M) float64 electrons per frame, or None
    total : (N,) float64, all signal electrons per frame (including any outside the window)
    """
    n = geom.wall_points.shape[0]
    s = samples.count
    transient = np.zeros((n, bins.count))
    difference = None if correlation_fine is None else np.zeros((n, correlation_fine.shape[0]))
    total = np.zeros(n)
    if s == 0:
        return transient, difference, total
    to_spot = samples.points - geom.laser_spot
    to_spot_m = np.linalg.norm(to_spot, axis=1)
    cos_l = np.maximum(to_spot @ geom.laser_normal / to_spot_m, 0.0)
    cos_in = np.maximum(-np.einsum("sk,sk->s", to_spot, samples.normals) / to_spot_m, 0.0)
    light_term = signal_constant * samples.albedo * samples.area_m2 * cos_l * cos_in / to_spot_m**2
    pixels_per_chunk = max(1, PAIRS_PER_CHUNK // s)
    chunks = [(p0, min(n, p0 + pixels_per_chunk)) for p0 in range(0, n, pixels_per_chunk)]

    def run(chunk):
        p0, p1 = chunk
        fine, total[p0:p1] = _pixel_chunk(geom, samples, p0, p1, bins, light_term, to_spot_m)
        transient[p0:p1] = fine.reshape(p1 - p0, bins.count, bins.oversample).sum(axis=2)
        if difference is not None:
            difference[p0:p1] = fine @ correlation_fine.T
        return p1 - p0

    workers = workers or min(2, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for done in pool.map(run, chunks):
            if progress is not None:
                progress(done)
    return transient, difference, total
