"""The volume as OME-Zarr and ImageJ TIFF, read back by ome-zarr's own reader and tifffile."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from nlospipe.formats.volume_files import write_imagej_tiff, write_ome_zarr
from nlospipe.grid import VoxelGrid


@pytest.fixture
def grid_and_volume():
    grid = VoxelGrid(origin=np.array([-1.225, -0.725, 1.505]), voxel_size=np.array([0.05, 0.05, 0.01]),
                     shape=(7, 4, 3))
    volume = np.random.default_rng(0).random(grid.shape).astype(np.float32)
    return grid, volume


def test_ome_zarr_reads_back_to_scale_with_its_own_reader(tmp_path, grid_and_volume):
    from ome_zarr.io import parse_url
    from ome_zarr.reader import Reader

    grid, volume = grid_and_volume
    path = write_ome_zarr(volume, grid, tmp_path / "v.ome.zarr")
    node = list(Reader(parse_url(str(path)))())[0]
    assert [a["name"] for a in node.metadata["axes"]] == ["z", "y", "x"]
    assert {a["unit"] for a in node.metadata["axes"]} == {"meter"}
    (scale, translation), = node.metadata["coordinateTransformations"]
    np.testing.assert_allclose(scale["scale"], [0.01, 0.05, 0.05])
    np.testing.assert_allclose(translation["translation"], [1.505, -0.725, -1.225])
    np.testing.assert_array_equal(np.asarray(node.data[0]), volume)
    write_ome_zarr(2 * volume, grid, path)              # replaced whole, nothing left beside it
    np.testing.assert_array_equal(np.asarray(list(Reader(parse_url(str(path)))())[0].data[0]), 2 * volume)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.ome.zarr"]


def test_imagej_tiff_holds_the_voxel_size(tmp_path, grid_and_volume):
    grid, volume = grid_and_volume
    path = write_imagej_tiff(volume, grid, tmp_path / "v.tif")
    with tifffile.TiffFile(path) as tif:
        meta = tif.imagej_metadata
        assert tif.series[0].axes == "ZYX" and tif.series[0].shape == volume.shape
        assert meta["spacing"] == pytest.approx(0.01) and meta["unit"] == "m"
        x_resolution = tif.pages[0].tags["XResolution"].value
        assert x_resolution[0] / x_resolution[1] == pytest.approx(1 / 0.05)     # pixels per metre
        assert "z=1.505" in meta["Info"]
        np.testing.assert_array_equal(tif.asarray(), volume)
