"""Slopes of a depth map and when the orientation pass runs (reconstruction/orientation.py)."""

import numpy as np
import pytest

from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.orientation import (
    MAX_SLOPE,
    dome_hypothesis,
    dome_slopes,
    resolve_orientation,
    surface_band,
    surface_slopes,
    voxel_slopes,
)
from nlospipe.reconstruction.surface import SurfaceMaps, surface_maps

GRID = VoxelGrid((-0.5, -0.5, 1.5), (0.05, 0.05, 0.01), (200, 20, 20))


def _maps(depth):
    detected = np.isfinite(depth)
    zeros = np.zeros(depth.shape)
    return SurfaceMaps(np.nan_to_num(depth), np.nan_to_num(depth), zeros, detected.astype(float), detected, 0.5)


def test_a_tilted_plane_gives_its_slope_and_a_flat_one_none():
    x = np.arange(20) * 0.05
    depth = np.full((20, 20), np.nan)
    depth[2:12, 2:10] = 2.0 + 0.7 * x[None, 2:10]          # 35 degrees about y
    depth[2:12, 12:18] = 1.6                                # facing the wall
    gx, gy = surface_slopes(_maps(depth), GRID)
    np.testing.assert_allclose(gx[2:12, 2:10], 0.7, atol=1e-9)
    np.testing.assert_allclose(gy[2:12, 2:10], 0.0, atol=1e-9)
    np.testing.assert_allclose(gx[2:12, 12:18], 0.0, atol=1e-9)
    assert np.all(gx[~np.isfinite(depth)] == 0)


def test_another_surface_beyond_the_jump_is_not_part_of_the_plane():
    depth = np.full((20, 20), np.nan)
    depth[:, :10] = 1.8
    depth[:, 10:] = 2.6                                     # 0.8 m further: another object
    gx, _ = surface_slopes(_maps(depth), GRID)
    np.testing.assert_allclose(gx, 0.0, atol=1e-12)


def test_lone_columns_get_no_slope_and_steep_slopes_are_clipped():
    depth = np.full((20, 20), np.nan)
    depth[5, 5] = 2.0
    depth[10:14, 8:12] = 1.6 + 3.0 * np.arange(8, 12)[None, :] * 0.05   # dz/dx = 3, steps of 15 cm
    gx, gy = surface_slopes(_maps(depth), GRID)
    assert gx[5, 5] == 0 and gy[5, 5] == 0
    np.testing.assert_allclose(gx[10:14, 8:12], 1.5)
    np.testing.assert_allclose(gy[10:14, 8:12], 0.0, atol=1e-9)


def test_a_disc_gets_a_spheres_slopes_growing_outwards_and_clipped_at_the_outline():
    """On a disc of radius R = 0.5 m (10 columns) the dome is the sphere of that radius: slope
    rho / sqrt(R^2 - rho^2) pointing away from the centre (rho to the disc's centre)."""
    grid = VoxelGrid((-1.0, -1.0, 1.5), (0.05, 0.05, 0.01), (10, 41, 41))
    yy, xx = np.mgrid[0:41, 0:41]
    rho = np.hypot(xx - 20, yy - 20) * 0.05
    disc = rho <= 0.5
    gx, gy = dome_slopes(disc, grid)
    assert np.all(gx[~disc] == 0) and np.all(gy[~disc] == 0)
    assert abs(gx[20, 20]) < 1e-9 and abs(gy[20, 20]) < 1e-9
    size = np.hypot(gx, gy)
    # along the x axis through the centre: the sphere's slope, outwards (the grid's distances are
    # to the columns' edges, so within about half a column of rho)
    for ix in (22, 25, 28):
        r = (ix - 20) * 0.05
        assert gx[20, ix] > 0 and gx[20, 40 - ix] < 0 and abs(gy[20, ix]) < 1e-9
        expected = [x / np.sqrt(0.5**2 - x**2) for x in (r - 0.025, r + 0.025)]
        assert expected[0] <= size[20, ix] <= expected[1]
    assert gx[20, 30] == MAX_SLOPE and gx[20, 10] == -MAX_SLOPE      # the outline: clipped
    assert np.all(np.diff(gx[20, 20:31]) >= 0)                     # growing towards it


