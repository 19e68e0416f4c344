"""How well the data tell the true scene from lateral changes of it, and how well the truth fits them.

Usage (from the repository root, after ``make demo`` or ``make setup``):

    .venv/bin/python scripts/lateral_information.py run/capture.zarr --calibration run/calib.zarr \
        [--volume run/volume.zarr ...] [--facets] [--json OUT.json]

A simulated capture (or transient) store knows its scene. The script builds the data term that
``reconstruct`` fits with its defaults (``W C P`` with a calibration, the noise-weighted ``P`` for a
transient) and puts the true volume ``v`` through it: its ``reflectance``, occupancy times albedo
with partly covered columns included (:func:`nlospipe.scenes.truth.ground_truth`). Each datum ``k``
gets a noise variance ``sigma_k^2``:

* for a capture, the capture's own: the per-pixel variance of one frame over the frames averaged,
  scaled and averaged over each wall patch as the data are, then taken through ``W``. The whitened
  data's noise is correlated within a patch; only the diagonal of ``W Sigma W^T`` is used. On the
  demo's capture the full Mahalanobis distance differed from it by under 1 %;
* for a transient (arbitrary units, its noise unknown), one ``sigma^2`` for all: the truth's
  residual energy per datum. That is an upper bound of the noise variance, so the numbers are
  lower bounds.

It prints ``chi^2 / N = sum_k (s A x - b)_k^2 / sigma_k^2 / N`` of the truth, at its best scale ``s``,
and of every ``--volume``, at its own. A model that explains the data to their noise leaves 1;
a volume below the truth's value fits the data better than the truth does. Then, for each lateral
change ``u`` of the truth, it prints

.. math::

    \\Delta\\chi^2(u) = \\sum_k \\frac{(s A u - s A v)_k^2}{\\sigma_k^2}

(and the same with ``u`` at the scale that brings ``s A u`` nearest to ``s A v``). That is the
expected gain in ``chi^2`` of the truth over ``u`` on data the truth made through this model:
about 1 is within the noise, 25 is five standard deviations. It says how well an exact model
would tell ``u`` from the truth. Where the truth's own ``chi^2 / N`` is well above 1, the model
misses the data by more than that, and on the actual data the truth need not beat ``u``. The
changes:

* the truth shifted by one or two columns along x or y (zeros shifted in);
* grown by one column: each column beside the truth's columns (4-neighbourhood) takes, at every
  depth, the largest value of its neighbours;
* shrunk by one column: the truth's boundary columns emptied;
* a halo: the grown columns at :data:`HALO_SHARE` of those values;
* blurred laterally by a Gaussian.

``--facets`` (a capture with its calibration) puts the volumes through ``W C P`` with ``P`` built
of flat facets facing the wall, each spreading its light over the paths its face spans
(:func:`nlospipe.forward.facets.build_facet_sparse` with zero slopes), instead of ``reconstruct``'s
point voxels: how much of the truth's misfit is the point model's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from nlospipe.forward.wall_patches import pixel_gain
from nlospipe.reconstruction.inputs import read_capture_inputs
from nlospipe.reconstruction.problem import ReconstructSettings, exposure_scale, load_problem, whitening
from nlospipe.scenes.catalog import build_scene
from nlospipe.scenes.truth import ground_truth
from nlospipe.stores.store import open_store

HALO_SHARE = 0.3
"""Value of the halo, as a share of the neighbouring columns' values."""

BLUR_COLUMNS = (0.7, 1.5)
"""Standard deviations (columns) of the lateral Gaussian blurs."""

CROSS = np.array([[[0, 1, 0], [1, 1, 1], [0, 1, 0]]], bool)
"""The 4-neighbourhood in (y, x), one depth step thick."""


def scene_truth(store, grid) -> dict[str, np.ndarray]:
    """The ground-truth maps and volumes (:func:`nlospipe.scenes.truth.ground_truth`) of the scene
    a simulated store was made of, on ``grid``."""
    settings = store.settings
    if "scene" not in settings:
        raise SystemExit(f"{store.path}: not a simulated store (it names no scene); the script needs its truth volume")
    box = store.rig["volume"]
    seed = settings.get("seed", 0)
    return ground_truth(build_scene(settings["scene"], box["min_corner"], box["max_corner"], seed), grid, seed)


def true_volume(store, grid) -> np.ndarray:
    """Occupancy times albedo (grid shape, float32) of the scene a simulated store was made of."""
    return scene_truth(store, grid)["reflectance"]


