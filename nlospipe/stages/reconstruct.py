"""``reconstruct``: recover the hidden volume ``v`` from a transient store (``||P v - i||``) or a
capture plus a calibration store (``||C P v - h||``) with the paper's ADMM + IRL1 solver.

Layers: :func:`load_problem` turns stores into arrays and a forward model,
:func:`solve` runs the solver (pure arrays), :func:`reconstruct` writes the volume store.
"""

from __future__ import annotations

import resource
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError, StoreError
from nlospipe.grid import VoxelGrid
from nlospipe.progress import QUIET
from nlospipe.rig.config import Rig, rig_from_dict
from nlospipe.rig.geometry import volume_grid
from nlospipe.solvers.admm import ADMMSettings, solve_irl1
from nlospipe.solvers.linop import Compose, Linop
from nlospipe.stages import model
from nlospipe.stores.store import Store, check_output_path, create_store, open_store


@dataclass(frozen=True)
class ReconstructSettings:
    """Model settings: ``voxel_size_m`` (None: the rig's), ``pixel_bin`` (0: auto), ``kernel``
    (``linear`` or ``gaussian`` time kernel), ``operator`` form (``sparse``/``procedural``),
    ``max_memory_gb`` for the sparse matrix; ``whiten`` the relative regularisation ``r`` of the
    whitened joint data term (0: plain ``||C P v - h||``), see :func:`whitening`; ``crop_time``
    drops the time bins no path reaches and ``prune`` the voxels whose strongest geometry weight
    is below that fraction of the grid's strongest (:func:`nlospipe.stages.model.support`);
    ``time_blur_fwhm_ns`` (transient input only) models the time resolution of a pre-factored
    transient as a Gaussian blur along time applied after P (:func:`time_blur_matrix`); None:
    the rig's laser pulse width for a transient recovered by ``prefactor``, 0 for an exact one."""

    voxel_size_m: float | None = None
    pixel_bin: int = 0
    kernel: str = "linear"
    operator: str = "sparse"
    max_memory_gb: float = 8.0
    whiten: float = 3e-2
    crop_time: bool = False
    time_blur_fwhm_ns: float | None = None
    prune: float = 1e-3


class CorrelationLinop(Linop):
    """``C`` applied to every patch's transient: (B, T) -> (B, M), ``h_b = C i_b``."""

    def __init__(self, correlation: np.ndarray, patches: int):
        m, t = correlation.shape
        super().__init__((patches, m), (patches, t), np.float32)
        self.c = np.ascontiguousarray(correlation, np.float32)
        self.ct = np.ascontiguousarray(self.c.T)

    def _forward(self, x):
        return x @ self.ct

    def _adjoint(self, y):
        return y @ self.c


def time_blur_matrix(time_ns: np.ndarray, fwhm_ns: float) -> np.ndarray:
    """``G`` (T, T) with ``G[k, j]`` the share of bin ``j``'s content that a Gaussian blur of full width
    at half maximum ``fwhm_ns`` moves into bin ``k`` (columns sum to 1, truncated at 4 sigma).

    A recovered transient resolves time only to about the laser pulse (the i-step cannot undo the
    correlation's limited bandwidth); P with the linear kernel assumes sharp arrivals. Applying
    ``G`` after P, ``i ~ G P v``, matches the two at the cost of one (B, T) x (T, T) product,
    instead of a Gaussian kernel inside P with about ten times the non-zeros.
    """
    t = np.asarray(time_ns, np.float64)
    sigma = fwhm_ns / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    offset = t[:, None] - t[None, :]
    g = np.where(np.abs(offset) <= 4 * sigma, np.exp(-0.5 * (offset / sigma) ** 2), 0.0)
    return g / g.sum(axis=0, keepdims=True)


def whitening(correlation: np.ndarray, relative: float) -> tuple[np.ndarray, np.ndarray]:
    """The whitened correlation ``W C`` and the map ``W`` for ``min ||W (C P v - h)||^2``.

    With ``C = U S V^T`` and ``delta = (r s_max)^2``, ``W = (S^2 + delta)^(-1/2) U^T`` gives
    ``W C = S (S^2 + delta)^(-1/2) V^T``: singular values ``s / sqrt(s^2 + delta)``, close to 1
    above ``r s_max`` and falling off below it. The measured C has condition number ~6e4; the
    plain joint term leaves CG and ADMM crawling along its small singular directions, the
    whitened one is as well conditioned as the pre-factored ``||P v - i||`` on C's row space
    while still fitting the raw measurements (a Tikhonov-regularised pre-conditioner, not a
    separate i-step). Returns ``(W C, W)`` of shapes (r, T) and (r, M), r = rank of C.
    """
    u, s, vt = np.linalg.svd(np.asarray(correlation, np.float64), full_matrices=False)
    keep = s > s[0] * 1e-12
    u, s, vt = u[:, keep], s[keep], vt[keep]
    w = 1.0 / np.sqrt(s**2 + (relative * s[0]) ** 2)
    return (s * w)[:, None] * vt, w[:, None] * u.T