def test_each_part_gets_its_own_dome_and_small_parts_none():
    grid = VoxelGrid((-1.0, -1.0, 1.5), (0.05, 0.05, 0.01), (10, 20, 30))
    mask = np.zeros((20, 30), bool)
    mask[5:12, 2:9] = True       # a 7 x 7 square
    mask[5:12, 15:29] = True     # a 7 x 14 bar: a ridge along x
    mask[17, 0:3] = True         # 3 columns: too few for a fit
    gx, gy = dome_slopes(mask, grid)
    assert np.all(gx[17, 0:3] == 0) and np.all(gy[17, 0:3] == 0)
    assert abs(gx[8, 5]) < 1e-9 and abs(gy[8, 5]) < 1e-9         # each square's own middle
    assert gx[8, 8] > 0 > gx[8, 2] and gy[11, 5] > 0 > gy[5, 5]
    # the bar's middle row is its crest: no slope across it, and along it only near its ends
    assert np.all(np.abs(gy[8, 15:29]) < 1e-9)
    assert np.all(np.abs(gx[8, 19:25]) < 1e-9) and gy[11, 22] > 0 > gy[5, 22]


def test_the_dome_hypothesis_domes_the_parts_that_read_flat_and_keeps_the_tilted_ones():
    """A part whose detected columns the plane fit tilts (0.7) keeps the plane fit's slopes; a part
    that reads flat gets the dome; with no flat part nothing is domed."""
    depth = np.full((20, 20), np.nan)
    depth[2:12, 1:8] = 2.0 + 0.7 * np.arange(1, 8)[None, :] * 0.05   # a tilted board
    depth[4:11, 11:18] = 1.8                                           # a flat-reading blob
    maps = _maps(depth)
    plane = surface_slopes(maps, GRID)
    gx, gy, domed = dome_hypothesis(maps, GRID, *plane)
    assert domed == 1
    np.testing.assert_array_equal(gx[:, :9], plane[0][:, :9])
    np.testing.assert_array_equal(gy[:, :9], plane[1][:, :9])
    dome = dome_slopes(np.isfinite(depth) & (np.arange(20)[None, :] >= 10), GRID)
    np.testing.assert_array_equal(gx[:, 10:], dome[0][:, 10:])
    assert gx[7, 17] > 0.5 and gx[7, 11] < -0.5
    tilted_only = np.where(np.arange(20)[None, :] < 9, depth, np.nan)
    maps = _maps(tilted_only)
    gx, gy, domed = dome_hypothesis(maps, GRID, *surface_slopes(maps, GRID))
    assert domed == 0


def test_every_voxel_takes_its_columns_slope():
    gx = np.zeros((20, 20))
    gx[3, 4] = 0.5
    gy = np.zeros((20, 20))
    gy[3, 4] = -0.2
    active = np.ravel_multi_index(([0, 7, 9], [3, 3, 0], [4, 4, 0]), GRID.shape)
    np.testing.assert_array_equal(voxel_slopes(gx, gy, GRID, active), [[0.5, -0.2], [0.5, -0.2], [0, 0]])


