"""The capture's best fit when the scene's depths are given: how much lateral shape the data fix alone.

Usage (from the repository root, after ``make demo``):

    .venv/bin/python scripts/given_depths_fit.py run/capture.zarr --calibration run/calib.zarr \
        [--upper 1.0] [--binary] [--noise-draws K] [--map] [--max-gb 4] [--json OUT.json]

A simulated capture knows its scene. The script keeps the voxels of the grid at the depths where
the true volume has any voxel (each depth layer whole: every column of the box, not the truth's
columns) and fits the capture with them alone. The data term is ``A = W C P`` with ``P`` of flat
facets facing the wall (:func:`lateral_information.flat_facet_matrix`), each datum weighted by its
own noise variance ``sigma_k^2`` (:func:`lateral_information.data_variance`; only the diagonal of
the whitened noise's covariance, which is correlated within a patch). With ``G = A^T Sigma^-1 A``,
``r = A^T Sigma^-1 b`` and ``chi^2(v) = v^T G v - 2 r^T v + b^T Sigma^-1 b``, the fit is the exact

.. math::

    \\hat v = \\arg\\min_{0 \\le v \\le u} \\chi^2(v),

solved by bounded-variable least squares (:func:`bounded_fit`). ``u`` (``--upper``, default 1)
bounds occupancy times albedo, which no surface exceeds; without it the exact fit is a few spikes.

It prints ``chi^2 / N`` of the fit and of the truth ``v_t`` at its best scale ``s``, the distance
between the two in the data, ``(v_hat - s v_t)^T G (v_hat - s v_t)`` (the ``chi^2`` by which a
noise-free capture would tell them apart), their masses and their overlap ``sum min(v_hat, s v_t)``,
and the fit's recall and false positives at the default detection
(:func:`nlospipe.reconstruction.metrics.compare`).

``--noise-draws K`` asks what the fit does on data the model makes itself: ``K`` draws of
``r_k = G s v_t + A^T Sigma^-1 e_k`` with ``e_k ~ N(0, Sigma)`` independent per datum (so
``A^T Sigma^-1 e_k ~ N(0, G)``, drawn through the Cholesky factor of ``G``), each fitted the same
way. Their ``chi^2`` gain over the truth, ``chi^2(s v_t) - chi^2(v_hat_k)``, is what the bounded
fit takes from noise alone, and their recall says whether the model and this noise level fix the
letters where the model is exact.

``--binary`` tests the prior "each layer is flat and of one albedo": it draws each layer as a mask
at one albedo in ``[0, u]`` and improves the drawing by single-voxel flips (:func:`binary_descent`),
once from the truth's own mask (voxels at least ``OCCUPIED_COVERAGE`` covered) and once from the
fit's voxels above ``u / 2``. With ``--noise-draws`` it does the same on each draw: whether that
prior tells the letters where the model is exact.

``--map`` draws each layer: ``#`` true columns, ``+`` true columns below 0.3, ``@`` fitted voxels
above 0.5, ``o`` above 0.1.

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
from scipy.linalg import LinAlgError, cho_factor, solve_triangular
from scipy.optimize import lsq_linear

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lateral_information as lateral  # noqa: E402  (a script beside this one)

from nlospipe.reconstruction.inputs import read_capture_inputs  # noqa: E402
from nlospipe.reconstruction.metrics import compare  # noqa: E402
from nlospipe.reconstruction.problem import ReconstructSettings, load_problem  # noqa: E402
from nlospipe.reconstruction.surface import default_detection  # noqa: E402
from nlospipe.scenes.truth import OCCUPIED_COVERAGE  # noqa: E402
from nlospipe.stores.store import open_store  # noqa: E402

CHOLESKY_FLOORS = (1e-12, 1e-9, 1e-6)
"""Ridges (relative to the unit diagonal) tried in turn until the scaled Gram matrix factors."""


def layer_voxels(truth: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Flat indices of the ``active`` voxels at every depth (z index) where ``truth`` is non-zero."""
    layers = np.isin(np.arange(truth.shape[0]), np.flatnonzero(truth.reshape(truth.shape[0], -1).any(axis=1)))
    return np.flatnonzero((layers[:, None, None] & active).reshape(-1))


