"""The sphere scene: the half of a sphere that faces the wall, sampled uniformly in area."""

import numpy as np

from nlospipe import streams
from nlospipe.grid import VoxelGrid
from nlospipe.scenes.catalog import build_scene
from nlospipe.scenes.surfaces import Sphere
from nlospipe.scenes.truth import ground_truth


def test_the_samples_tile_the_front_half_with_the_right_area_and_normals():
    sphere = Sphere(-0.5, 0.1, 2.0, 0.2, 0.8)
    samples = sphere.sample(0.005, streams.stream(0, streams.TRUTH_SAMPLES), None)
    centre = np.array([-0.5, 0.1, 2.0])
    offsets = samples.points - centre
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 0.2, rtol=1e-12)
    np.testing.assert_allclose(samples.normals, offsets / 0.2, atol=1e-12)   # outward
    assert np.all(samples.normals[:, 2] <= 0)                                 # towards the wall
    np.testing.assert_allclose(samples.area_m2.sum(), 2 * np.pi * 0.2**2, rtol=1e-12)
    # uniform in area: each quarter of the depth range (equal-area zones) holds a quarter
    zones = np.histogram(samples.points[:, 2], bins=4, range=(1.8, 2.0), weights=samples.area_m2)[0]
    np.testing.assert_allclose(zones / zones.sum(), 0.25, atol=0.01)
    np.testing.assert_array_equal(samples.albedo, 0.8)


def test_its_truth_is_a_disc_whose_depth_grows_towards_the_rim():
    lo, hi = (-1.25, -0.75, 1.5), (0.25, 0.75, 3.5)
    (surface,) = build_scene("sphere", lo, hi)
    assert isinstance(surface, Sphere) and abs(surface.radius_m - 0.195) < 1e-12
    assert abs(surface.depth_m - surface.radius_m - 1.8) < 1e-12             # front at 0.15 of the depth
    grid = VoxelGrid((-1.225, -0.725, 1.505), (0.05, 0.05, 0.01), (200, 30, 30))
    truth = ground_truth([surface], grid)
    occupied = np.isfinite(truth["depth_m"])
    ys, xs = np.nonzero(occupied)
    x, y = grid.origin[0] + 0.05 * xs, grid.origin[1] + 0.05 * ys
    assert np.all(np.hypot(x + 0.5, y) <= 0.195 + 0.05)
    assert 40 <= occupied.sum() <= 60                                         # pi R^2 / (5 cm)^2 = 47.8
    rho = np.hypot(x + 0.5, y)
    depth = truth["depth_m"][occupied]
    assert depth[rho.argmin()] < 1.82 and depth[rho.argmax()] > 1.86
    np.testing.assert_allclose(truth["albedo"][occupied], 0.8, rtol=1e-5)
