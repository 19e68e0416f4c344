"""A ground-truth file (``--truth FILE.npz``: ``x_m``, ``y_m``, ``depth_m``, ``albedo``) on a volume's columns."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError
from nlospipe.grid import VoxelGrid
from nlospipe.rig.config import Rig


def truth_on_grid(x_m: np.ndarray, y_m: np.ndarray, depth_m: np.ndarray, albedo: np.ndarray,
                  grid: VoxelGrid) -> dict[str, np.ndarray]:
    """Ground-truth maps on the grid's (y, x) columns from a sampled depth map (indexed [y, x]).

    ``depth_m`` and ``albedo`` of a column: those of the truth sample nearest its centre (NaN and 0
    where that sample is empty); ``coverage``: the fraction of the samples inside the column that
    are occupied; ``occupancy`` (z, y, x): the fraction of them whose surface lies in each voxel.
    """
    x_m, y_m = np.asarray(x_m, np.float64), np.asarray(y_m, np.float64)
    depth_m = np.asarray(depth_m, np.float64)
    albedo = np.asarray(albedo, np.float64)
    nz, ny, nx = grid.shape
    dx, dy, dz = grid.voxel_size
    ox, oy, oz = grid.origin
    xs, ys, _ = grid.axes
    near_x = np.abs(x_m[None, :] - xs[:, None]).argmin(axis=1)
    near_y = np.abs(y_m[None, :] - ys[:, None]).argmin(axis=1)
    depth = depth_m[np.ix_(near_y, near_x)]
    occupied = np.isfinite(depth_m)
    out_albedo = np.where(np.isfinite(depth), albedo[np.ix_(near_y, near_x)], 0.0)
    col_x = np.floor((x_m - (ox - dx / 2)) / dx + 1e-9).astype(np.int64)
    col_y = np.floor((y_m - (oy - dy / 2)) / dy + 1e-9).astype(np.int64)
    inside = ((col_y >= 0) & (col_y < ny))[:, None] & ((col_x >= 0) & (col_x < nx))[None, :]
    cy, cx = np.broadcast_arrays(col_y[:, None], col_x[None, :])
    column = np.where(inside, cy * nx + cx, 0)
    samples = np.bincount(column[inside], minlength=ny * nx).astype(np.float64)
    hits = np.bincount(column[inside & occupied], minlength=ny * nx).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        coverage = np.where(samples > 0, hits / samples, np.isfinite(depth).ravel().astype(float))
    occupancy = np.zeros(nz * ny * nx)
    used = inside & occupied
    iz = np.rint((depth_m[used] - oz) / dz).astype(np.int64)
    in_z = (iz >= 0) & (iz < nz)
    voxel = iz[in_z] * ny * nx + column[used][in_z]
    share = 1.0 / samples[column[used][in_z]]
    occupancy += np.bincount(voxel, share, nz * ny * nx)
    return {"depth_m": depth.astype(np.float32), "albedo": out_albedo.astype(np.float32),
            "coverage": coverage.reshape(ny, nx).astype(np.float32),
            "occupancy": np.minimum(occupancy, 1.0).reshape(nz, ny, nx).astype(np.float32)}


TRUTH_FILE_ARRAYS = ("x_m", "y_m", "depth_m", "albedo")
"""The arrays a ``--truth`` file (numpy ``.npz``) must hold."""


def load_truth_file(path: str | Path, rig: Rig, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """A ``--truth`` ``.npz`` (:data:`TRUTH_FILE_ARRAYS`) on ``grid``'s columns (:func:`truth_on_grid`),
    checked against the rig's wall (depths are distances from z = 0) and the grid's extent."""
    path = Path(path)
    label = f"truth file {str(path)!r}"
    if not path.is_file():
        raise NlosError(f"{label} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise NlosError(f"{label} holds a single array, not an .npz archive of "
                                f"{', '.join(TRUTH_FILE_ARRAYS)}")
            missing = [name for name in TRUTH_FILE_ARRAYS if name not in data.files]
            if missing:
                raise NlosError(f"{label} lacks the array(s) {', '.join(missing)} (it needs "
                                f"{', '.join(TRUTH_FILE_ARRAYS)}; it holds {', '.join(data.files) or 'none'})")
            x_m, y_m, depth, albedo = (np.asarray(data[k], np.float64) for k in TRUTH_FILE_ARRAYS)
    except (OSError, ValueError, EOFError) as exc:
        raise NlosError(f"{label} is not a readable .npz archive (numpy.savez of "
                        f"{', '.join(TRUTH_FILE_ARRAYS)})") from exc
    if x_m.ndim != 1 or y_m.ndim != 1 or depth.shape != (len(y_m), len(x_m)) or albedo.shape != depth.shape:
        raise NlosError(f"{label}: depth_m and albedo must be (len(y_m), len(x_m)) = ({len(y_m)}, {len(x_m)}), "
                        f"got {depth.shape} and {albedo.shape}")
    wall = rig.settings.wall
    if wall.normal[2] < math.cos(math.radians(0.5)) or abs(wall.origin[2]) > 1e-3:
        raise NlosError(f"{label}: its depths are distances from the wall z = 0; this capture's wall is not "
                        f"the plane z = 0 (fitted normal {np.round(wall.normal, 4).tolist()})")
    xs, ys, _ = grid.axes
    half_x = 0.5 * float(np.median(np.diff(x_m))) if len(x_m) > 1 else 0.0
    half_y = 0.5 * float(np.median(np.diff(y_m))) if len(y_m) > 1 else 0.0
    if (xs.min() < x_m.min() - half_x or xs.max() > x_m.max() + half_x
            or ys.min() < y_m.min() - half_y or ys.max() > y_m.max() + half_y):
        raise NlosError(f"{label} covers x [{x_m.min():.3f}, {x_m.max():.3f}] and y [{y_m.min():.3f}, "
                        f"{y_m.max():.3f}] m, but the volume's columns reach x [{xs.min():.3f}, {xs.max():.3f}] "
                        f"and y [{ys.min():.3f}, {ys.max():.3f}] m")
    finite = depth[np.isfinite(depth)]
    zs = grid.axes[2]
    z_lo, z_hi = float(zs.min()) - 0.5 * grid.voxel_size[2], float(zs.max()) + 0.5 * grid.voxel_size[2]
    if finite.size and not np.any((finite >= z_lo) & (finite <= z_hi)):
        raise NlosError(f"{label} puts no surface inside the volume box: its depths span {finite.min():.4g}-"
                        f"{finite.max():.4g}, the box's z {z_lo:.4g}-{z_hi:.4g} m. Its arrays are in metres "
                        f"(x_m, y_m, depth_m); a file in another unit, or of another scene, scores nothing")
    return truth_on_grid(x_m, y_m, depth, albedo, grid)