def dense_columns(matrix, voxels: np.ndarray, whitened: np.ndarray, patches: int, chunk: int = 256) -> np.ndarray:
    """``A = W C P`` on ``voxels``, dense, float64, shape (patches x rank, voxels): column ``j`` is
    ``W C`` applied to every patch's transient of voxel ``j`` (``A[(p, m), j] = sum_t (W C)[m, t]
    P[(p, t), j]``). ``matrix`` is ``P`` (sparse, (patches x bins, voxels of the grid), in the units
    of the problem's data per unit of ``v``), ``whitened`` is ``W C`` (rank, bins)."""
    columns = matrix.tocsc()[:, voxels]
    bins = whitened.shape[1]
    out = np.empty((patches * whitened.shape[0], voxels.size))
    for start in range(0, voxels.size, chunk):
        part = columns[:, start:start + chunk].toarray().reshape(patches, bins, -1)
        out[:, start:start + chunk] = np.einsum("ptk,mt->pmk", part, whitened).reshape(out.shape[0], -1)
    return out


def normal_equations(columns: np.ndarray, data: np.ndarray, variance: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                          float, int]:
    """``(G, r, e, n)`` of the noise-weighted least squares (module docstring): ``G = A^T Sigma^-1
    A``, ``r = A^T Sigma^-1 b``, ``e = b^T Sigma^-1 b`` and ``n`` the data with weight. ``columns``
    (``A``) is weighted in place and then useless to the caller."""
    weight = lateral.inverse_variance(variance)
    root = np.sqrt(weight)
    columns *= root[:, None]
    target = root * data
    return columns.T @ columns, columns.T @ target, float(target @ target), int(np.count_nonzero(weight))


def chi2(gram: np.ndarray, rhs: np.ndarray, energy: float, v: np.ndarray) -> float:
    """``v^T G v - 2 r^T v + e``: the noise-weighted squared residual of ``v``."""
    return float(v @ gram @ v - 2 * rhs @ v + energy)