def inverse_variance(variance: np.ndarray) -> np.ndarray:
    """``1 / sigma^2`` per datum, 0 where the variance is infinite or not positive (no weight)."""
    usable = np.isfinite(variance) & (variance > 0)
    return np.where(usable, 1.0 / np.where(usable, variance, 1.0), 0.0)


def whitened_correlation(problem, paired, settings: ReconstructSettings) -> tuple[np.ndarray, np.ndarray]:
    """``(W C, W)`` of the problem's data term: C of ``paired`` (the capture's inputs) on the kept bins."""
    first, last = problem.info["time_bins"]
    return whitening(paired.correlation[:, first:last], settings.whiten)


def capture_noise_variance(problem, capture, paired, settings: ReconstructSettings) -> np.ndarray:
    """Variance (patches, whitened rank) of each datum of the whitened joint data term, from the
    capture's variance (module docstring); ``paired`` is the capture's inputs
    (:func:`nlospipe.reconstruction.inputs.read_capture_inputs`); ``inf`` where a patch has no
    usable pixel."""
    if paired.variance is None or paired.frames is None:
        raise SystemExit(f"{capture.path}: the capture holds no per-pixel variance and frame count")
    _, w = whitened_correlation(problem, paired, settings)
    scale = exposure_scale(capture, problem.rig) * pixel_gain(problem.rig, paired.pixel_index)
    variance = paired.variance / float(paired.frames) / scale[:, None] ** 2
    usable = np.all(np.isfinite(paired.measurements), axis=1) & ~paired.saturated
    mean_variance, counts = problem.patches.average(np.where(usable[:, None], variance, 0.0), usable)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_patch = np.where(counts[:, None] > 0, mean_variance / counts[:, None], np.inf)
    return per_patch @ (w**2).T


def data_variance(problem, capture, paired, settings: ReconstructSettings) -> np.ndarray:
    """:func:`capture_noise_variance`, infinite (no weight) where the data term itself is zero (the
    rows of patches without a usable pixel)."""
    variance = capture_noise_variance(problem, capture, paired, settings)
    return np.where(np.asarray(problem.data) == 0, np.inf, variance)


def flat_facet_matrix(problem):
    """``P`` of flat facets facing the wall (module docstring) on the problem's geometry and bins:
    CSR, (patches x bins, voxels of the grid)."""
    from nlospipe.forward.facets import build_facet_sparse

    geometry = problem.geometry
    return build_facet_sparse(geometry, np.zeros((int(geometry.active_mask().sum()), 2)), 1, footprint=True)


def flat_facet_operator(problem, paired, settings: ReconstructSettings):
    """``W C P`` with ``P`` of flat facets (module docstring) on the problem's geometry and bins."""
    from nlospipe.forward.operator import SparseTransport
    from nlospipe.forward.pmd import measurement_operator

    whitened, _ = whitened_correlation(problem, paired, settings)
    geometry = problem.geometry
    return measurement_operator(whitened, SparseTransport(flat_facet_matrix(problem), oshape=geometry.oshape,
                                                          ishape=geometry.ishape))


def shifted(volume: np.ndarray, step: int, axis: int) -> np.ndarray:
    """``volume`` moved ``step`` columns along ``axis``, zeros shifted in."""
    out = np.zeros_like(volume)
    source = [slice(None)] * volume.ndim
    target = [slice(None)] * volume.ndim
    source[axis] = slice(0, volume.shape[axis] - step) if step > 0 else slice(-step, None)
    target[axis] = slice(step, None) if step > 0 else slice(0, volume.shape[axis] + step)
    out[tuple(target)] = volume[tuple(source)]
    return out


def perturbations(volume: np.ndarray):
    """``(name, u)`` for every lateral change of the module docstring."""
    columns = volume.max(axis=0) > 0
    for axis, name in ((2, "x"), (1, "y")):
        for step in (1, -1, 2):
            yield f"shifted {step:+d} column{'s' if abs(step) > 1 else ''} in {name}", shifted(volume, step, axis)
    beside = ndimage.binary_dilation(columns, CROSS[0]) & ~columns
    neighbours = np.where(beside[None], ndimage.grey_dilation(volume, footprint=CROSS), 0.0)
    yield "grown by one column", (volume + neighbours).astype(np.float32)
    boundary = columns & ~ndimage.binary_erosion(columns, CROSS[0])
    yield "shrunk by one column", np.where(boundary[None], 0.0, volume).astype(np.float32)
    yield f"a halo of {HALO_SHARE:g}", (volume + HALO_SHARE * neighbours).astype(np.float32)
    for sigma in BLUR_COLUMNS:
        yield f"blurred laterally, sigma {sigma:g} column", ndimage.gaussian_filter(volume, (0, sigma, sigma))


