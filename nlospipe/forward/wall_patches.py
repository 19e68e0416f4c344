"""Wall patches: the camera's valid pixels binned into the wall points the model uses.

Neighbouring valid pixels are binned into square patches of ``bin x bin`` pixels (the
paper's Fig. 1a patches ``w``). A patch's data is the mean over its usable pixels and its
wall point the mean of their wall points. Binning is exact to first order (the model is
smooth across a patch) and averages noise; :func:`auto_bin` picks the largest bin whose patch is
at most one voxel wide: across such a patch the path to a voxel changes by well under
one time bin (a 5 cm patch changes it by at most ~2 cm of the 10 cm bin on the paper rig).

The camera's ``cos^4`` fall-off (:func:`nlospipe.forward.radiometry.vignetting`) is a known
per-pixel gain (:func:`pixel_gain`); data are divided by it before binning, so ``P`` needs no
pixel factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import NlosError, SettingsError
from nlospipe.forward.radiometry import vignetting
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import WallMap, wall_map


@dataclass(frozen=True)
class WallPatches:
    """Valid pixels grouped into patches.

    ``label`` (N,) patch index of each valid pixel (row-major order of the valid mask);
    ``points``/``normals`` (B, 3) patch wall points and unit normals; ``bin_px`` patch side.
    """

    label: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    bin_px: int

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    def average(self, data: np.ndarray, usable: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mean of ``data`` (N, ...) over each patch's usable pixels; returns (B, ...) and the pixel counts (B,)."""
        usable = np.ones(data.shape[0], bool) if usable is None else usable
        counts = np.bincount(self.label[usable], minlength=self.count).astype(np.float64)
        flat = data[usable].reshape(int(usable.sum()), -1).astype(np.float64)
        sums = np.zeros((self.count, flat.shape[1]))
        np.add.at(sums, self.label[usable], flat)
        with np.errstate(invalid="ignore", divide="ignore"):
            means = sums / counts[:, None]
        means[counts == 0] = 0.0
        return means.reshape((self.count,) + data.shape[1:]), counts


def pixel_footprint_m(rig: Rig, wall: WallMap | None = None) -> float:
    """Median distance between horizontally neighbouring pixels' wall points (of ``wall``, default the
    rig's wall map), metres."""
    points = (wall or wall_map(rig)).points
    for axis in (1, 0):  # horizontal neighbours, else vertical ones (a map with every other column)
        steps = np.linalg.norm(np.diff(points, axis=axis), axis=-1)
        steps = steps[np.isfinite(steps) & (steps > 0)]
        if steps.size:
            return float(np.median(steps))
    raise NlosError("the wall map has no two neighbouring pixels with wall points; pass --pixel-bin")


def largest_bin(rig: Rig) -> int:
    """The largest patch side (pixels) that leaves more than one patch along the camera's longer side."""
    camera = rig.settings.camera
    return max(1, max(camera.width_px, camera.height_px) // 2)


def auto_bin(rig: Rig, voxel_size_m: float, wall: WallMap | None = None) -> int:
    """Largest patch side (pixels) whose wall patch is at most one voxel wide (at least 1, at most
    :func:`largest_bin`: a small grid of wall points is not binned into a single patch)."""
    return min(largest_bin(rig), max(1, int(np.floor(voxel_size_m / pixel_footprint_m(rig, wall)))))


def wall_patches(rig: Rig, pixel_index: np.ndarray, wall_points: np.ndarray, wall_normals: np.ndarray,
                 bin_px: int) -> WallPatches:
    """Group the valid pixels (``pixel_index`` (N, 2) rows/cols, with their wall points) into patches."""
    if bin_px < 1:
        raise SettingsError("pixel bin must be at least 1")
    camera = rig.settings.camera
    if bin_px > largest_bin(rig):
        raise SettingsError(f"--pixel-bin {bin_px} leaves at most one wall patch per image row or column of the "
                            f"{camera.width_px} x {camera.height_px} px camera, which resolves nothing; use at most "
                            f"{largest_bin(rig)}")
    width = camera.width_px
    block = (pixel_index[:, 0] // bin_px) * ((width + bin_px - 1) // bin_px) + pixel_index[:, 1] // bin_px
    blocks, label = np.unique(block, return_inverse=True)
    counts = np.bincount(label).astype(float)
    points = np.zeros((len(blocks), 3))
    normals = np.zeros((len(blocks), 3))
    np.add.at(points, label, wall_points)
    np.add.at(normals, label, wall_normals)
    points /= counts[:, None]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return WallPatches(label.astype(np.int64), points, normals, bin_px)


def pixel_gain(rig: Rig, pixel_index: np.ndarray) -> np.ndarray:
    """The known per-pixel gain (cos^4 fall-off) of the valid pixels, (N,)."""
    return vignetting(rig)[pixel_index[:, 0], pixel_index[:, 1]]


def valid_pixels(rig: Rig, wall: WallMap | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row/column (N, 2), wall points (N, 3) and normals (N, 3) of the valid pixels of ``wall``
    (default: the rig's wall map)."""
    wall = wall or wall_map(rig)
    rows, cols = np.nonzero(wall.valid)
    return np.stack([rows, cols], axis=1), wall.valid_points(), wall.valid_normals()