def _scaled_cholesky(gram: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(L, norms, used)``: ``D^-1 G D^-1 = L L^T`` on the voxels with a positive diagonal
    (``used``), ``D = diag(sqrt(G_jj))`` (``norms``), with the first of :data:`CHOLESKY_FLOORS`
    that lets it factor."""
    norms = np.sqrt(np.clip(np.diag(gram), 0.0, None))
    used = norms > 0
    scaled = gram[np.ix_(used, used)] / np.outer(norms[used], norms[used])
    for floor in CHOLESKY_FLOORS:
        try:
            factor, _ = cho_factor(scaled + floor * np.eye(len(scaled)), lower=True)
            return np.tril(factor), norms, used
        except LinAlgError:
            continue
    raise LinAlgError(f"the scaled Gram matrix does not factor even with a ridge of {CHOLESKY_FLOORS[-1]:g}")


def bounded_fit(gram: np.ndarray, rhs: np.ndarray, upper: float, factor=None) -> np.ndarray:
    """``argmin_{0 <= v <= upper} v^T G v - 2 r^T v``, exactly. With ``D = diag(sqrt(G_jj))`` and
    ``D^-1 G D^-1 = L L^T``, ``x = D v`` minimises ``||L^T x - L^-1 D^-1 r||^2`` over ``0 <= x <=
    upper sqrt(G_jj)``: bounded-variable least squares (BVLS) on a well-scaled triangle. Voxels no
    datum sees (``G_jj = 0``, so their row of ``G`` and ``r_j`` are 0) get 0. ``factor``: the
    :func:`_scaled_cholesky` of ``gram`` when the caller has it."""
    lower, norms, used = _scaled_cholesky(gram) if factor is None else factor
    target = solve_triangular(lower, rhs[used] / norms[used], lower=True)
    x = lsq_linear(lower.T, target, bounds=(0.0, upper * norms[used]), method="bvls").x
    v = np.zeros(gram.shape[0])
    v[used] = np.clip(x / norms[used], 0.0, upper)  # BVLS's bounds hold up to rounding
    return v


def layer_albedos(gram: np.ndarray, rhs: np.ndarray, layer: np.ndarray, mask: np.ndarray,
                  upper: float) -> np.ndarray:
    """Per layer, the albedo ``a_l`` in ``[0, upper]`` that fits best when layer ``l`` is ``mask`` at
    ``a_l``: ``v = B a`` with ``B[j, l] = 1`` where voxel ``j`` is in ``mask`` and in layer ``l``
    (``layer``: each voxel's layer, 0..L-1), so ``a = argmin a^T (B^T G B) a - 2 (B^T r)^T a``,
    bounded. An empty layer gets 0."""
    count = int(layer.max()) + 1
    basis = np.zeros((mask.size, count))
    basis[np.flatnonzero(mask), layer[mask]] = 1.0
    filled = basis.any(axis=0)
    albedo = np.zeros(count)
    if filled.any():
        albedo[filled] = bounded_fit((basis.T @ gram @ basis)[np.ix_(filled, filled)], (basis.T @ rhs)[filled], upper)
    return albedo


def binary_descent(gram: np.ndarray, rhs: np.ndarray, layer: np.ndarray, mask: np.ndarray, upper: float,
                   max_flips: int = 10_000) -> tuple[np.ndarray, np.ndarray, int]:
    """A binary drawing: each layer ``mask`` at one albedo (:func:`layer_albedos`), improved by the
    single-voxel flip that lowers ``v^T G v - 2 r^T v`` most, the albedos fitted again after each
    flip, until no flip lowers it at the current albedos (a local minimum: a flip rejected there
    might still pay once the albedos are fitted again).

    A flip changes voxel ``j`` by ``d``: minus its layer's albedo to empty it, plus that albedo to
    fill it, or, in a layer at albedo 0 (empty, or fitted to 0, which is then emptied), its own
    best value ``clip(-(G v - r)_j / G_jj, 0, upper)``. The objective changes by ``2 d (G v - r)_j +
    d^2 G_jj``, and fitting the albedos again can only lower it further, so it falls at every flip.
    Returns ``(mask, v, flips)``."""
    mask = mask.copy()
    diagonal = np.diag(gram)
    tolerance = 1e-9 * max(float(np.abs(rhs).max()), 1.0)
    for flips in range(max_flips + 1):
        albedo = layer_albedos(gram, rhs, layer, mask, upper)
        mask &= albedo[layer] > 0  # a layer at albedo 0 draws nothing: it is empty
        v = np.where(mask, albedo[layer], 0.0)
        gradient = gram @ v - rhs
        with np.errstate(divide="ignore", invalid="ignore"):
            own = np.clip(np.where(diagonal > 0, -gradient / diagonal, 0.0), 0.0, upper)
        step = np.where(mask, -albedo[layer], np.where(albedo[layer] > 0, albedo[layer], own))
        change = 2 * step * gradient + step * step * diagonal
        j = int(np.argmin(change))
        if change[j] >= -tolerance or flips == max_flips:
            return mask, v, flips
        mask[j] = ~mask[j]
    raise AssertionError("unreachable")


def noise_draws(gram: np.ndarray, rhs_truth: np.ndarray, upper: float, count: int, seed: int = 0,
                factor=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(fit_k, r_k)`` for ``count`` draws ``r_k = rhs_truth + D L z_k``, ``z_k ~ N(0, I)``, each
    fitted by :func:`bounded_fit` (module docstring: ``D L`` is a square root of ``G``, so the added
    term is distributed as ``A^T Sigma^-1 e_k``)."""
    lower, norms, used = _scaled_cholesky(gram) if factor is None else factor
    rng = np.random.default_rng(seed)
    fits = []
    for _ in range(count):
        rhs = rhs_truth.copy()
        rhs[used] += norms[used] * (lower @ rng.standard_normal(lower.shape[0]))
        fits.append((bounded_fit(gram, rhs, upper, (lower, norms, used)), rhs))
    return fits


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


def _arguments(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path, help="simulated capture store")
    parser.add_argument("--calibration", type=Path, required=True, help="its calibration store")
    parser.add_argument("--upper", type=float, default=1.0, help="bound of occupancy x albedo (default 1)")
    parser.add_argument("--binary", action="store_true",
                        help="also draw each layer as a mask at one albedo, from the truth's mask and from the fit")
    parser.add_argument("--noise-draws", type=int, default=0,
                        help="also fit this many draws of data the model makes from the truth with the capture's noise")
    parser.add_argument("--max-gb", type=float, default=4.0, help="refuse a dense A above this (GB, default 4)")
    parser.add_argument("--map", action="store_true", help="draw each layer: the truth beside the fit")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    if not args.upper > 0:
        raise SystemExit(f"--upper must be positive, got {args.upper}")
    if args.noise_draws < 0:
        raise SystemExit(f"--noise-draws must be 0 or more, got {args.noise_draws}")
    return args


def main(argv=None) -> dict:
    args = _arguments(argv)
    settings = ReconstructSettings()
    problem = load_problem(args.store, args.calibration, settings)
    store = open_store(args.store)
    paired = read_capture_inputs(store, open_store(args.calibration, "calibration"))
    grid = problem.grid
    truth_maps = lateral.scene_truth(store, grid)
    truth = truth_maps["reflectance"].astype(np.float64)
    voxels = layer_voxels(truth, problem.geometry.active_mask().reshape(grid.shape))
    data = np.asarray(problem.data, np.float64).reshape(-1)
    need_gb = 8e-9 * data.size * voxels.size
    if need_gb > args.max_gb:
        raise SystemExit(f"the dense A would take {need_gb:.2f} GB ({data.size} data x {voxels.size} voxels), above "
                         f"--max-gb {args.max_gb:g}")
    variance = lateral.data_variance(problem, store, paired, settings).reshape(-1)
    whitened, _ = lateral.whitened_correlation(problem, paired, settings)
    t0 = time.perf_counter()
    columns = dense_columns(lateral.flat_facet_matrix(problem), voxels, np.asarray(whitened, np.float64),
                            problem.geometry.n_pixels)
    gram, rhs, energy, n = normal_equations(columns, data, variance)
    del columns
    factor = _scaled_cholesky(gram)
    fit = bounded_fit(gram, rhs, args.upper, factor)
    seconds = time.perf_counter() - t0
    true_part = truth.reshape(-1)[voxels]
    scale = float(rhs @ true_part / (true_part @ gram @ true_part))
    scaled_truth = scale * true_part
    gap = fit - scaled_truth
    threshold, relative = default_detection(True)

    def scores(v) -> dict:
        volume = np.zeros(grid.size, np.float32)
        volume[voxels] = v
        metrics = compare(volume.reshape(grid.shape), grid, truth_maps["depth_m"], truth_maps["albedo"],
                          truth_maps["coverage"], threshold, relative)
        return {key: metrics[key] for key in ("recall_10cm", "false_positive_rate", "false_positive_outline_rate",
                                              "false_positive_far_rate", "depth_signed_median_m")}

    plane = grid.shape[1] * grid.shape[2]
    out = {"store": str(args.store), "layers": [int(z) for z in np.unique(voxels // plane)],
           "voxels": int(voxels.size), "data": n, "upper": args.upper, "seconds": seconds,
           "fit_chi2_per_datum": chi2(gram, rhs, energy, fit) / n, "truth_scale": scale,
           "truth_chi2_per_datum": chi2(gram, rhs, energy, scaled_truth) / n,
           "truth_missing_from_layers": float(truth.sum() - true_part.sum()),
           "data_distance_chi2": float(gap @ gram @ gap), "volume_l1_distance": float(np.abs(gap).sum()),
           "truth_mass": float(scaled_truth.sum()), "fit_mass": float(fit.sum()),
           "overlap_mass": float(np.minimum(fit, scaled_truth).sum()), **scores(fit)}
    print(f"{voxels.size} voxels on layers {out['layers']}, {n} data, fitted in {seconds:.1f} s (0 <= v <= "
          f"{args.upper:g}, P of flat facets, weights 1 / sigma^2)")
    print(f"chi^2 per datum: the fit {out['fit_chi2_per_datum']:.4f}, the truth {out['truth_chi2_per_datum']:.4f} "
          f"(at its best scale {scale:.4f}); the fit is lower by "
          f"{(out['truth_chi2_per_datum'] - out['fit_chi2_per_datum']) * n:.1f}")
    print(f"fit against the truth: chi^2 distance in the data {out['data_distance_chi2']:.1f}; masses: the truth "
          f"{out['truth_mass']:.1f}, the fit {out['fit_mass']:.1f}, shared {out['overlap_mass']:.1f}")
    print(f"the fit at the default detection (absolute {threshold:g}): recall {out['recall_10cm']:.3f}, false "
          f"positives {out['false_positive_rate']:.3f} (outline {out['false_positive_outline_rate']:.3f}, far "
          f"{out['false_positive_far_rate']:.3f})")
    layer = np.searchsorted(out["layers"], voxels // plane)
    true_mask = truth_maps["occupancy"].reshape(-1)[voxels] >= OCCUPIED_COVERAGE

    def drawings(data_rhs, data_energy, data_fit) -> dict:
        """The binary drawings (module docstring) on data ``(r, e)`` whose bounded fit is ``data_fit``."""
        rows = {}
        for name, start in (("the truth's mask", true_mask), (f"the fit's voxels above {args.upper / 2:g}",
                                                              data_fit > args.upper / 2)):
            start_v = np.where(start, layer_albedos(gram, data_rhs, layer, start, args.upper)[layer], 0.0)
            mask, v, flips = binary_descent(gram, data_rhs, layer, start, args.upper)
            rows[name] = {"start_voxels": int(start.sum()),
                          "start_chi2_per_datum": chi2(gram, data_rhs, data_energy, start_v) / n, "flips": flips,
                          "voxels": int(mask.sum()), "chi2_per_datum": chi2(gram, data_rhs, data_energy, v) / n,
                          "albedos": [float(a) for a in layer_albedos(gram, data_rhs, layer, mask, args.upper)],
                          "differs_from_truth_mask": int((mask != true_mask).sum()), **scores(v)}
        return rows

    def print_drawings(rows: dict) -> None:
        for name, row in rows.items():
            print(f"binary drawing from {name} ({row['start_voxels']} voxels): {row['flips']} flips, chi^2 "
                  f"per datum {row['chi2_per_datum']:.4f} at albedos {', '.join(f'{a:.3f}' for a in row['albedos'])}, "
                  f"{row['differs_from_truth_mask']} voxels off the true mask; recall {row['recall_10cm']:.3f}, "
                  f"false positives {row['false_positive_rate']:.3f}")

    if args.noise_draws:
        out["noise_draws"] = []
        for k, (drawn_fit, drawn_rhs) in enumerate(noise_draws(gram, gram @ scaled_truth, args.upper,
                                                               args.noise_draws, factor=factor)):
            # chi^2 differences between volumes need only G and r_k; the energy term (0 here) is
            # not known for drawn data, so their binary rows' chi^2 per datum are relative
            gain = chi2(gram, drawn_rhs, 0.0, scaled_truth) - chi2(gram, drawn_rhs, 0.0, drawn_fit)
            row = {"gain_chi2": gain, "overlap_mass": float(np.minimum(drawn_fit, scaled_truth).sum()),
                   **scores(drawn_fit)}
            print(f"draw {k}: data from the model and the truth with the capture's noise: the fit is {gain:.1f} "
                  f"below the truth; shared mass {row['overlap_mass']:.1f}; recall {row['recall_10cm']:.3f}, false "
                  f"positives {row['false_positive_rate']:.3f}")
            if args.binary:
                row["binary"] = drawings(drawn_rhs, 0.0, drawn_fit)
                first, second = row["binary"].values()
                print(f"  binary drawings: the one from the fit is "
                      f"{(first['chi2_per_datum'] - second['chi2_per_datum']) * n:.1f} below the one from the truth's "
                      f"mask (recall {first['recall_10cm']:.3f} / {second['recall_10cm']:.3f}, false positives "
                      f"{first['false_positive_rate']:.3f} / {second['false_positive_rate']:.3f})")
            out["noise_draws"].append(row)
    if args.binary:
        out["binary"] = drawings(rhs, energy, fit)
        print_drawings(out["binary"])
    if args.map:
        volume = np.zeros(grid.size)
        volume[voxels] = fit
        print(layer_map(truth, volume.reshape(grid.shape)))
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