def best_scale(a: np.ndarray, target: np.ndarray, weight: np.ndarray) -> float:
    """``argmin_k sum weight (k a - target)^2`` (0 for ``a`` = 0)."""
    norm = float(np.sum(weight * a * a))
    return float(np.sum(weight * a * target)) / norm if norm > 0 else 0.0


def distances(forward, data: np.ndarray, truth: np.ndarray, changes, volumes=(), variance=None) -> tuple[dict, list]:
    """The truth's fit and one row per change and per volume (module docstring). ``variance``: the
    data's noise variance (``data``'s shape); None: the truth's residual energy per datum."""
    b = np.asarray(data, np.float64)
    at = forward(truth).reshape(b.shape)
    if variance is None:
        s = best_scale(at, b, np.ones_like(b))
        variance = np.full(b.shape, float(np.sum((s * at - b) ** 2)) / b.size)
    weight = inverse_variance(variance)
    n = int(np.count_nonzero(weight))
    s = best_scale(at, b, weight)

    def chi2(model):
        return float(np.sum(weight * (model - b) ** 2))

    head = {"data": n, "truth_scale": s, "truth_chi2_per_datum": chi2(s * at) / n,
            "empty_chi2_per_datum": chi2(np.zeros_like(b)) / n}
    rows = []
    for name, u in changes:
        au = s * forward(u).reshape(b.shape)
        k = best_scale(au, s * at, weight)
        rows.append({"change": name, "columns": int((np.asarray(u).max(axis=0) > 0).sum()),
                     "dchi2": float(np.sum(weight * (au - s * at) ** 2)),
                     "dchi2_best_scale": float(np.sum(weight * (k * au - s * at) ** 2)), "best_scale": k})
    fits = []
    for name, x in volumes:
        ax = forward(x).reshape(b.shape)
        k = best_scale(ax, b, weight)
        fits.append({"volume": name, "scale": k, "chi2_per_datum": chi2(k * ax) / n})
    return head, rows + fits


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path, help="simulated capture or transient store")
    parser.add_argument("--calibration", type=Path, default=None, help="calibration store (for a capture)")
    parser.add_argument("--volume", type=Path, action="append", default=[], help="volume store to add to the table")
    parser.add_argument("--facets", action="store_true", help="P of flat facets instead of point voxels (a capture)")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    if args.facets and args.calibration is None:
        raise SystemExit("--facets: for a capture with its --calibration")
    settings = ReconstructSettings()
    problem = load_problem(args.store, args.calibration, settings)
    shape = problem.grid.shape
    store = open_store(args.store)
    paired = None if args.calibration is None else read_capture_inputs(store, open_store(args.calibration,
                                                                                          "calibration"))
    data_op = problem.data_op
    if args.facets:  # the data term's zeros (empty patches) get no weight below, so the operator needs no mask
        data_op = flat_facet_operator(problem, paired, settings)

    def forward(volume):
        return data_op.forward(np.asarray(volume, np.float32).reshape(shape)).astype(np.float64)

    truth = true_volume(store, problem.grid)
    variance = None
    if paired is not None:
        variance = data_variance(problem, store, paired, settings)
    volumes = [(str(path), open_store(path, "volume").array("volume")) for path in args.volume]
    head, rows = distances(forward, problem.data, truth, list(perturbations(truth)), volumes, variance)
    noise = "the capture's own noise" if variance is not None else "sigma^2 = the truth's residual per datum"
    print(f"{head['data']} data ({noise}); chi^2 per datum: the truth {head['truth_chi2_per_datum']:.3f}, "
          f"an empty volume {head['empty_chi2_per_datum']:.1f}; {int((truth.max(axis=0) > 0).sum())} true columns")
    print(f"{'the truth, changed':40s} {'columns':>7s} {'dchi2':>12s} {'at its best scale':>18s}")
    for row in rows:
        if "change" in row:
            print(f"{row['change']:40s} {row['columns']:7d} {row['dchi2']:12.1f} {row['dchi2_best_scale']:18.1f}")
    for row in rows:
        if "volume" in row:
            print(f"volume {row['volume']}: chi^2 per datum {row['chi2_per_datum']:.3f} at its best scale "
                  f"{row['scale']:.3g}")
    out = {"store": str(args.store), "noise": noise, "facets": bool(args.facets), **head, "rows": rows}
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