def test_the_band_holds_the_voxels_near_each_strong_columns_peak():
    """Columns reaching a quarter of the threshold keep the voxels from 8 cm in front of their peak
    depth to 25 cm behind it; weaker columns keep none."""
    volume = np.zeros(GRID.shape, np.float32)
    volume[50, 4, 4] = 1.0                      # peak at z = 2.00 m
    volume[120, 6, 6] = 0.3                     # 0.3 of 1: reaches 0.25 x 1
    volume[30, 8, 8] = 0.2                      # below a quarter of the threshold
    volume[195, 2, 2] = 0.5                     # near the back of the box: the band is cut there
    band = surface_band(surface_maps(volume, GRID, 1.0), GRID)
    z = GRID.axes[2]
    np.testing.assert_array_equal(np.flatnonzero(band[:, 4, 4]), np.arange(42, 76))
    np.testing.assert_array_equal(np.flatnonzero(band[:, 4, 4]),
                                  np.flatnonzero((z >= z[50] - 0.08 - 1e-9) & (z <= z[50] + 0.25 + 1e-9)))
    assert band[112:146, 6, 6].all() and band[:, 6, 6].sum() == 34   # 1 cm steps: 8 in front, 25 behind
    np.testing.assert_array_equal(np.flatnonzero(band[:, 2, 2]), np.arange(187, 200))
    assert not band[:, 8, 8].any() and band.sum() == 34 + 34 + 13


def test_the_band_reaches_as_asked():
    """A symmetric band of 15 cm either side, asked for explicitly, holds the peak and 15 voxels each way."""
    volume = np.zeros(GRID.shape, np.float32)
    volume[50, 4, 4] = 1.0
    band = surface_band(surface_maps(volume, GRID, 1.0), GRID, near_m=0.15, far_m=0.15)
    np.testing.assert_array_equal(np.flatnonzero(band[:, 4, 4]), np.arange(35, 66))


@pytest.mark.parametrize(("mode", "solver", "plain", "resolved", "kernel", "operator", "coarse", "expected"), [
    ("auto", "nnls", True, True, "linear", "sparse", False, True),
    ("auto", "admm", True, True, "linear", "sparse", False, False),
    ("auto", "nnls", True, False, "linear", "sparse", False, False),     # e.g. the simulator's PMD-rate transients
    ("auto", "nnls", False, False, "linear", "sparse", False, False),    # a capture, or a time model after P
    ("auto", "nnls", True, True, "gaussian", "sparse", False, False),
    ("auto", "nnls", True, True, "linear", "procedural", False, False),
    ("auto", "nnls", True, True, "linear", "sparse", True, False),       # after a coarse-to-fine stage
    ("on", "admm", True, False, "linear", "sparse", False, True),
    ("off", "nnls", True, True, "linear", "sparse", False, False),
])
def test_when_the_pass_runs(mode, solver, plain, resolved, kernel, operator, coarse, expected):
    assert resolve_orientation(mode, solver, plain, resolved, kernel, operator, coarse) is expected


@pytest.mark.parametrize(("plain", "operator", "coarse"), [(False, "sparse", False), (True, "procedural", False),
                                                          (True, "sparse", True)])
def test_on_is_refused_where_facets_cannot_be_built(plain, operator, coarse):
    """The message names what is in the way, and only that."""
    other_term = r"a data term other than P \(a capture.s C P, or a time model after P\)"
    want = other_term if not plain else f"--operator {operator}" if operator != "sparse" else "coarse-to-fine"
    with pytest.raises(ValueError, match=f"sparse operator with the linear kernel.*; here: {want}$"):
        resolve_orientation("on", "nnls", plain, True, "linear", operator, coarse)


def test_on_with_a_setting_that_rules_it_out_is_refused_before_any_work():
    """--orientation on with the procedural operator, the Gaussian kernel or coarse-to-fine is
    refused by the settings themselves (it was found after the first solve, about 10 s in)."""
    from nlospipe.errors import SettingsError
    from nlospipe.reconstruction.problem import ReconstructSettings

    for changes, named in (({"operator": "procedural"}, "--operator procedural"),
                           ({"kernel": "gaussian"}, "--kernel gaussian"), ({"coarse_factor": 2}, "coarse-to-fine")):
        with pytest.raises(SettingsError, match=f"--orientation on: .*here: {named}$"):
            ReconstructSettings(orientation="on", **changes)
    ReconstructSettings(orientation="auto", operator="procedural")  # auto simply leaves the pass off there


def test_an_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="auto, on, off"):
        resolve_orientation("sometimes", "nnls", True, True, "linear", "sparse")
