"""The capture's best fit when the scene's depths are given: how much lateral shape the data fix alone.

Usage (from the repository root, after ``make demo``):

    .venv/bin/python scripts/given_depths_fit.py run/capture.zarr --calibration run/calib.zarr \
        [--upper 1.0] [--map] [--json OUT.json]

A simulated capture knows its scene. The script keeps the voxels of the grid at the depths where
the true volume has any voxel (each depth layer whole: every column of the box, not the truth's
columns) and fits the capture with them alone. The data term is ``W C P`` with ``P`` of flat facets
facing the wall, the model through which the truth explains the demo's capture to its noise
(docs/reconstruct.md, "PMD captures", session 15), each datum weighted by its own noise variance
``sigma_k^2`` (:func:`lateral_information.capture_noise_variance`). The fit is exact: the bounded
least-squares problem

.. math::

    \\hat v = \\arg\\min_{0 \\le v \\le u} \\sum_k \\frac{(A v - b)_k^2}{\\sigma_k^2},
    \\qquad A = W C P \\text{ on the layer voxels},

solved through the Gram matrix ``A^T Sigma^-1 A`` (its Cholesky factor ``L``:
``min ||L^T v - L^-1 A^T Sigma^-1 b||``) by bounded-variable least squares
(:func:`scipy.optimize.lsq_linear`, ``method="bvls"``). ``u`` (``--upper``, default 1) bounds
occupancy times albedo, which no surface exceeds; without it the exact fit is a few spikes.

It prints ``chi^2 / N`` of the fit and of the truth (at its best scale ``s``), the distance between
the two in the data, ``||A (v_hat - s v_true)||^2`` weighted by ``1 / sigma^2`` (the ``chi^2`` by
which the capture could tell them apart, were it free of noise), the L1 distance between the two
volumes, and the fit's recall and false positives at the default detection
(:func:`nlospipe.reconstruction.metrics.compare`). Where the fit and the truth are far apart in
the volume and close in the data, the capture does not determine the lateral shape even with the
depths given: that shape has to come from priors. ``--map`` draws each layer: ``#`` true columns,
``+`` true columns below 0.3, ``@`` fitted voxels above 0.5, ``o`` above 0.1.

``--binary`` tests the prior "each layer is flat and of one albedo": it draws each layer as a mask
at one albedo fitted to it and improves the drawing by single-voxel flips while any lowers
``chi^2`` (:func:`binary_descent`), once from the truth's own mask (voxels at least
``OCCUPIED_COVERAGE`` covered) and once from the fit's voxels above 0.5. Where the second ends
below the first, the data prefer another drawing to the letters even under that prior.

The dense ``A`` takes ``8 x data x voxels`` bytes (1.2 GB on the paper rig: 85 968 data, 1 800
voxels); the script refuses above ``--max-gb``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.optimize import lsq_linear

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lateral_information as lateral  # noqa: E402  (a script beside this one)

from nlospipe.reconstruction.inputs import read_capture_inputs  # noqa: E402
from nlospipe.reconstruction.metrics import compare  # noqa: E402
from nlospipe.reconstruction.problem import ReconstructSettings, load_problem  # noqa: E402
from nlospipe.reconstruction.surface import default_detection  # noqa: E402
from nlospipe.scenes.catalog import build_scene  # noqa: E402
from nlospipe.scenes.truth import OCCUPIED_COVERAGE, ground_truth  # noqa: E402
from nlospipe.stores.store import open_store  # noqa: E402


def layer_voxels(truth: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Flat indices of the ``active`` voxels at every depth (z index) where ``truth`` is non-zero."""
    layers = np.isin(np.arange(truth.shape[0]), np.flatnonzero(truth.reshape(truth.shape[0], -1).any(axis=1)))
    return np.flatnonzero((layers[:, None, None] & active).reshape(-1))


def dense_columns(matrix, voxels: np.ndarray, whitened: np.ndarray, patches: int, chunk: int = 256) -> np.ndarray:
    """``A = W C P`` on ``voxels`` as a dense (patches x rank, voxels) float64 array: ``matrix`` is
    ``P`` (CSR or CSC, (patches x bins, voxels of the grid)), ``whitened`` is ``W C`` (rank, bins)."""
    columns = matrix.tocsc()[:, voxels]
    bins = whitened.shape[1]
    out = np.empty((patches * whitened.shape[0], voxels.size))
    for start in range(0, voxels.size, chunk):
        part = columns[:, start:start + chunk].toarray().reshape(patches, bins, -1)
        out[:, start:start + chunk] = np.einsum("ptk,mt->pmk", part, whitened).reshape(out.shape[0], -1)
    return out