@dataclass
class Problem:
    """Everything the solver needs: operator ``A`` (volume -> data), ``data``, and where it came from."""

    rig: Rig
    grid: VoxelGrid
    data_op: Linop
    data: np.ndarray
    patches: model.WallPatches
    inputs: list[Store]
    info: dict
    column_norms: np.ndarray


def rig_of(store: Store) -> Rig:
    if not store.rig:
        raise StoreError(f"store {str(store.path)!r} records no rig")
    return rig_from_dict(store.rig)


def _check_same_rig(a: Store, b: Store) -> None:
    """The capture and the calibration must come from the same rig geometry and PMD settings."""
    for section in ("camera", "laser", "wall", "pmd"):
        if (a.rig or {}).get(section) != (b.rig or {}).get(section):
            raise NlosError(f"mismatched rig: the [{section}] settings of {str(a.path)!r} and {str(b.path)!r} differ; "
                            f"calibrate on the rig the capture was taken with")


def load_problem(input_path: str | Path, calibration_path: str | Path | None, settings: ReconstructSettings,
                 progress=QUIET) -> Problem:
    """Open the input store(s), bin pixels into wall patches and set up ``P`` (or ``C P``)."""
    source = open_store(input_path, ("transient", "capture"))
    rig = rig_of(source)
    grid = volume_grid(rig, settings.voxel_size_m)
    inputs = [source]
    pixel_bin = settings.pixel_bin or model.auto_bin(rig, grid.voxel_size[0])
    info = {"input_kind": source.kind, "pixel_bin": pixel_bin}
    if source.kind == "transient":
        if calibration_path is not None:
            raise NlosError("a transient store is already pre-factored; do not pass --calibration with it")
        pixel_index = source.array("pixel_index").astype(np.int64)
        points, normals = source.array("wall_points"), source.array("wall_normals")
        values = source.array("transient").astype(np.float64)
        if source.has("masked"):  # pixels prefactor could not recover: leave them out of their patch
            values[source.array("masked").astype(bool)] = np.nan
        time_ns = source.array("time_ns")
        correlation = None
    else:
        if calibration_path is None:
            raise NlosError(f"{str(input_path)!r} is a capture store: pass --calibration CALIB.zarr "
                            f"(from 'nlospipe calibrate' or 'nlospipe simulate correlation'), or pre-factor it first")
        calibration = open_store(calibration_path, "calibration")
        _check_same_rig(source, calibration)
        inputs.append(calibration)
        freqs, cal_freqs = source.array("frequencies_mhz"), calibration.array("frequencies_mhz")
        if freqs.shape != cal_freqs.shape or not np.allclose(freqs, cal_freqs):
            raise NlosError(f"mismatched frequencies: the capture has {len(freqs)}, the calibration {len(cal_freqs)} "
                            f"(or different values)")
        correlation = calibration.array("correlation").astype(np.float64)
        time_ns = calibration.array("time_ns")
        pixel_index, points, normals = model.valid_pixels(rig)
        valid = source.array("valid")
        if not np.array_equal(valid[pixel_index[:, 0], pixel_index[:, 1]], np.ones(len(pixel_index), bool)):
            keep = valid[pixel_index[:, 0], pixel_index[:, 1]]
            pixel_index, points, normals = pixel_index[keep], points[keep], normals[keep]
        measurements = source.array("measurements")[pixel_index[:, 0], pixel_index[:, 1]]
        saturated = source.array("saturated")[pixel_index[:, 0], pixel_index[:, 1]]
        values = measurements.reshape(len(pixel_index), -1).astype(np.float64)
        bad = saturated.reshape(len(pixel_index), -1).any(axis=1)
        info["saturated_pixels"] = int(bad.sum())
        values[bad] = np.nan
    finite = np.all(np.isfinite(values), axis=1)
    info["masked_pixels"] = int((~finite).sum())
    if not finite.any():
        raise NlosError(f"{str(input_path)!r}: no usable pixel (all saturated or not finite)")
    values = values / model.pixel_gain(rig, pixel_index)[:, None]
    patches = model.wall_patches(rig, pixel_index, points, normals, pixel_bin)
    data, counts = patches.average(np.where(finite[:, None], values, 0.0), finite)
    margin = 3.0 * rig.settings.laser.pulse_fwhm_ns / 2.3548 if settings.kernel == "gaussian" else 0.0
    reach = model.support(rig, patches, grid, time_ns, settings.crop_time, settings.prune, margin)
    info["time_bins"] = [int(reach.bins.start), int(reach.bins.stop)]
    info["pruned_voxels"] = reach.pruned_voxels
    time_ns = np.asarray(time_ns)[reach.bins]
    if correlation is not None:
        correlation = correlation[:, reach.bins]
    else:
        data = data[:, reach.bins]
    geom = model.transport_geometry(rig, patches, grid, time_ns, settings.kernel, reach.active)
    cache = Path(input_path).resolve().parent / "operators" if settings.operator == "sparse" else None
    p_op, op_info = model.build_operator(geom, settings.operator, cache, settings.max_memory_gb, progress)
    info["operator"] = op_info
    # an empty patch (all pixels masked) gets zero weight: zero its data and its rows
    weights = (counts > 0).astype(np.float32)
    data_op: Linop = p_op
    blur = settings.time_blur_fwhm_ns
    if correlation is None and blur is None:
        recovered = source.metadata.get("method", "exact") != "exact"
        blur = rig.settings.laser.pulse_fwhm_ns if recovered else 0.0
    if correlation is None and blur > 0:
        data_op = Compose([CorrelationLinop(time_blur_matrix(time_ns, blur), patches.count), p_op])
        info["time_blur_fwhm_ns"] = blur
    if correlation is not None:
        if settings.whiten > 0:
            correlation, w = whitening(correlation, settings.whiten)
            data = data @ w.T
            info["whitened_rank"] = int(correlation.shape[0])
        data_op = Compose([CorrelationLinop(correlation, patches.count), p_op])
    if not weights.all():
        from nlospipe.solvers.linop import Multiply

        data_op = Compose([Multiply(data_op.oshape, weights[:, None] * np.ones(data_op.oshape, np.float32)), data_op])
        data = data * weights[:, None]
    return Problem(rig, grid, data_op, data.astype(np.float32), patches, inputs, info, model.column_norms(p_op))


