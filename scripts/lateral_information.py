"""How far apart the data put the true scene and its lateral perturbations, in units of the noise.

Usage (from the repository root, after ``make demo`` or ``make setup``):

    .venv/bin/python scripts/lateral_information.py run/capture.zarr --calibration run/calib.zarr \
        [--volume run/volume.zarr ...] [--json OUT.json]

A simulated capture (or transient) store knows its scene. The script builds the data term that
``reconstruct`` fits with its defaults (``W C P`` with a calibration, ``P`` for a transient), puts
the true volume ``v`` (its ``reflectance``: occupancy times albedo, partly covered columns
included, :func:`nlospipe.scenes.truth.ground_truth`) through
it, and for each perturbed volume ``u`` (the truth shifted by one or two columns along x or y,
grown or shrunk by one column, given a one-column halo of 0.3 of its albedo, blurred laterally)
prints

.. math::

    \\Delta\\chi^2(u) = \\frac{\\| s A u - s A v \\|^2}{\\sigma^2}, \\qquad
    \\sigma^2 = \\frac{\\min_s \\| s A v - b \\|^2}{N},

at the truth's scale ``s`` and at ``u``'s own best scale. ``sigma^2`` is the truth's residual
energy per datum: the noise plus whatever the model does not explain, so it is an upper bound of
the noise variance and every ``Delta chi^2`` is a lower bound of how well the data tell ``u`` from
the truth. It is the expected gain in ``||A x - b||^2 / sigma^2`` from the truth over ``u``: about
1 is within the noise, 25 is five standard deviations. ``--volume`` adds reconstructions to the
table (their ``Delta chi^2`` at their best scale says how far from the data-consistent set their
priors put them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import ndimage

from nlospipe.reconstruction.problem import ReconstructSettings, load_problem
from nlospipe.scenes.catalog import build_scene
from nlospipe.scenes.truth import ground_truth
from nlospipe.stores.store import open_store

HALO_SHARE = 0.3
"""Value of the halo perturbation, as a share of the truth's albedo beside it."""

BLUR_COLUMNS = (0.7, 1.5)
"""Standard deviations (columns) of the lateral Gaussian blurs."""


def true_volume(store, grid) -> np.ndarray:
    """Occupancy times albedo (grid shape, float32) of the scene a simulated store was made of."""
    settings = store.settings
    if "scene" not in settings:
        raise SystemExit(f"{store.path}: not a simulated store (it names no scene); the script needs its truth volume")
    box = store.rig["volume"]
    seed = settings.get("seed", 0)
    truth = ground_truth(build_scene(settings["scene"], box["min_corner"], box["max_corner"], seed), grid, seed)
    return truth["reflectance"]


def perturbations(volume: np.ndarray):
    """``(name, u)`` for every lateral perturbation of the module docstring."""
    occupied = volume > 0
    albedo = volume.max(axis=0, keepdims=True)  # each column's albedo, for the grown shape
    cross = np.zeros((1, 3, 3), bool)
    cross[0] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    for axis, name in ((2, "x"), (1, "y")):
        for step in (1, -1, 2):
            yield f"shifted {step:+d} column{'s' if abs(step) > 1 else ''} in {name}", np.roll(volume, step, axis=axis)
    grown = ndimage.binary_dilation(occupied, cross)
    spread = ndimage.grey_dilation(np.broadcast_to(albedo, volume.shape), footprint=cross)
    yield "grown by one column", np.where(occupied, volume, np.where(grown, spread, 0.0)).astype(np.float32)
    yield "shrunk by one column", np.where(ndimage.binary_erosion(occupied, cross), volume, 0.0).astype(np.float32)
    halo = grown & ~occupied
    haloed = volume + HALO_SHARE * np.where(halo, spread, 0.0)
    yield f"a halo of {HALO_SHARE:g} of the albedo", haloed.astype(np.float32)
    for sigma in BLUR_COLUMNS:
        yield f"blurred laterally, sigma {sigma:g} column", ndimage.gaussian_filter(volume, (0, sigma, sigma))


def distances(forward, data: np.ndarray, truth: np.ndarray, candidates) -> tuple[dict, list[dict]]:
    """The noise estimate and one row per candidate ``(name, u)`` (module docstring)."""
    b = np.asarray(data, np.float64).ravel()
    at = forward(truth)
    scale = float(at @ b / (at @ at))
    sigma2 = float(np.sum((scale * at - b) ** 2)) / b.size
    head = {"data": int(b.size), "truth_scale": scale, "sigma2": sigma2,
            "truth_relative_residual": float(np.sqrt(sigma2 * b.size) / np.linalg.norm(b)),
            "truth_signal": float(np.sum((scale * at) ** 2) / sigma2)}
    rows = []
    for name, u in candidates:
        au = scale * forward(u)
        own = float(au @ (scale * at) / (au @ au)) if np.any(au) else 0.0
        rows.append({"perturbation": name, "columns": int((np.asarray(u).max(axis=0) > 0).sum()),
                     "dchi2_truth_scale": float(np.sum((au - scale * at) ** 2) / sigma2),
                     "dchi2_best_scale": float(np.sum((own * au - scale * at) ** 2) / sigma2), "best_scale": own})
    return head, rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path, help="simulated capture or transient store")
    parser.add_argument("--calibration", type=Path, default=None, help="calibration store (for a capture)")
    parser.add_argument("--volume", type=Path, action="append", default=[], help="volume store to add to the table")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    problem = load_problem(args.store, args.calibration, ReconstructSettings())
    shape = problem.grid.shape

    def forward(volume):
        return problem.data_op.forward(np.asarray(volume, np.float32).reshape(shape)).astype(np.float64).ravel()

    truth = true_volume(open_store(args.store), problem.grid)
    candidates = list(perturbations(truth))
    candidates += [(str(path), open_store(path, "volume").array("volume")) for path in args.volume]
    head, rows = distances(forward, problem.data, truth, candidates)
    print(f"{head['data']} data, truth: relative residual {head['truth_relative_residual']:.4f}, "
          f"||s A v||^2 / sigma^2 = {head['truth_signal']:.0f}, {int((truth.max(axis=0) > 0).sum())} columns")
    print(f"{'perturbation':44s} {'columns':>7s} {'dchi2 (truth scale)':>20s} {'dchi2 (own scale)':>18s}")
    for row in rows:
        print(f"{row['perturbation']:44s} {row['columns']:7d} {row['dchi2_truth_scale']:20.1f} "
              f"{row['dchi2_best_scale']:18.1f}")
    out = {"store": str(args.store), **head, "rows": rows}
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
