"""How well our forward model explains an independent render when it is given the true surface.

Usage (from the repository root, after ``make setup``):

    .venv/bin/python scripts/model_residual.py ../shared/validation/letters.hdf5 [--substeps 1,5] [--blur-cm 0,1]

For each depth sampling (``--substeps``: depth steps per 5 cm voxel) the script imports the file,
builds P on the whole grid (no data support, so nothing is decided by the data), puts the ground
truth into the volume (every 1 cm truth sample adds its albedo times its share of the column's face
area, split linearly between the two nearest depth samples) and prints the relative residual
``||s P v_true - b|| / ||b||`` at the best scale ``s``, also after a Gaussian time blur of
``--blur-cm`` (standard deviation, cm of path) applied to both. A low residual says the model can
explain the data; the residual of the reconstruction itself is in the volume store.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.reconstruction.problem import ReconstructSettings, load_problem, time_blur_matrix
from nlospipe.stages.interchange import import_tal
from nlospipe.stages.validation import VOLUME, VOXEL_M


def true_volume(truth_path: Path, grid) -> np.ndarray:
    """The truth map as a volume on ``grid`` (see the module docstring)."""
    truth = np.load(truth_path)
    x, y, z = grid.axes
    dx, dy, dz = grid.voxel_size
    xs, ys = np.meshgrid(truth["x_m"], truth["y_m"])
    depth, albedo = truth["depth_m"], truth["albedo"]
    occupied = np.isfinite(depth)
    sample_area = float(np.diff(truth["x_m"][:2])[0] * np.diff(truth["y_m"][:2])[0])
    ix = np.floor((xs[occupied] - (x[0] - dx / 2)) / dx).astype(int)
    iy = np.floor((ys[occupied] - (y[0] - dy / 2)) / dy).astype(int)
    f = (depth[occupied] - z[0]) / dz
    k0 = np.floor(f).astype(int)
    frac = f - k0
    weight = albedo[occupied] * sample_area / (dx * dy)
    volume = np.zeros(grid.shape)
    for k, share in ((k0, 1 - frac), (k0 + 1, frac)):
        inside = (k >= 0) & (k < len(z)) & (ix >= 0) & (ix < len(x)) & (iy >= 0) & (iy < len(y))
        np.add.at(volume, (k[inside], iy[inside], ix[inside]), (weight * share)[inside])
    return volume.astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("capture", type=Path)
    parser.add_argument("--substeps", default="1,5")
    parser.add_argument("--blur-cm", default="0,1")
    args = parser.parse_args()
    truth = args.capture.with_name(args.capture.stem + ".truth.npz")
    with tempfile.TemporaryDirectory() as folder:
        store = Path(folder) / "t.zarr"
        import_tal(args.capture, store, VOLUME, VOXEL_M, truth)
        for substeps in (int(s) for s in args.substeps.split(",")):
            settings = replace(ReconstructSettings(), depth_substeps=substeps, data_support="off")
            problem = load_problem(store, None, settings)
            model = problem.data_op.forward(true_volume(truth, problem.grid)).astype(np.float64)
            data = problem.data.astype(np.float64)
            for blur in (float(b) for b in args.blur_cm.split(",")):
                m, d = model, data
                if blur > 0:
                    step_ns = float(problem.info["time_step_ns"])
                    bins = np.arange(data.shape[1]) * step_ns
                    g = time_blur_matrix(bins, 2.3548 * blur / 100 / C_LIGHT_M_PER_NS)
                    m, d = model @ g.T, data @ g.T
                scale = float((m * d).sum() / (m * m).sum())
                residual = float(np.linalg.norm(scale * m - d) / np.linalg.norm(d))
                print(f"{args.capture.stem}: depth step {problem.grid.voxel_size[2] * 100:.1f} cm, blur {blur:g} cm: "
                      f"relative residual {residual:.3f} (scale {scale:.3g})")
            del problem


if __name__ == "__main__":
    main()
