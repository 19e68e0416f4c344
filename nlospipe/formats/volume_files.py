"""The reconstructed volume in the formats image viewers open to scale: OME-Zarr and ImageJ TIFF.

Both hold ``v`` (the generalised albedo, float32) on the volume's grid with axes ``z, y, x``
(``z`` the distance from the wall, ``y`` up, ``x`` to the right, as the volume store keeps them)
and the voxel size in metres, so napari (OME-Zarr) and Fiji/ImageJ (TIFF) show the volume to
scale and at its place:

* ``volume.ome.zarr``: one resolution level written by ome-zarr-py (OME-Zarr 0.5 on zarr 3),
  axes ``z, y, x`` of type ``space`` in ``meter``, a ``scale`` transform of the voxel edges and a
  ``translation`` to the first voxel's centre (m);
* ``volume.tif``: an ImageJ hyperstack (one page per depth slice, ``axes = ZYX``), the lateral
  voxel edges as the TIFF resolution (pixels per metre), ``spacing`` the depth step, ``unit``
  ``m``. ImageJ has no origin field; the first voxel's centre is in the ImageJ ``info`` text.

Rows are written as stored (row 0 the smallest ``y``); the 2-D figures of ``render`` flip them so
that up is up, which a viewer of a 3-D volume does with its own axis controls.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from nlospipe.grid import VoxelGrid

OME_ZARR_NAME = "volume.ome.zarr"
IMAGEJ_NAME = "volume.tif"


def _spacing(grid: VoxelGrid) -> tuple[float, float, float]:
    """Voxel edges (z, y, x), metres."""
    dx, dy, dz = (float(v) for v in grid.voxel_size)
    return dz, dy, dx


def _origin(grid: VoxelGrid) -> tuple[float, float, float]:
    """The first voxel's centre (z, y, x), metres."""
    x, y, z = grid.axes
    return float(z[0]), float(y[0]), float(x[0])


def write_ome_zarr(volume: np.ndarray, grid: VoxelGrid, path: str | Path) -> Path:
    """Write ``volume`` (z, y, x) as a one-level OME-Zarr image at ``path`` (module docstring);
    written beside and renamed into place, so an interrupted write leaves the previous one."""
    import zarr
    from ome_zarr.writer import write_image

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    dz, dy, dx = _spacing(grid)
    try:
        # one level (no pyramid: the volume is small); the writer sets the scale, the origin is added
        # to its metadata after (ome-zarr 0.18 writes a zero translation and takes none)
        write_image(np.ascontiguousarray(volume, np.float32), str(tmp), scale_factors=[], axes="zyx",
                    scale={"z": dz, "y": dy, "x": dx}, axes_units={"z": "meter", "y": "meter", "x": "meter"},
                    name="nlospipe volume")
        group = zarr.open_group(str(tmp), mode="r+")
        ome = dict(group.attrs["ome"])
        for dataset in ome["multiscales"][0]["datasets"]:
            dataset["coordinateTransformations"] = [{"type": "scale", "scale": [dz, dy, dx]},
                                                    {"type": "translation", "translation": list(_origin(grid))}]
        group.attrs["ome"] = ome
        if path.exists():
            shutil.rmtree(path)
        tmp.rename(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def write_imagej_tiff(volume: np.ndarray, grid: VoxelGrid, path: str | Path, info: str = "") -> Path:
    """Write ``volume`` (z, y, x) as an ImageJ hyperstack TIFF at ``path`` (module docstring)."""
    import tifffile

    path = Path(path)
    dz, dy, dx = _spacing(grid)
    z0, y0, x0 = _origin(grid)
    text = (f"nlospipe volume v (generalised albedo); axes z, y, x in metres; first voxel centre "
            f"z={z0:.6g} y={y0:.6g} x={x0:.6g}. {info}").strip()
    tmp = path.with_name(f".{path.name}.tmp")
    tifffile.imwrite(tmp, np.ascontiguousarray(volume, np.float32), imagej=True, resolution=(1.0 / dx, 1.0 / dy),
                     metadata={"axes": "ZYX", "spacing": dz, "unit": "m", "Info": text})
    tmp.replace(path)
    return path
