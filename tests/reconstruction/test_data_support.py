"""The data support: voxels whose light the data have room for, on a small planted scene."""

import numpy as np
import pytest

from nlospipe.forward.operator import TimeBins, TransportGeometry, build_sparse
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid
from nlospipe.reconstruction.data_support import (
    MIN_QUIET_BINS,
    OUTLIER_FACTOR,
    background,
    data_support,
    data_support_fine,
    robust_peak,
    signal_level,
    tolerance_bins,
)

LASER, SPOT, CAMERA, NORMAL = (np.array(v, float) for v in ([1.1, 0, 2.0], [-0.7, 0, 0], [1.0, 0, 2.0], [0, 0, 1.0]))
STEP_NS = 0.01 / C_LIGHT_M_PER_NS  # 1 cm of path per bin


def _wall(nx=8, ny=5):
    xs, ys = np.meshgrid(np.linspace(-0.6, 0.4, nx), np.linspace(-0.3, 0.3, ny))
    points = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    return points, np.tile(NORMAL, (len(points), 1))


def _grid(substeps):
    edge = 0.05
    dz = edge / substeps
    return VoxelGrid((-0.6, -0.1, 1.6 + dz / 2), (edge, edge, dz), (8 * substeps, 4, 4))


def _transient(grid, volume, points, normals, bins=700, start_ns=20.0):
    geom = TransportGeometry(wall_points=points, wall_normals=normals, camera_position=CAMERA, laser_origin=LASER,
                             laser_spot=SPOT, laser_normal=NORMAL, grid=grid, bins=TimeBins(start_ns, STEP_NS, bins))
    matrix = build_sparse(geom)
    time_ns = start_ns + STEP_NS * np.arange(bins)
    return (matrix @ volume.ravel()).reshape(len(points), bins), time_ns


def _support(grid, data, time_ns, points, normals, substeps=None):
    level = signal_level(data)
    geometry = (LASER, SPOT, NORMAL, CAMERA)
    if substeps is None:
        return data_support(data, time_ns, points, normals, grid, *geometry, level,
                            tolerance_bins(grid.voxel_size[2], STEP_NS))
    return data_support_fine(data, time_ns, points, normals, grid, substeps, *geometry, level)


@pytest.mark.parametrize("substeps", [1, 5, 8])
def test_planted_voxels_are_kept_and_empty_regions_dropped(substeps):
    grid = _grid(substeps)
    points, normals = _wall()
    volume = np.zeros(grid.shape)
    planted = [(2 * substeps, 1, 1), (5 * substeps + substeps // 2, 2, 3)]
    for index in planted:
        volume[index] = 1.0
    data, time_ns = _transient(grid, volume, points, normals)
    kept = _support(grid, data, time_ns, points, normals, substeps)
    assert all(kept[index] for index in planted)
    # a voxel far in depth from both plants sees empty bins at most patches
    assert not kept[-1, 0, 0] and not kept[0, 3, 0]
    assert kept.sum() < 0.5 * grid.size


@pytest.mark.parametrize("substeps", [5, 8])
def test_two_passes_keep_what_one_pass_keeps(substeps):
    grid = _grid(substeps)
    points, normals = _wall()
    rng = np.random.default_rng(1)
    volume = np.zeros(grid.shape)
    volume.ravel()[rng.choice(grid.size, 20, replace=False)] = 1.0
    data, time_ns = _transient(grid, volume, points, normals)
    one = _support(grid, data, time_ns, points, normals)
    two = _support(grid, data, time_ns, points, normals, substeps)
    assert np.array_equal(one & ~two, np.zeros_like(one))
    assert volume.astype(bool)[~two].sum() == 0


def test_empty_data_allow_no_voxel():
    grid = _grid(1)
    points, normals = _wall()
    data = np.zeros((len(points), 700))
    time_ns = 20.0 + STEP_NS * np.arange(700)
    assert not _support(grid, data, time_ns, points, normals).any()


def test_signal_level_follows_the_noise_in_quiet_bins():
    rng = np.random.default_rng(0)
    data = rng.normal(0.0, 1.0, (10, 200))
    data[:, 150] += 1000.0
    quiet = np.zeros(200, bool)
    quiet[:100] = True
    level = signal_level(data, quiet)
    assert 3.0 < level < 5.0  # 4 standard deviations of unit noise
    assert signal_level(data) == pytest.approx(1e-3 * data.max())


def test_one_hot_sample_neither_sets_the_level_nor_empties_the_support():
    """A single sample a million times the object's light (a hot pixel) is an outlier: the level
    and the support are those of the clean data. Before, the level followed it and no voxel was
    kept."""
    grid = _grid(5)
    points, normals = _wall()
    volume = np.zeros(grid.shape)
    volume[12, 1, 1] = volume[27, 2, 3] = 1.0
    data, time_ns = _transient(grid, volume, points, normals)
    clean_top, clean_outliers, _ = robust_peak(data)
    assert clean_top == data.max() and clean_outliers == 0
    hot = data.copy()
    hot[7, 650] = 1e6 * data.max()  # where no path of the grid arrives
    top, outliers, above = robust_peak(hot)
    assert outliers == 1 and top == data.max() and above < hot[7, 650]
    assert signal_level(hot) == signal_level(data)
    kept = _support(grid, hot, time_ns, points, normals, 5)
    assert np.array_equal(kept, _support(grid, data, time_ns, points, normals, 5))
    # a bright patch among others is not an outlier: the brightest patch may be a few times the fifth
    bright = data.copy()
    bright[3] *= 0.5 * OUTLIER_FACTOR
    assert robust_peak(bright)[1] == 0


def test_the_background_is_the_median_of_the_quiet_bins():
    data = np.zeros((3, 100))
    data[0] += 2.0
    data[1, 10:20] = 50.0      # a peak from outside the box in a quarter of the quiet bins
    data[:, 60:70] = 1000.0    # the object's light, outside the quiet bins
    quiet = np.zeros(100, bool)
    quiet[:40] = True
    np.testing.assert_array_equal(background(data, quiet), [2.0, 0.0, 0.0])
    few = np.zeros(100, bool)
    few[: MIN_QUIET_BINS - 1] = True
    np.testing.assert_array_equal(background(data, few), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(background(data, None), [0.0, 0.0, 0.0])
