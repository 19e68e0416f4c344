"""The reconstruction problem: recover the hidden volume ``v`` from a transient store
(``||L (A P v - i)||``, :func:`transient_time_model`) or a capture plus a calibration store
(``||W (C P v - h)||``, :func:`whitening`) with the paper's ADMM + IRL1 solver or NNLS.

:class:`ReconstructSettings` are the model's settings; :func:`load_problem` turns stores into
arrays and a forward model (a :class:`Problem`), :func:`coarse_to_fine` runs the optional coarse
stage, :func:`solve_problem` the solver (pure arrays) and the orientation pass. The stage that
writes the volume store is :func:`nlospipe.stages.reconstruct.reconstruct`; the benchmarks call the
functions here directly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from nlospipe import strict
from nlospipe.errors import NlosError, SettingsError, StoreError
from nlospipe.forward.assembly import EARLY_REFUSAL_FACTOR, column_norms, early_operator_gb, support, transport_geometry
from nlospipe.forward.operator import KERNELS, TransportGeometry
from nlospipe.forward.pmd import measurement_operator
from nlospipe.forward.wall_patches import (
    WallPatches,
    auto_bin,
    pixel_gain,
    wall_patches,
)
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid
from nlospipe.progress import QUIET
from nlospipe.reconstruction import data_support, noise_weights, operator_cache, orientation, refine
from nlospipe.reconstruction.inputs import capture_geometry, read_capture_inputs, signal_warning
from nlospipe.reconstruction.operator_cache import build_operator
from nlospipe.reconstruction.refine import Refinement
from nlospipe.reconstruction.surface import DEFAULT_RELATIVE, detection_threshold
from nlospipe.rig.config import Rig, rig_from_dict
from nlospipe.rig.geometry import MAX_DEPTH_SUBSTEPS, auto_depth_substeps, laser_spot_normal, volume_grid
from nlospipe.solvers.admm import ADMMSettings, solve_irl1
from nlospipe.solvers.linop import Compose, Linop, Multiply
from nlospipe.solvers.nnls import NNLSSettings, solve_nnls
from nlospipe.stores.store import Store, open_store

TIME_MODELS = ("auto", "weighted", "response", "blur", "none")
SOLVERS = ("auto", "admm", "nnls")
OPERATORS = ("sparse", "procedural")
DATA_SUPPORT_MODES = ("auto", "on", "off")


@dataclass(frozen=True)
class ReconstructSettings:
    """Model settings: ``voxel_size_m`` (None: the rig's), ``pixel_bin`` (0: auto), ``kernel``
    (``linear`` or ``gaussian`` time kernel), ``operator`` form (``sparse``/``procedural``),
    ``max_memory_gb`` for the sparse matrix; ``whiten`` the relative regularisation ``r`` of the
    whitened joint data term (0: plain ``||C P v - h||``), see :func:`whitening`; ``crop_time``
    drops the time bins no path reaches and ``prune`` the voxels whose strongest geometry weight
    is below that fraction of the strongest in their depth layer (:func:`nlospipe.forward.assembly.support`);
    ``time_model`` (transient input only) says how the time resolution of a pre-factored transient
    is modelled after P (:func:`transient_time_model`): ``auto``, ``weighted`` (``response`` in
    the metric of the transient's noise covariance), ``response`` (the i-step's measured time
    response ``A`` stored by ``prefactor``, ``i ~ A P v``), ``blur`` (a Gaussian of
    FWHM ``time_blur_fwhm_ns``, :func:`time_blur_matrix`; None: the rig's laser pulse width) or
    ``none`` (``i ~ P v``); ``coarse_factor`` N > 1 first solves at N times the voxel edge and then
    models only the fine voxels near the coarse surface (:func:`coarse_to_fine`); 1: off; 0: auto
    (2 for voxel edges up to 2.5 cm, else off: :func:`nlospipe.reconstruction.refine.auto_coarse_factor`);
    ``depth_substeps`` N splits each voxel's depth into N steps (columns unchanged); 0: auto, one
    step per time-resolution step of path (:func:`nlospipe.rig.geometry.auto_depth_substeps`; 1 on PMD rigs);
    ``solver``: ``admm`` (the paper's ADMM + IRL1 with its priors, :mod:`nlospipe.solvers.admm`),
    ``nnls`` (non-negative least squares, :mod:`nlospipe.solvers.nnls`) or ``auto``: nnls where the
    depth is sampled finer than the voxel edge (time-resolved data such as imported renders), admm
    otherwise (:func:`choose_solver`; docs/reconstruct.md says which measurements chose it);
    ``data_support`` models only the voxels whose arrivals the transient holds signal for
    (:mod:`nlospipe.reconstruction.data_support`): ``on``, ``off`` or ``auto`` (on for transient input
    with depth substeps above 1); ``noise_model`` weighs the transient's samples by their noise
    (:mod:`nlospipe.reconstruction.noise_weights`): ``poisson`` (variance proportional to the signal, as for
    photon or path counts), ``uniform``, or ``auto`` (poisson for time-resolved transients: time
    model ``none`` and depth substeps above 1; uniform otherwise); ``orientation`` re-solves once with
    every voxel a facet tilted like the surface the first solve found
    (:mod:`nlospipe.reconstruction.orientation`): ``on``, ``off`` or ``auto`` (on where NNLS fits a
    time-resolved transient with the sparse linear-kernel operator); ``dome`` lets that pass (with
    NNLS) also solve on the slopes of a convex dome over each object
    (:func:`nlospipe.reconstruction.orientation.dome_slopes`) and keep that volume where its
    residual is clearly the lower (:func:`solve_problem`)."""

    voxel_size_m: float | None = strict.field_spec(None, unit="m", lo=0.001, hi=1.0, doc="voxel edge (None: the rig's)")
    pixel_bin: int = strict.field_spec(0, lo=0, hint="0: auto", doc="N x N pixels binned into one wall patch (0: auto)")
    kernel: str = strict.field_spec("linear", choices=KERNELS, doc="time kernel of P")
    operator: str = strict.field_spec("sparse", choices=OPERATORS, doc="form of P: cached CSR matrix or matrix-free")
    max_memory_gb: float = strict.field_spec(8.0, unit="GB", lo=0.0, lo_open=True, doc="largest sparse P to build")
    whiten: float = strict.field_spec(3e-2, lo=0.0, doc="relative regularisation of the whitened C (0: off)")
    crop_time: bool = strict.field_spec(False, doc="drop the time bins no path reaches")
    time_blur_fwhm_ns: float | None = strict.field_spec(None, unit="ns", lo=0.0,
                                                        doc="FWHM of the time blur after P (None: the laser pulse)")
    prune: float = strict.field_spec(1e-3, lo=0.0, hi=1.0, hi_open=True,
                                     doc="drop voxels below this fraction of their depth layer's strongest weight")
    time_model: str = strict.field_spec("auto", choices=TIME_MODELS, doc="time model of a transient after P")
    coarse_factor: int = strict.field_spec(0, lo=0, hi=8, hint="0: auto, 1: off",
                                           doc="coarse-to-fine factor (0: auto, 1: off)")
    depth_substeps: int = strict.field_spec(0, lo=0, hi=MAX_DEPTH_SUBSTEPS, hint="0: auto",
                                            doc="depth steps per voxel edge (0: auto)")
    solver: str = strict.field_spec("auto", choices=SOLVERS, doc="solver of the volume")
    data_support: str = strict.field_spec("auto", choices=DATA_SUPPORT_MODES, doc="model only the voxels the data see")
    noise_model: str = strict.field_spec("auto", choices=noise_weights.NOISE_MODELS,
                                         doc="weights of the transient's samples")
    orientation: str = strict.field_spec("auto", choices=orientation.ORIENTATION_MODES, doc="the pass on tilted facets")
    dome: bool = strict.field_spec(True, doc="in the orientation pass, also try a convex dome's slopes over each "
                                             "object and keep them where they fit the data better")
    cache_dir: str | None = strict.field_spec(None, doc="folder of the operator cache (None: the default)")

    def __post_init__(self):
        strict.check_fields(self)
        obstacles = orientation.orientation_obstacles(self.kernel, self.operator, self.coarse_factor > 1)
        if self.orientation == "on" and obstacles:  # refused before any work; the data term is known only later
            raise SettingsError(f"--orientation on: {orientation.ORIENTATION_NEEDS}; here: {', '.join(obstacles)}")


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
    inside = np.abs(offset) <= 4 * sigma  # the Gaussian there only: a tiny FWHM would overflow outside
    g = np.zeros_like(offset)
    g[inside] = np.exp(-0.5 * (offset[inside] / sigma) ** 2)
    return g / g.sum(axis=0, keepdims=True)


def prior_level(whiten: float, scale: float) -> float:
    """``delta = (whiten scale)^2``, the prior level of the whitened data terms (:func:`whitening`,
    :func:`transient_metric`); refused, naming ``--whiten``, where it under- or overflows."""
    level = float(whiten) * float(scale)
    delta = level * level  # (not level ** 2: Python's power raises on overflow, the product gives inf)
    if not (math.isfinite(delta) and delta > 0):
        raise SettingsError(f"--whiten {whiten:g}: its prior level ({whiten:g} x the correlation matrix's norm, "
                            f"squared) is {delta:g} in floating point; choose a value near the default "
                            f"{ReconstructSettings().whiten:g}")
    return delta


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
    w = 1.0 / np.sqrt(s**2 + prior_level(relative, s[0]))
    return (s * w)[:, None] * vt, w[:, None] * u.T


@dataclass(frozen=True)
class TimeModel:
    """A transient's time model: ``i_fit ~ after_p (P v)`` against ``i_fit = on_data i``.

    ``after_p`` (R, T_kept) is applied to P's output (None: identity); ``on_data`` (R, T) maps
    the store's transient to the fitted data (None: keep the kept bins ``i[:, bins]``);
    ``blur_fwhm_ns`` the width ``blur`` used (ns), None for the other models.
    """

    name: str
    after_p: np.ndarray | None = None
    on_data: np.ndarray | None = None
    blur_fwhm_ns: float | None = None


def transient_time_model(source: Store, settings: ReconstructSettings, rig: Rig, time_ns: np.ndarray,
                         bins: slice) -> TimeModel:
    r"""How a transient store's time resolution (and noise) enter the model.

    ``auto`` picks, in order: ``blur`` when ``time_blur_fwhm_ns`` is given; ``weighted`` when the
    store holds the i-step's time response and noise gain (``prefactor`` with a linear method)
    and ``whiten > 0``; ``response`` when it holds the response only (heide2013); ``blur`` at the
    rig's pulse width for other recovered transients; ``none`` for exact ones.

    ``weighted`` fits ``L (A P v - i)`` with ``L^T L = (N + A A^T / delta)^+``: ``N = R R^T`` the
    transient's noise covariance per unit white measurement noise and ``A A^T / delta`` a prior
    covariance ``I / delta`` on the true transient, ``delta = (whiten s_1)^2`` with ``s_1`` the
    largest singular value of C (store metadata ``correlation_norm``). For Tikhonov,
    ``R = V diag(s / (s^2 + lambda^2)) U^T`` and ``A = R C``, the eigenvalues of ``L A`` come out
    as ``sqrt(delta) s / sqrt(s^2 + delta)``: the same data term as the whitened joint
    ``||W (C P v - h)||`` up to one constant factor (docs/reconstruct.md), whatever ``lambda`` was.
    ``time_ns`` are the kept bins, ``bins`` the slice of the store's bins they are.
    """
    name = settings.time_model
    recovered = source.metadata.get("method", "exact") != "exact"
    if name == "auto":
        if settings.time_blur_fwhm_ns is not None:
            name = "blur"
        elif source.has("resolution") and source.has("noise_gain") and settings.whiten > 0:
            name = "weighted"
        elif source.has("resolution"):
            name = "response"
        else:
            name = "blur" if recovered else "none"
    if name in ("response", "weighted"):
        if not source.has("resolution"):
            raise NlosError(f"{str(source.path)!r} holds no time response (array 'resolution'); pre-factor it again "
                            f"with this version of nlospipe, or use --time-model blur")
        response = source.array("resolution")
        if name == "response":
            return TimeModel(name, response[bins, bins])
        if not source.has("noise_gain") or "correlation_norm" not in source.metadata:
            raise NlosError(f"{str(source.path)!r} holds no noise gain (its i-step, "
                            f"{source.metadata.get('method')!r}, is not linear); use --time-model response")
        if settings.whiten <= 0:
            raise SettingsError("--time-model weighted needs --whiten > 0 (its prior level)")
        metric = transient_metric(source.array("noise_gain"), response,
                                  prior_level(settings.whiten, float(source.metadata["correlation_norm"])))
        return TimeModel(name, metric @ response[:, bins], metric)
    if name == "blur":
        fwhm = settings.time_blur_fwhm_ns
        fwhm = rig.settings.laser.pulse_fwhm_ns if fwhm is None else fwhm
        return TimeModel(name, time_blur_matrix(time_ns, fwhm) if fwhm > 0 else None, blur_fwhm_ns=fwhm)
    return TimeModel(name)


def transient_metric(noise_gain: np.ndarray, response: np.ndarray, delta: float) -> np.ndarray:
    """``L`` (r, T) with ``L^T L = (N + A A^T / delta)^+`` (:func:`transient_time_model`), r its rank.

    Through the eigendecomposition ``Q diag(mu) Q^T`` of the symmetric ``N + A A^T / delta``:
    ``L = diag(mu^(-1/2)) Q^T`` over the eigenvalues above ``1e-12`` of the largest (the rest
    are directions neither the data nor the prior reach).
    """
    cov = np.asarray(noise_gain, np.float64) + (response @ response.T) / delta
    cov = 0.5 * (cov + cov.T)
    mu, q = np.linalg.eigh(cov)
    keep = mu > mu.max() * 1e-12
    return (q[:, keep] / np.sqrt(mu[keep])).T


def time_resolution_ns(rig: Rig, time_ns: np.ndarray) -> float:
    """The data's time resolution (ns): the larger of the bin width and the rig's laser pulse FWHM."""
    return max(float(np.median(np.diff(np.asarray(time_ns, float)))), rig.settings.laser.pulse_fwhm_ns)


def resolve_depth_substeps(settings: ReconstructSettings, rig: Rig, edge_m: float, time_ns: np.ndarray) -> int:
    """``settings.depth_substeps``, or for 0 (auto) :func:`nlospipe.rig.geometry.auto_depth_substeps` at
    the data's :func:`time_resolution_ns`."""
    return settings.depth_substeps or auto_depth_substeps(edge_m, time_resolution_ns(rig, time_ns))


def choose_solver(name: str, depth_substeps: int) -> str:
    """The solver ``auto`` stands for: ``nnls`` when the grid samples depth finer than its voxel edge
    (``depth_substeps > 1``), else ``admm``. On the independent renders (fine depth) the plain
    non-negative fit found more of the objects with fewer phantom columns than ADMM with the
    paper's priors on the same grid; on PMD rigs (cubic voxels) ADMM is the measured default."""
    if name != "auto":
        return name
    return "nnls" if depth_substeps > 1 else "admm"


@dataclass
class Problem:
    """Everything the solver needs: operator ``A`` (volume -> data), ``data``, and where it came from."""

    rig: Rig
    grid: VoxelGrid
    data_op: Linop
    data: np.ndarray
    patches: WallPatches
    inputs: list[Store]
    info: dict
    column_norms: np.ndarray
    geometry: TransportGeometry | None = None
    """P's geometry (wall patches, grid, bins, active voxels)."""
    row_weights: np.ndarray | None = None
    """The noise weights (patches, bins) in the data term, None for uniform."""
    data_weights: np.ndarray | None = None
    """All row weights of the data term (noise weights times 0 for empty patches), None for none."""
    weighted_transport: bool = False
    """Whether the data term is ``diag(data_weights) P`` (``P`` itself without weights): transient
    input with time model ``none``, where the orientation pass can swap ``P``."""


def exposure_scale(store: Store, rig: Rig) -> float:
    """The input's exposure per frame over the rig's ``sensor.integration_time_ms``: a capture on the
    hardware (or ``--device sim``) records the shutter it used as ``metadata.integration_time_ms``,
    which the unit caps at 1.92 ms against the rig files' 10 ms; P assumes the rig's. 1 when the
    store records none (simulated or imported data)."""
    recorded = store.metadata.get("integration_time_ms")
    if not isinstance(recorded, (int, float)) or not recorded > 0:
        return 1.0
    return float(recorded) / rig.settings.sensor.integration_time_ms


POOR_FIT_RESIDUAL = 0.95
"""Above this relative data residual the volume explains under 10 % of the data's energy, and
``reconstruct`` warns. The validation renders end at 0.04-0.15 with the default; the paper rig's
10-frame PMD capture (the demo), where noise dominates, at 0.81."""

NEGATIVE_RELATIVE = 1e-3
"""An imported sample below ``-NEGATIVE_RELATIVE`` times the peak counts as negative."""

NEGATIVE_SHARE = 1e-3
"""Above this share of negative samples an imported transient is warned about."""

MAX_NONFINITE_SHARE = 0.5
"""A transient's pixel with more than this share of NaN or infinite samples is left out whole; below
it only those samples are (at zero weight)."""


def resolve_pixel_bin(settings: ReconstructSettings, source: Store, rig: Rig, edge_m: float, wall) -> int:
    """The wall binning: ``settings.pixel_bin`` when given; else 1 for an imported list of points
    (``h_format`` T_Si: consecutive points need not be neighbours on the wall); else the largest
    patch at most one voxel wide (:func:`nlospipe.forward.wall_patches.auto_bin`)."""
    if settings.pixel_bin:
        return settings.pixel_bin
    if source.metadata.get("h_format") == "T_Si":
        return 1
    return auto_bin(rig, edge_m, wall)


def rig_of(store: Store) -> Rig:
    if not store.rig:
        raise StoreError(f"store {str(store.path)!r} records no rig")
    return rig_from_dict(store.rig)


def load_problem(input_path: str | Path, calibration_path: str | Path | None, settings: ReconstructSettings,
                 progress=QUIET, active: np.ndarray | None = None) -> Problem:
    """Open the input store(s), bin pixels into wall patches and set up ``P`` (or ``C P``).

    ``active`` (the grid's shape, bool), when given, restricts ``P`` to those voxels (intersected
    with the pruning support); such a data-dependent ``P`` (coarse-to-fine, :func:`coarse_to_fine`)
    is not cached."""
    source = open_store(input_path, ("transient", "capture"))
    rig = rig_of(source)
    edge = settings.voxel_size_m or rig.settings.volume.voxel_size_m
    inputs = [source]
    paired = None  # a capture with its calibration: checked and read in one place
    if source.kind == "capture":
        if calibration_path is None:
            raise NlosError(f"{str(input_path)!r} is a capture store: pass --calibration CALIB.zarr "
                            f"(from 'nlospipe calibrate' or 'nlospipe simulate correlation'), or pre-factor it first")
        calibration = open_store(calibration_path, "calibration")
        paired = read_capture_inputs(source, calibration)
        inputs.append(calibration)
    pixel_bin = resolve_pixel_bin(settings, source, rig, edge, None if paired is None else paired.wall)
    info = {"input_kind": source.kind, "pixel_bin": pixel_bin}
    if paired is not None:
        info["geometry"] = paired.geometry_source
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
        if not np.any(np.nan_to_num(values)):
            progress.note(f"warning: the transient {str(input_path)!r} is all zero: there is no signal to reconstruct")
        elif not source.metadata.get("calibrated_units", True):  # an import: a histogram of light, >= 0
            finite_values = values[np.isfinite(values)]
            peak = float(np.abs(finite_values).max()) if finite_values.size else 0.0
            negative = finite_values < -NEGATIVE_RELATIVE * peak
            if finite_values.size and not np.any(finite_values > 0):
                raise NlosError(f"the transient {str(input_path)!r} has no positive sample (down to "
                                f"{finite_values.min():.3g}): light is never negative, so its sign looks flipped; "
                                f"check how the file was made")
            if negative.mean() > NEGATIVE_SHARE:
                progress.note(f"warning: {100 * negative.mean():.2g} % of the samples of {str(input_path)!r} are "
                              f"negative (down to {finite_values.min() / peak:.2g} of the peak); a transient of "
                              f"light is not, so the fit will be poor: check the input (a background taken off "
                              f"twice?)")
    else:
        correlation, time_ns = paired.correlation, paired.time_ns
        pixel_index, points, normals = paired.pixel_index, paired.wall_points, paired.wall_normals
        values = paired.measurements.copy()
        bad = paired.saturated
        info["saturated_pixels"] = int(bad.sum())
        if bad.all():
            raise NlosError(f"every pixel of the capture {str(input_path)!r} is saturated in some measurement, so "
                            f"none can be used; capture again with a shorter --shutter-us (or several, for HDR)")
        if bad.any():
            progress.note(f"{'warning' if bad.mean() > 0.05 else 'note'}: {int(bad.sum())} of {len(bad)} pixels "
                          f"({100 * bad.mean():.3g} %) are saturated in some measurement and are left out")
        values[bad] = np.nan
        warning = signal_warning(values, paired.variance, paired.frames, f"the capture {str(input_path)!r}")
        if warning:
            progress.note(warning)
    substeps = resolve_depth_substeps(settings, rig, edge, time_ns)
    grid = volume_grid(rig, edge, substeps)
    info["depth_substeps"] = substeps
    info["time_step_ns"] = float(np.median(np.diff(time_ns)))
    # an exact transient (a histogram of light: a render, an import) may have single bad samples, a
    # background floor and glitches; a recovered one (prefactor) rings in time and is fitted through
    # a transform of its bins, so those rules are for exact transients only
    light = correlation is None and source.metadata.get("method", "exact") == "exact"
    scattered = None  # a transient's non-finite samples in otherwise usable pixels: left out one by one
    if light:
        nonfinite = ~np.isfinite(values)
        usable_pixels = nonfinite.mean(axis=1) <= MAX_NONFINITE_SHARE
        scattered = nonfinite & usable_pixels[:, None]
        if scattered.any():
            values = np.where(scattered, 0.0, values)
            info["nonfinite_samples"] = int(scattered.sum())
            progress.note(f"{int(scattered.sum())} sample(s) of {str(input_path)!r} are NaN or infinite; they are left "
                          f"out of the fit (their pixels' other samples are used)")
    finite = np.all(np.isfinite(values), axis=1)
    info["masked_pixels"] = int((~finite).sum())
    if not finite.any():
        raise NlosError(f"{str(input_path)!r}: no usable pixel (all saturated or not finite)")
    exposure = exposure_scale(source, rig)
    if abs(exposure - 1.0) > 1e-6:
        info["exposure_scale"] = exposure
        progress.note(f"the input was exposed {exposure:.3g} of the rig's integration time "
                      f"({rig.settings.sensor.integration_time_ms:g} ms); its data are scaled to the rig's exposure, "
                      f"so the volume reads in albedo units")
    values = values / (exposure * pixel_gain(rig, pixel_index)[:, None])
    patches = wall_patches(rig, pixel_index, points, normals, pixel_bin)
    data, counts = patches.average(np.where(finite[:, None], values, 0.0), finite)
    # a patch's sample is left out when one of its pixels had no value there (its mean would be biased)
    excluded = None if scattered is None or not scattered.any() else patches.average(scattered, finite)[0] > 0
    margin = 3.0 * rig.settings.laser.pulse_fwhm_ns / 2.3548 if settings.kernel == "gaussian" else 0.0
    # the geometry's support on the cubic voxels (the depth steps of one voxel share its weights to
    # within a fraction of a voxel), repeated over the depth steps; the depth steps reach half a
    # voxel nearer and further than the cubic centres, which lengthens or shortens both the laser
    # and the wall leg by up to that: the time window gets a voxel edge of path more either side
    if substeps > 1:
        margin += edge / C_LIGHT_M_PER_NS
    full_time_ns = np.asarray(time_ns)
    cubic = volume_grid(rig, edge, 1)
    carve = settings.data_support == "on" or (settings.data_support == "auto" and correlation is None
                                              and substeps > 1)
    if settings.operator == "sparse" and not carve and active is None:
        # before the support pass, whose cost is patches x voxels: refuse a hopeless grid at once
        bound = early_operator_gb(patches.count, grid.size, float(np.median(np.diff(time_ns))), settings.kernel,
                                        rig.settings.laser.pulse_fwhm_ns)
        if bound > EARLY_REFUSAL_FACTOR * settings.max_memory_gb:
            raise NlosError(f"the sparse operator would need up to {bound:.1f} GB ({patches.count} patches x "
                            f"{grid.size} voxels), far above --max-memory {settings.max_memory_gb:g} GB; use a "
                            f"coarser grid (--voxel-size), larger wall patches (--pixel-bin) or --operator procedural")
    with progress.task("support of the geometry", total=patches.count) as advance:
        last = [0]

        def report(done, total):
            advance(done - last[0])
            last[0] = done

        reach = support(rig, patches, cubic, time_ns, settings.crop_time, settings.prune, margin,
                              progress=report)
    window_ns = (float(time_ns[0]), float(time_ns[-1]))
    if not np.isfinite(reach.first_ns) or reach.last_ns < window_ns[0] or reach.first_ns > window_ns[1]:
        arrive = (f"light from the box would arrive at {reach.first_ns:.4g}-{reach.last_ns:.4g} ns"
                  if np.isfinite(reach.first_ns) else "no path from the box reaches the wall patches")
        raise NlosError(f"no path through the hidden-volume box lands in the data's time window: {arrive}, the "
                        f"data cover {window_ns[0]:.4g}-{window_ns[1]:.4g} ns. Check the rig's positions (metres, "
                        f"not millimetres), its [volume] box and the time axis")
    step_ns = float(np.median(np.diff(time_ns))) if len(time_ns) > 1 else 0.0
    cut = [f"ends at {window_ns[1]:.4g} ns, before the last arrival from the box ({reach.last_ns:.4g} ns): its far "
           f"part cannot show"] if reach.last_ns > window_ns[1] + step_ns else []
    cut += [f"starts at {window_ns[0]:.4g} ns, after the first arrival from the box ({reach.first_ns:.4g} ns): its "
            f"near part cannot show"] if reach.first_ns < window_ns[0] - step_ns else []
    spread_ns = reach.last_ns - reach.first_ns
    if step_ns > 0 and spread_ns < 2 * step_ns:  # every depth of the box lands in one or two bins
        progress.note(f"warning: the data's time bins ({step_ns:.4g} ns each) are wider than half the spread of "
                      f"arrivals from the box ({spread_ns:.4g} ns), so they cannot tell its depths apart: the depth "
                      f"map will follow the priors, not the data")
    if cut:
        info["time_window_cut"] = cut
        progress.note(f"warning: the data's time window {' and '.join(cut)}; a surface there is reconstructed as "
                      f"missing or misplaced. Shrink the box (--volume of the import) or give data that cover it")
    if substeps > 1 and reach.active is not None:
        reach = replace(reach, active=np.repeat(reach.active, substeps, axis=0))
    info["time_bins"] = [int(reach.bins.start), int(reach.bins.stop)]
    info["pruned_voxels"] = reach.pruned_voxels
    time_ns = np.asarray(time_ns)[reach.bins]
    if correlation is not None:
        correlation = correlation[:, reach.bins]
    voxels = reach.active if active is None else (active if reach.active is None else active & reach.active)
    outlier_above = math.inf
    subtracted = None  # the background taken off each patch, for the noise weights (its shot noise stays)
    if carve:
        if correlation is not None:
            raise SettingsError("--data-support applies to transient input only (a capture's data are not "
                                "time-resolved)")
        # the signal level from the whole window (its quiet bins hold only noise), the vote over the
        # patches that hold data (an all-masked patch is zero, which is no evidence)
        seen = counts > 0
        quiet = reach.quiet_bins(full_time_ns, margin)
        if light:
            floor = data_support.background(data, quiet)
            if np.any(floor[seen] != 0):  # a constant floor would be light everywhere, for the support and the fit
                data = data - floor[:, None]
                subtracted = floor
                info["background"] = float(np.median(floor[seen]))
                progress.note(f"a constant background (median {np.median(floor[seen]):.3g} per sample, measured in "
                              f"the {int(quiet.sum())} bins no path from the box reaches) is subtracted from every "
                              f"patch")
        level = data_support.signal_level(data[seen], quiet)
        _, outliers, above = data_support.robust_peak(data[seen])
        if outliers:
            info["outlier_samples"] = outliers
            outlier_above = above if light else math.inf  # a recovered transient's fit takes every bin
            progress.note(f"{outliers} sample(s) of the transient stand out, alone in time, above "
                          f"{data_support.OUTLIER_FACTOR:g} times the peak of its {data_support.OUTLIER_RANK}th "
                          f"brightest wall patch (glitches? hot pixels?); they do not set the signal level"
                          + (" and are left out of the fit" if light else ", but the fit still sees them")
                          + ": check the input")
        with progress.task("data support", total=1) as advance:
            allowed = data_support.data_support_fine(
                data[seen][:, reach.bins], time_ns, patches.points[seen], patches.normals[seen], grid, substeps,
                rig.settings.laser.origin, rig.settings.laser.spot, laser_spot_normal(rig),
                rig.settings.camera.position, level, candidates=voxels)
            advance(1)
        voxels = allowed
        info["data_support_voxels"] = int(allowed.sum())
        info["signal_level"] = level
        progress.note(f"data support: {int(allowed.sum())} of {grid.size} voxels have signal at their arrival times")
        if not allowed.any():
            progress.note(f"warning: no voxel of the volume box has signal at its arrival times in "
                          f"{str(input_path)!r} (its light arrives outside the box's time range, or no sample "
                          f"is above the signal level {level:.3g}), so the volume will be empty; check the box "
                          f"(--volume of the import) and the data")
    geom = transport_geometry(rig, patches, grid, time_ns, settings.kernel, voxels)
    # a P restricted by the data (coarse-to-fine, data support) is the input's own: not cached
    cache = None
    if settings.operator == "sparse" and active is None and not carve:
        cache, cache_note = operator_cache.resolve_cache_dir(input_path, settings.cache_dir)
        if cache_note:
            progress.note(cache_note)
            if not operator_cache.writable(cache):
                cache = None
    time_model = None if correlation is not None else transient_time_model(source, settings, rig, time_ns, reach.bins)
    # the memory the solve holds: a data term that is P itself (with row weights) is read in one
    # pass (the gradient kernel's indices); C P or a time model after P, and ADMM, apply P^T too
    one_pass = time_model is not None and time_model.after_p is None
    p_op, op_info = build_operator(geom, settings.operator, cache, settings.max_memory_gb, progress,
                                         transpose=not one_pass or choose_solver(settings.solver, substeps) == "admm",
                                         one_pass=one_pass)
    info["operator"] = op_info
    # an empty patch (all pixels masked) gets zero weight: zero its data and its rows; so do outliers
    weights = (counts > 0).astype(np.float32)
    outlier_samples = None
    data_op: Linop = p_op
    row_weights = None
    if correlation is None:
        info["time_model"] = time_model.name
        if time_model.blur_fwhm_ns is not None:
            info["time_blur_fwhm_ns"] = time_model.blur_fwhm_ns
        if time_model.after_p is not None:
            data_op = measurement_operator(time_model.after_p, p_op)
        data = data[:, reach.bins] if time_model.on_data is None else data @ time_model.on_data.T
        info["time_model_rank"] = int(data.shape[1])
        if math.isfinite(outlier_above) and time_model.on_data is None:
            outlier_samples = data_support.outliers(data)[0]  # left out of the fit below (zero weight)
            data = np.where(outlier_samples, 0.0, data)
        if excluded is not None:
            if time_model.on_data is not None:  # only with --time-model set for an exact transient
                raise NlosError(f"{str(input_path)!r} has NaN or infinite samples, which the time model "
                                f"{time_model.name!r} cannot leave out one by one (it fits a transform of the "
                                f"bins); use --time-model none")
            window = excluded[:, reach.bins]
            outlier_samples = window if outlier_samples is None else outlier_samples | window
        noise = noise_weights.resolve_noise_model(settings.noise_model, time_model.name, True, substeps)
        if noise == "poisson":
            if time_model.on_data is not None:
                raise SettingsError(f"--noise-model poisson weighs time bins; the time model {time_model.name!r} "
                                    f"fits a transform of them (use --noise-model uniform, or --time-model none)")
            row_weights = noise_weights.poisson_weights(data if subtracted is None else data + subtracted[:, None])
            data_op = Compose([Multiply(data_op.oshape, row_weights), data_op])
            data = data * row_weights
        info["noise_model"] = noise
    elif settings.time_model != "auto":
        raise SettingsError(f"--time-model {settings.time_model} applies to transient input only; "
                            f"{str(input_path)!r} is a capture (its model is C P)")
    elif settings.noise_model == "poisson":
        raise SettingsError(f"--noise-model poisson applies to transient input only; {str(input_path)!r} is a "
                            f"capture (its noise model is the whitened C, --whiten)")
    if correlation is not None:
        if settings.whiten > 0:
            correlation, w = whitening(correlation, settings.whiten)
            data = data @ w.T
            info["whitened_rank"] = int(correlation.shape[0])
        data_op = measurement_operator(correlation, p_op)
    data_weights = row_weights
    keep = weights[:, None] * np.ones(data_op.oshape, np.float32)
    if outlier_samples is not None:
        keep[outlier_samples] = 0.0
    if not keep.all():
        data_op = Compose([Multiply(data_op.oshape, keep), data_op])
        data = data * keep
        data_weights = keep if row_weights is None else keep * row_weights
    # the solvers' column normalisation and L1 weights follow the noise weights of the data term
    # (not the zeros of empty patches, as before them; with a time blur between W and P, the norms
    # of W P stand in for those of W B P)
    plain = correlation is None and info.get("time_model") == "none"
    return Problem(rig, grid, data_op, data.astype(np.float32), patches, inputs, info,
                   column_norms(p_op, row_weights=row_weights), geom, row_weights, data_weights, plain)


@dataclass
class CoarseStage:
    """What the coarse solve of coarse-to-fine hands the fine one: the fine voxels to model (and the
    coarse surface for the columns it leaves out), the whole fine grid's largest column norm
    ``||P e_j||`` for the L1 weighting, and a record for the volume store's metadata."""

    refinement: Refinement
    column_norm_max: float
    record: dict


def coarse_to_fine(input_path: str | Path, calibration_path: str | Path | None, settings: ReconstructSettings,
                   solver: ADMMSettings = ADMMSettings(), progress=QUIET) -> CoarseStage | None:
    """The coarse stage of coarse-to-fine, or None when ``settings.coarse_factor`` is (or, at 0, resolves
    to) 1 (:func:`nlospipe.reconstruction.refine.auto_coarse_factor`).

    Solves at ``f = coarse_factor`` times the voxel edge with the same wall patches (``pixel_bin``
    0: the fine grid's automatic bin), model and solver settings, then chooses the fine voxels near
    the coarse surface (:func:`nlospipe.reconstruction.refine.refinement`). The solver's L1 weights are
    relative to the largest column norm of the grid; the fine problem sees only part of its grid,
    so the whole fine grid's is estimated as the coarse grid's over ``f^2``: a column of P carries
    the voxel face area ``dx dy`` (``docs/reconstruct.md``), and with the same patches the rest of it
    changes little between a coarse voxel and the fine voxels inside it (on the paper rig the
    estimate was 266 against 275 measured on the whole 2.5 cm grid).
    """
    t0 = time.perf_counter()
    source = open_store(input_path, ("transient", "capture"))
    rig = rig_of(source)
    fine = volume_grid(rig, settings.voxel_size_m)
    # coarse-to-fine refines cubic voxels: with depth substeps (time-resolved data) auto leaves it off
    time_ns = source.array("time_ns") if source.kind == "transient" else rig.settings.pmd.time_ns
    substeps = resolve_depth_substeps(settings, rig, fine.voxel_size[0], time_ns)
    if substeps > 1 and settings.coarse_factor > 1:
        raise SettingsError(f"--coarse-to-fine {settings.coarse_factor} refines cubic voxels; it cannot be combined "
                            f"with {substeps} depth substeps (pass --depth-substeps 1, or --coarse-to-fine 1)")
    factor = settings.coarse_factor or (1 if substeps > 1 else refine.auto_coarse_factor(fine.voxel_size[0]))
    if factor == 1:
        return None
    coarse_edge = factor * fine.voxel_size[0]
    wall = None  # the wall the fine solve will see, so that both solves bin the same patches
    if source.kind == "capture" and calibration_path is not None:
        wall = capture_geometry(rig, source, open_store(calibration_path, "calibration"))[0]
    pixel_bin = resolve_pixel_bin(settings, source, rig, fine.voxel_size[0], wall)
    coarse_settings = replace(settings, pixel_bin=pixel_bin, coarse_factor=1, depth_substeps=1, solver="admm")
    # a derived edge, not the user's: it may pass the 1 m that voxel_size_m allows (8 x 20 cm), as it always could
    object.__setattr__(coarse_settings, "voxel_size_m", coarse_edge)
    problem = load_problem(input_path, calibration_path, coarse_settings, progress)  # the coarse solve is ADMM's
    with progress.task(f"coarse solve ({coarse_edge * 100:g} cm voxels)",
                       total=solver.irl1_rounds * solver.max_iter) as advance:
        result = solve_irl1(problem.data_op, problem.data, solver, callback=lambda record: advance(1),
                            column_norms=problem.column_norms)
    seed = refine.SEED_FRACTION * refine.DEFAULT_THRESHOLD  # in the units of v: calibrated data
    if not source.metadata.get("calibrated_units", True):  # an import's arbitrary units: relative to the volume
        seed = refine.SEED_FRACTION * detection_threshold(result.volume.max(axis=0), None, DEFAULT_RELATIVE)
    refined = refine.refinement(result.volume, problem.grid, fine, threshold=seed)
    norm_max = float(problem.column_norms.max()) / factor**2
    record = {"coarse_factor": factor, "grid": problem.grid.to_dict(), "pixel_bin": pixel_bin,
              "iterations": len(result.history), "converged_rounds": [bool(c) for c in result.converged_rounds],
              **refined.summary(), "column_norm_max": norm_max, "seconds": time.perf_counter() - t0}
    progress.note(f"coarse-to-fine: {record['seed_columns']} coarse columns of {coarse_edge * 100:g} cm reached "
                  f"{refined.threshold:g}; modelling {refined.active_voxels} of {fine.size} fine voxels")
    if refined.active_voxels == 0:
        progress.note("coarse-to-fine: the coarse solve found no surface, so nothing is refined and the volume holds "
                      "only the coarse one (--coarse-to-fine 1 solves the whole grid)")
    return CoarseStage(refined, norm_max, record)


def relative_residual(problem: Problem, volume: np.ndarray) -> float:
    """``||A v - b|| / ||b||`` of a volume on the problem's grid (NaN for empty data)."""
    data = np.asarray(problem.data, np.float64)  # in float64: data near 1e30 or 1e-30 overflow float32 norms
    b_norm = float(np.linalg.norm(data))
    if b_norm == 0:
        return float("nan")
    return float(np.linalg.norm(
        problem.data_op.forward(np.asarray(volume, np.float32)).astype(np.float64) - data)) / b_norm


class _StoppedEarly(Exception):
    """Raised from a solve's callback when its ``stop`` test says so (the dome's trial)."""


def _solve(method: str, problem: Problem, solver: ADMMSettings, nnls: NNLSSettings, coarse: CoarseStage | None,
           progress, label: str = "", stop=None):
    """One solve of ``problem`` with ``method`` (``nnls`` or ``admm``), with its progress bar;
    ``stop(record)`` (NNLS only) true ends it by raising :class:`_StoppedEarly`."""
    if method == "nnls":
        with progress.task(f"NNLS (FISTA){label}", total=nnls.max_iter) as advance:
            def show_nnls(record):
                advance(1, status=f"it {record.iteration} residual {record.primal_residual:.3f} "
                                  f"change {record.dual_residual:.1e}")
                if stop is not None and stop(record):
                    raise _StoppedEarly(record.iteration)

            return solve_nnls(problem.data_op, problem.data, problem.column_norms, nnls, callback=show_nnls)
    total = solver.irl1_rounds * solver.max_iter
    with progress.task(f"ADMM + IRL1{label}", total=total) as advance:
        def show(record):
            advance(1, status=f"round {record.round + 1} it {record.iteration} obj {record.objective:.4g} "
                              f"r {record.primal_residual:.2e} s {record.dual_residual:.2e}")

        return solve_irl1(problem.data_op, problem.data, solver, callback=show, column_norms=problem.column_norms,
                          column_norm_max=None if coarse is None else coarse.column_norm_max)


FACET_BYTES_PER_NNZ = 12
"""Bytes per non-zero of the facet P held by the solve: 4 for the float32 value and 4 for the int32
column of the matrix, and up to 4 for the column renumbered over the active voxels that the one-pass
gradient reads (2 up to 65 536 active voxels; :mod:`nlospipe.forward.gradient_kernel`). NNLS
never forms the transpose. Sizes the memory check of the pass."""


ADMM_ONLY_FLAGS = {"tv_weight": "--tv", "heightfield": "--no-heightfield", "nonnegative": "--signed",
                   "precondition": "--precondition", "variant": "--variant", "irl1_rounds": "--irl1-rounds"}
"""ADMM settings that NNLS has no counterpart for, with the flag that changes each."""


def admm_only_flags(solver: ADMMSettings) -> list[str]:
    """The flags of :data:`ADMM_ONLY_FLAGS` whose setting differs from ADMM's default."""
    default = ADMMSettings()
    return [flag for name, flag in ADMM_ONLY_FLAGS.items() if getattr(solver, name) != getattr(default, name)]


def solve_problem(problem: Problem, settings: ReconstructSettings, solver: ADMMSettings = ADMMSettings(),
                  nnls: NNLSSettings = NNLSSettings(), coarse: CoarseStage | None = None, progress=QUIET):
    """Solve with the solver :func:`choose_solver` picks, then, where ``settings.orientation`` resolves
    on (:func:`nlospipe.reconstruction.orientation.resolve_orientation`), once more on facets
    (:func:`oriented_problem`). Returns ``(problem, result, method)``: the problem of the last solve
    (its ``info["orientation"]`` records the pass)."""
    method = choose_solver(settings.solver, problem.info["depth_substeps"])
    if method == "nnls":
        unused = admm_only_flags(solver)
        if unused:
            progress.note(f"note: NNLS, which --solver {settings.solver} chose here, has no {', '.join(unused)} "
                          f"(ADMM's priors and rounds; NNLS is non-negative always) and ignores them; pass --solver "
                          f"admm to use them")
    resolved = noise_weights.time_resolved(problem.weighted_transport, problem.info.get("time_model", "capture"),
                                           problem.info["depth_substeps"])
    try:
        orient = orientation.resolve_orientation(settings.orientation, method, problem.weighted_transport, resolved,
                                                 settings.kernel, settings.operator, coarse is not None)
    except ValueError as exc:
        raise SettingsError(f"--orientation on: {exc}") from exc
    result = _solve(method, problem, solver, nnls, coarse, progress)
    if not orient:
        return problem, result, method
    first = {"iterations": len(result.history), "relative_residual": relative_residual(problem, result.volume)}
    from nlospipe.forward.facets import FacetBudgetError

    budget = settings.max_memory_gb * 1e9 / FACET_BYTES_PER_NNZ
    try:
        oriented = oriented_problem(problem, result.volume, progress,
                                    max_nnz=int(budget) if math.isfinite(budget) else None)
    except FacetBudgetError as exc:
        need_gb = exc.nnz * FACET_BYTES_PER_NNZ / 1e9
        why = (f"its P of facets would have {exc.nnz} non-zeros, more than int32 indices hold" if exc.int32 else
               f"its P of facets would need {need_gb:.2f} GB, above --max-memory "
               f"{settings.max_memory_gb:g} GB")
        progress.note(f"orientation pass skipped: {why}; the first solve's volume is kept")
        problem.info["orientation"] = {"skipped": f"needs {need_gb:.2f} GB", "first_solve": first}
        return problem, result, method
    if oriented is None:
        progress.note("orientation pass: the first solve found no surface to orient; its volume is kept")
        problem.info["orientation"] = {"skipped": "no surface", "first_solve": first}
        return problem, result, method
    first_problem, first_volume = problem, result.volume
    problem, record = oriented
    facet_nnls = replace(nnls, max_iter=nnls.facet_max_iter)
    result = _solve(method, problem, solver, facet_nnls, coarse, progress, " on facets")
    progress.note(f"orientation pass: {record.sloped_columns} columns tilted (mean |dz/dx| "
                  f"{record.mean_abs_slope_x:.2f}, |dz/dy| {record.mean_abs_slope_y:.2f}), solved again on facets "
                  f"in the band around the first surface ({record.band_voxels} of {record.first_voxels} voxels)")
    dome = None
    if settings.dome and method == "nnls":
        left = budget - problem.info["operator"]["facet_nnz"]  # the plane's P stays held meanwhile
        dome = _dome_trial(first_problem, first_volume, problem, result, facet_nnls, coarse, progress,
                           max(int(left), 0) if math.isfinite(left) else None)
    if dome is not None and dome["kept"]:  # only a kept dome carries its problem, record and result
        problem, record, result = dome.pop("problem"), dome.pop("record"), dome.pop("result")
    problem.info["orientation"] = record.to_dict() | {"first_solve": first} | ({"dome": dome} if dome else {})
    return problem, result, method


def _dome_trial(first_problem: Problem, first_volume: np.ndarray, plane_problem: Problem, plane_result,
                nnls: NNLSSettings, coarse, progress, max_nnz: int | None) -> dict:
    """The orientation pass once more on the slopes of a convex dome over each part of the band that
    reads flat (:func:`nlospipe.reconstruction.orientation.dome_hypothesis`), against the
    plane fit's solve (``plane_problem``, ``plane_result``). The dome's solve stops at the
    :data:`~nlospipe.reconstruction.orientation.DOME_CHECKPOINTS` where its residual is clearly
    behind the plane's; the dome is kept (``kept``) where it runs to the end and its relative
    residual ``||W P v - W b|| / ||W b||`` is below :data:`~nlospipe.reconstruction.orientation.DOME_MARGIN`
    times the plane's. Returns the record (with ``problem``,
    ``record`` and ``result`` of the dome where kept); ``tried`` false where no part reads flat
    (:func:`nlospipe.reconstruction.orientation.dome_hypothesis`) or the dome's P is above the budget."""
    from nlospipe.forward.facets import FacetBudgetError

    try:
        oriented = oriented_problem(first_problem, first_volume, progress, max_nnz=max_nnz, slopes="dome")
    except FacetBudgetError:
        progress.note("orientation pass: the dome's P of facets is above the memory budget; the plane fit's "
                      "slopes are kept")
        return {"tried": False, "kept": False, "why": "memory budget"}
    if oriented is None:
        progress.note("orientation pass: every object reads tilted in the first solve, so no convex dome is tried")
        return {"tried": False, "kept": False, "why": "no part reads flat"}
    problem, record = oriented
    plane_history = [r.primal_residual for r in plane_result.history]

    def behind(rec) -> bool:
        for iteration, factor in orientation.DOME_CHECKPOINTS:
            if rec.iteration == iteration and plane_history:
                return rec.primal_residual > factor * plane_history[min(iteration, len(plane_history)) - 1]
        return False

    plane_residual = relative_residual(plane_problem, plane_result.volume)
    entry = {"tried": True, "plane_residual": plane_residual, "sloped_columns": record.sloped_columns,
             "mean_abs_slope_x": record.mean_abs_slope_x, "mean_abs_slope_y": record.mean_abs_slope_y,
             "facet_nnz": problem.info["operator"]["facet_nnz"], "build_seconds": record.seconds}
    try:
        result = _solve("nnls", problem, ADMMSettings(), nnls, coarse, progress, " on a dome's facets", stop=behind)
    except _StoppedEarly as stopped:
        progress.note(f"orientation pass: a convex dome's slopes fit worse (stopped at iteration {stopped.args[0]}); "
                      f"the plane fit's are kept")
        return entry | {"stopped_at": int(stopped.args[0]), "kept": False}
    residual = relative_residual(problem, result.volume)
    kept = residual < orientation.DOME_MARGIN * plane_residual
    progress.note(f"orientation pass: a convex dome's slopes leave a residual of {residual:.4f} against the plane "
                  f"fit's {plane_residual:.4f}; " + ("the dome is kept" if kept else "the plane fit's are kept"))
    entry |= {"stopped_at": None, "residual": residual, "kept": kept}
    return entry | ({"problem": problem, "record": replace(record, slopes="dome"), "result": result} if kept else {})


def oriented_problem(problem: Problem, volume: np.ndarray, progress=QUIET, max_nnz: int | None = None,
                     slopes: str = "plane") -> tuple[Problem, orientation.OrientationRecord] | None:
    """``problem`` with ``P`` rebuilt as facets tilted like the surface in ``volume``
    (:mod:`nlospipe.reconstruction.orientation`), read with the default detection of the input's units;
    None when the band holds no voxel (the first solve found no surface) or, for the dome, when no
    part reads flat. A pass where no column is tilted still runs, on facets facing the wall: its
    band, its facets' footprints and its 200 iterations are more than the first solve's
    (docs/reconstruct.md, item 9).
    The data and the weights stay; the active voxels are the first P's within the band around the
    first solve's surface (:func:`nlospipe.reconstruction.orientation.surface_band`); the slopes are the
    plane fit's (``slopes="plane"``, :func:`nlospipe.reconstruction.orientation.surface_slopes`) or a
    convex dome's over the parts of the band that read flat (``"dome"``,
    :func:`nlospipe.reconstruction.orientation.dome_hypothesis`; None where no part does);
    the column norms are
    the new P's, weighted like the first P's (by the noise weights, as :func:`load_problem` does).
    Raises :class:`nlospipe.forward.facets.FacetBudgetError` when the facet P would hold more
    than ``max_nnz`` non-zeros (counted exactly before it is allocated)."""
    from nlospipe.forward.facets import FACET_SAMPLES, build_facet_sparse
    from nlospipe.forward.operator import SparseTransport
    from nlospipe.reconstruction.surface import default_detection, surface_maps

    if not problem.weighted_transport or problem.geometry is None:
        raise SettingsError("the orientation pass needs a transient whose data term is the transport P itself")
    t0 = time.perf_counter()
    threshold, relative = default_detection(bool(problem.inputs[0].metadata.get("calibrated_units", True)))
    # the band and the slopes follow the peaks themselves (the pass was measured on them)
    maps = surface_maps(volume, problem.grid, threshold, relative, depth_window_m=0.0)
    gx, gy = orientation.surface_slopes(maps, problem.grid)
    if slopes == "dome":
        gx, gy, domed = orientation.dome_hypothesis(maps, problem.grid, gx, gy)
        if not domed:  # every part reads tilted: the dome hypothesis is the plane fit's
            return None
    sloped = np.maximum(np.abs(gx), np.abs(gy)) > orientation.TILTED_SLOPE
    first = problem.geometry
    band = orientation.surface_band(maps, problem.grid)
    geom = replace(first, active=first.active_mask() & band)
    if not geom.active_mask().any():
        return None
    voxel_slopes = orientation.voxel_slopes(gx, gy, problem.grid, geom.active_indices())
    with progress.task("building P of a dome's facets" if slopes == "dome" else "building P of facets",
                       total=1) as advance:
        p_op = SparseTransport(build_facet_sparse(geom, voxel_slopes, FACET_SAMPLES, max_nnz=max_nnz),
                               oshape=geom.oshape, ishape=geom.ishape)
        advance(1)
    data_op = p_op if problem.data_weights is None else Compose([Multiply(p_op.oshape, problem.data_weights), p_op])
    mean_x, mean_y = ((float(np.abs(gx[sloped]).mean()), float(np.abs(gy[sloped]).mean())) if sloped.any()
                      else (0.0, 0.0))
    record = orientation.OrientationRecord(int(sloped.sum()), mean_x, mean_y, FACET_SAMPLES, time.perf_counter() - t0,
                                           int(first.active_mask().sum()), int(geom.active_mask().sum()))
    info = dict(problem.info)
    info["operator"] = {**info.get("operator", {}), "facet_nnz": int(p_op.matrix.nnz)}
    return replace(problem, data_op=data_op, column_norms=column_norms(p_op, row_weights=problem.row_weights),
                   info=info, geometry=geom), record