def bounded_fit(gram: np.ndarray, rhs: np.ndarray, upper: float) -> np.ndarray:
    """``argmin_{0 <= v <= upper} v^T gram v - 2 rhs^T v``, exactly (module docstring), for
    ``gram = A^T A`` and ``rhs = A^T b``: bounded-variable least squares on the Cholesky factor of
    the Gram matrix with unit diagonal. Voxels that no datum sees (zero diagonal) get 0."""
    norms = np.sqrt(np.clip(np.diag(gram), 0.0, None))
    used = norms > 0
    scaled = gram[np.ix_(used, used)] / np.outer(norms[used], norms[used])  # well scaled
    scaled[np.diag_indices_from(scaled)] += 1e-12 * len(scaled)  # a floor for exactly dependent columns
    factor, _ = cho_factor(scaled, lower=True)
    lower = np.tril(factor)
    target = solve_triangular(lower, rhs[used] / norms[used], lower=True)
    x = lsq_linear(lower.T, target, bounds=(0.0, upper * norms[used]), method="bvls").x
    v = np.zeros(gram.shape[0])
    v[used] = np.clip(x / norms[used], 0.0, upper)  # BVLS's bounds hold up to rounding
    return v


def layer_albedos(gram: np.ndarray, rhs: np.ndarray, layer: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per voxel, the albedo of its layer that fits best when each layer is ``mask`` at one albedo
    (least squares in the layers' albedos; ``layer``: each voxel's layer number, 0..L-1)."""
    basis = np.zeros((mask.size, int(layer.max()) + 1))
    basis[np.flatnonzero(mask), layer[mask]] = 1.0
    albedo = np.linalg.lstsq(basis.T @ gram @ basis, basis.T @ rhs, rcond=None)[0]
    return albedo[layer]


def binary_descent(gram: np.ndarray, rhs: np.ndarray, layer: np.ndarray, mask: np.ndarray,
                   max_flips: int = 10_000) -> tuple[np.ndarray, np.ndarray, int]:
    """A binary drawing: each layer ``mask`` at one albedo (:func:`layer_albedos`), improved by
    flipping the single voxel that lowers ``v^T gram v - 2 rhs^T v`` most, the albedos fitted
    again after each flip, until no flip lowers it. Flipping voxel ``j`` by ``d`` (its layer's
    albedo, signed) changes the objective by ``2 d (gram v - rhs)_j + d^2 gram_jj``. Returns
    ``(mask, v, flips)``."""
    mask = mask.copy()
    diagonal = np.diag(gram)
    for flips in range(max_flips + 1):
        albedo = layer_albedos(gram, rhs, layer, mask)
        v = np.where(mask, albedo, 0.0)
        step = np.where(mask, -albedo, albedo)
        change = 2 * step * (gram @ v - rhs) + step * step * diagonal
        j = int(np.argmin(change))
        if change[j] >= -1e-9 * max(float(np.abs(rhs).max()), 1.0) or flips == max_flips:
            return mask, v, flips
        mask[j] = ~mask[j]
    raise AssertionError("unreachable")


def layer_map(truth: np.ndarray, fit: np.ndarray) -> str:
    """Each layer of ``truth`` as text (module docstring): two characters per column."""
    lines = []
    for z in np.flatnonzero(truth.reshape(truth.shape[0], -1).any(axis=1)):
        lines.append(f"layer {z}")
        for t_row, f_row in zip(truth[z], fit[z]):
            lines.append("".join(("#" if t > 0.3 else "+" if t > 0 else ".") + ("@" if f > 0.5 else "o" if f > 0.1
                                                                                 else " ")
                                 for t, f in zip(t_row, f_row)))
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path, help="simulated capture store")
    parser.add_argument("--calibration", type=Path, required=True, help="its calibration store")
    parser.add_argument("--upper", type=float, default=1.0, help="bound of occupancy x albedo (default 1)")
    parser.add_argument("--max-gb", type=float, default=4.0, help="refuse a dense A above this (GB, default 4)")
    parser.add_argument("--binary", action="store_true",
                        help="also draw each layer as a mask at one albedo, from the truth's mask and from the fit")
    parser.add_argument("--map", action="store_true", help="draw each layer: the truth beside the fit")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    if not args.upper > 0:
        raise SystemExit(f"--upper must be positive, got {args.upper}")
    settings = ReconstructSettings()
    problem = load_problem(args.store, args.calibration, settings)
    store = open_store(args.store)
    paired = read_capture_inputs(store, open_store(args.calibration, "calibration"))
    grid = problem.grid
    truth = lateral.true_volume(store, grid).astype(np.float64)
    active = problem.geometry.active_mask().reshape(grid.shape)
    voxels = layer_voxels(truth, active)
    data = np.asarray(problem.data, np.float64).reshape(-1)
    need_gb = 8e-9 * data.size * voxels.size
    if need_gb > args.max_gb:
        raise SystemExit(f"the dense A would take {need_gb:.2f} GB ({data.size} data x {voxels.size} voxels), above "
                         f"--max-gb {args.max_gb:g}")
    variance = lateral.capture_noise_variance(problem, store, paired, settings).reshape(-1)
    variance = np.where(data == 0, np.inf, variance)  # the data term's own zeros (empty patches)
    root_weight = np.where(np.isfinite(variance) & (variance > 0), 1.0 / np.sqrt(np.where(variance > 0, variance, 1)),
                           0.0)
    n = int(np.count_nonzero(root_weight))
    whitened, _ = lateral.whitened_correlation(problem, paired, settings)
    t0 = time.perf_counter()
    columns = dense_columns(lateral.flat_facet_matrix(problem), voxels, np.asarray(whitened, np.float64),
                            problem.geometry.n_pixels)
    columns *= root_weight[:, None]
    target = root_weight * data
    gram, rhs, energy = columns.T @ columns, columns.T @ target, float(target @ target)
    del columns

    def chi2_per_datum(v):
        return float(v @ gram @ v - 2 * rhs @ v + energy) / n

    fit = bounded_fit(gram, rhs, args.upper)
    seconds = time.perf_counter() - t0
    true_part = truth.reshape(-1)[voxels]
    scale = float(rhs @ true_part / (true_part @ gram @ true_part))
    gap = fit - scale * true_part
    plane = grid.shape[1] * grid.shape[2]
    out = {"store": str(args.store), "layers": [int(z) for z in np.unique(voxels // plane)],
           "voxels": int(voxels.size), "data": n, "upper": args.upper, "seconds": seconds,
           "fit_chi2_per_datum": chi2_per_datum(fit), "truth_scale": scale,
           "truth_chi2_per_datum": chi2_per_datum(scale * true_part),
           "truth_missing_from_layers": float(truth.sum() - true_part.sum()),
           "data_distance_chi2": float(gap @ gram @ gap), "volume_l1_distance": float(np.abs(gap).sum()),
           "truth_l1": float(scale * true_part.sum())}
    gt = ground_truth(build_scene(store.settings["scene"], store.rig["volume"]["min_corner"],
                                  store.rig["volume"]["max_corner"], store.settings.get("seed", 0)), grid,
                      store.settings.get("seed", 0))
    threshold, relative = default_detection(True)

    def scores(v) -> dict:
        volume = np.zeros(grid.size, np.float32)
        volume[voxels] = v
        metrics = compare(volume.reshape(grid.shape), grid, gt["depth_m"], gt["albedo"], gt["coverage"], threshold,
                          relative)
        return {key: metrics[key] for key in ("recall_10cm", "false_positive_rate", "false_positive_outline_rate",
                                              "false_positive_far_rate", "depth_signed_median_m")}

    out |= scores(fit)
    print(f"{voxels.size} voxels on layers {out['layers']}, {n} data, fitted in {seconds:.1f} s (0 <= v <= "
          f"{args.upper:g}, P of flat facets, weights 1 / sigma^2)")
    print(f"chi^2 per datum: the fit {out['fit_chi2_per_datum']:.4f}, the truth {out['truth_chi2_per_datum']:.4f} "
          f"(at its best scale {scale:.4f})")
    print(f"fit against the truth: chi^2 distance in the data {out['data_distance_chi2']:.1f}; L1 distance in the "
          f"volume {out['volume_l1_distance']:.1f} (the truth's L1 is {out['truth_l1']:.1f})")
    print(f"the fit at the default detection (absolute {threshold:g}): recall {out['recall_10cm']:.3f}, false "
          f"positives {out['false_positive_rate']:.3f} (outline {out['false_positive_outline_rate']:.3f}, far "
          f"{out['false_positive_far_rate']:.3f})")
    if args.binary:
        layer = np.searchsorted(out["layers"], voxels // plane)
        true_mask = gt["occupancy"].reshape(-1)[voxels] >= OCCUPIED_COVERAGE
        out["binary"] = {}
        for name, start in (("the truth's mask", true_mask), ("the fit's voxels above 0.5", fit > 0.5)):
            mask, v, flips = binary_descent(gram, rhs, layer, start)
            start_chi2 = chi2_per_datum(np.where(start, layer_albedos(gram, rhs, layer, start), 0.0))
            row = {"start_voxels": int(start.sum()), "start_chi2_per_datum": start_chi2, "flips": flips,
                   "voxels": int(mask.sum()),
                   "chi2_per_datum": chi2_per_datum(v), "differs_from_truth_mask": int((mask != true_mask).sum()),
                   **scores(v)}
            out["binary"][name] = row
            print(f"binary drawing from {name} ({row['start_voxels']} voxels): {flips} flips, chi^2 per datum "
                  f"{row['chi2_per_datum']:.4f}, {row['differs_from_truth_mask']} voxels off the true mask; recall "
                  f"{row['recall_10cm']:.3f}, false positives {row['false_positive_rate']:.3f}")
    volume = np.zeros(grid.size)
    volume[voxels] = fit
    volume = volume.reshape(grid.shape)
    if args.map:
        print(layer_map(truth, volume))
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