def reconstruct(input_path: str | Path, output: str | Path, calibration_path: str | Path | None = None,
                settings: ReconstructSettings = ReconstructSettings(), solver: ADMMSettings = ADMMSettings(),
                overwrite: bool = False, progress=QUIET) -> Path:
    """Reconstruct a volume store from a transient store, or a capture plus a calibration store."""
    output = check_output_path(output, overwrite)
    t0 = time.perf_counter()
    problem = load_problem(input_path, calibration_path, settings, progress)
    t_model = time.perf_counter() - t0
    total = solver.irl1_rounds * solver.max_iter
    with progress.task("ADMM + IRL1", total=total) as advance:
        def show(record):
            advance(1, status=f"round {record.round + 1} it {record.iteration} obj {record.objective:.4g} "
                              f"r {record.primal_residual:.2e} s {record.dual_residual:.2e}")

        result = solve_irl1(problem.data_op, problem.data, solver, callback=show, column_norms=problem.column_norms)
    t_solve = time.perf_counter() - t0 - t_model
    history = result.history
    metadata = {
        "grid": problem.grid.to_dict(),
        "model": problem.info,
        "converged_rounds": result.converged_rounds,
        "iterations": len(history),
        "seconds_model": t_model,
        "seconds_solve": t_solve,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "operator_norm": result.operator_norm,
        "data_scale": result.data_scale,
    }
    if not all(result.converged_rounds):
        progress.note("note: ADMM reached --max-iter before its residual tolerances in round(s) "
                      f"{[i + 1 for i, c in enumerate(result.converged_rounds) if not c]}")
    with create_store(output, "volume", rig=problem.rig.to_dict(),
                      settings={"model": asdict(settings), "solver": asdict(solver)},
                      inputs=problem.inputs, metadata=metadata, overwrite=overwrite) as out:
        out.put("volume", result.volume)
        out.put("objective", np.array([h.objective for h in history]))
        out.put("primal_residual", np.array([h.primal_residual for h in history]))
        out.put("dual_residual", np.array([h.dual_residual for h in history]))
        out.put("seconds", np.array([h.seconds for h in history]))
    return output
