"""``render``: depth and albedo figures of a volume store (TIFF, PNG) and the surface as a PLY point cloud.

Files written into the output folder:

=======================  =================================================================
``depth_peak.tif``       float32, metres from the wall; NaN where no depth is confident
``depth_expected.tif``   float32, metres; the column read as an occupancy probability
``albedo.tif``           float32, albedo x covered fraction (unitless on a calibrated rig, the
                         input's arbitrary units for imported data); 0 where not confident
``confidence.tif``       float32, the column's peak value
``depth_peak.png``       figure with a colour bar in metres; unconfident columns grey
``depth_expected.png``   same for the expected depth
``albedo.png``           albedo figure, unconfident columns grey
``surface.ply``          ASCII PLY: x, y, z (metres) and albedo of every confident column
``volume.ome.zarr``      the whole volume ``v`` (z, y, x) as OME-Zarr, to scale in metres (napari)
``volume.tif``           the same as an ImageJ hyperstack with the voxel size (Fiji)
=======================  =================================================================

The last two are :mod:`nlospipe.formats.volume_files`'s.

Images are (y, x) with y up (row 0 at the top is the largest y), x to the right, as seen
from the wall looking into the hidden volume.

All files are written into a hidden folder inside the output first and swapped in all together
once every one is complete (:func:`nlospipe.stores.file_set.write_file_set`, Ctrl-C and SIGTERM
held back during the renames), so an interrupted ``render`` leaves the output folder with every
old figure or every new one. Hidden folders a killed render left (``.render-*``) are removed by
the next. The output may not be an nlospipe store (figures written into one would damage it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nlospipe.errors import OutputExistsError, StoreError
from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.surface import SurfaceMaps, check_detection, surface_maps, volume_detection
from nlospipe.stores.file_set import write_file_set
from nlospipe.stores.store import holds_store_record, open_store

FILES = ("depth_peak.tif", "depth_expected.tif", "albedo.tif", "confidence.tif", "depth_peak.png",
         "depth_expected.png", "albedo.png", "surface.ply", "volume.ome.zarr", "volume.tif")


def _image(map_yx: np.ndarray) -> np.ndarray:
    """(y, x) map as an image with y up."""
    return np.ascontiguousarray(map_yx[::-1])


def _figure(path: Path, image: np.ndarray, mask: np.ndarray, grid: VoxelGrid, label: str, title: str,
            limits: tuple[float, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, y, _ = grid.axes
    dx, dy, _ = grid.voxel_size
    extent = (x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2)
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.6")
    shown = np.where(mask, image, np.nan)
    fig, ax = plt.subplots(figsize=(5.2, 4.4), dpi=120)
    im = ax.imshow(shown, cmap=cmap, extent=extent, vmin=limits[0], vmax=limits[1], interpolation="nearest")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label=label)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_ply(path: Path, maps: SurfaceMaps, grid: VoxelGrid) -> int:
    """ASCII PLY of the confident columns (x, y, z in metres, albedo); returns the point count."""
    x, y, _ = grid.axes
    rows, cols = np.nonzero(maps.detected)
    lines = [f"{x[c]:.4f} {y[r]:.4f} {maps.peak_depth_m[r, c]:.4f} {maps.albedo[r, c]:.5g}"
             for r, c in zip(rows, cols)]
    header = ["ply", "format ascii 1.0", "comment nlospipe surface: strongest peak per column",
              f"element vertex {len(lines)}", "property float x", "property float y", "property float z",
              "property float albedo", "end_header"]
    path.write_text("\n".join(header + lines) + "\n")
    return len(lines)


def render(volume_path: str | Path, output_dir: str | Path, threshold: float | None = None,
           overwrite: bool = False, relative: float | None = None) -> tuple[list[Path], SurfaceMaps]:
    """Write the figures of a volume store into ``output_dir`` (see the module docstring); detection
    with the absolute ``threshold`` or the ``relative`` one when given, else the volume's default
    (:func:`nlospipe.reconstruction.surface.volume_detection`). Returns the files and the maps."""
    check_detection(threshold, relative)
    store = open_store(volume_path, "volume")
    grid = VoxelGrid.from_dict(store.metadata["grid"])
    out = Path(output_dir)
    if holds_store_record(out):
        raise StoreError(f"{str(out)!r} is an nlospipe store; render writes its figures into a folder of their own, "
                         f"so choose another -o")
    if out.exists() and not out.is_dir():
        raise StoreError(f"{str(out)!r} is a file; render writes its figures into a folder, so choose another -o")
    existing = [name for name in FILES if (out / name).exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"{str(out)!r} already holds {', '.join(existing)}; pass --overwrite to replace them")
    maps = write_file_set(out, "render", lambda staging: (
        _write_figures(store, volume_path, grid, staging, threshold, relative), FILES))
    return [out / name for name in FILES], maps


def _write_figures(store, volume_path, grid: VoxelGrid, out: Path, threshold: float | None,
                   relative: float | None) -> SurfaceMaps:
    """Every file of :data:`FILES` into the (empty) folder ``out``; returns the maps."""
    import tifffile

    maps = surface_maps(store.array("volume"), grid, *volume_detection(store, threshold, relative))
    z = grid.axes[2]
    depth_limits = (float(z[0]), float(z[-1]))
    peak = np.where(maps.detected, maps.peak_depth_m, np.nan).astype(np.float32)
    albedo = np.where(maps.detected, maps.albedo, 0.0).astype(np.float32)
    meta = {"threshold": maps.threshold, "volume": str(volume_path), "volume_id": store.id}
    for name, data in (("depth_peak.tif", peak), ("depth_expected.tif", maps.expected_depth_m),
                       ("albedo.tif", albedo), ("confidence.tif", maps.confidence)):
        tifffile.imwrite(out / name, _image(data), metadata=meta)
    confident = _image(maps.detected)
    anything = np.ones_like(confident)
    _figure(out / "depth_peak.png", _image(maps.peak_depth_m), confident, grid, "depth from wall (m)",
            "depth of the strongest peak", depth_limits)
    _figure(out / "depth_expected.png", _image(maps.expected_depth_m),
            anything & np.isfinite(_image(maps.expected_depth_m)), grid, "depth from wall (m)", "expected depth",
            depth_limits)
    top = float(np.percentile(maps.albedo[maps.detected], 99)) if maps.detected.any() else 1.0
    calibrated = bool(store.metadata.get("calibrated_units", True))
    _figure(out / "albedo.png", _image(maps.albedo), confident, grid,
            "albedo x coverage (unitless)" if calibrated else "albedo x coverage (the input's arbitrary units)",
            "albedo at the strongest peak", (0.0, max(top, 1e-6)))
    write_ply(out / "surface.ply", maps, grid)
    from nlospipe.formats.volume_files import IMAGEJ_NAME, OME_ZARR_NAME, write_imagej_tiff, write_ome_zarr

    volume = store.array("volume")
    write_ome_zarr(volume, grid, out / OME_ZARR_NAME)
    write_imagej_tiff(volume, grid, out / IMAGEJ_NAME, info=f"volume store {volume_path} (id {store.id})")
    return maps
