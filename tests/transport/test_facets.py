"""P of oriented facets (transport/facets.py) against a plain numpy sum over the facet samples."""

import math

import numpy as np
import pytest

from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid
from nlospipe.transport.facets import build_facet_sparse, facet_normals
from nlospipe.transport.operator import TimeBins, TransportGeometry


def _geometry(kernel="linear"):
    xs, ys = np.meshgrid(np.linspace(-0.3, 0.3, 4), np.linspace(-0.15, 0.15, 3))
    wall = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    return TransportGeometry(
        wall_points=wall, wall_normals=np.tile([0.0, 0.0, 1.0], (len(wall), 1)),
        camera_position=[0.6, 0.1, 1.8], laser_origin=[-0.5, -0.1, 1.9], laser_spot=[0.35, 0.05, 0.0],
        laser_normal=[0.0, 0.0, 1.0], grid=VoxelGrid((-0.15, -0.1, 0.7), (0.15, 0.1, 0.05), (6, 3, 3)),
        bins=TimeBins(15.5, 0.05, 160), kernel=kernel, scale=2.0)


def _brute_force(geom, slopes, samples):
    """Dense (N T, voxels) facet P by explicit loops over patches, voxels and samples."""
    n, t = geom.n_pixels, geom.n_bins
    out = np.zeros((n * t, geom.grid.size))
    centres = geom.grid.centres().reshape(-1, 3)
    dx, dy, _ = geom.grid.voxel_size
    spot, nl = np.asarray(geom.laser_spot), np.asarray(geom.laser_normal)
    for j, col in enumerate(geom.active_indices()):
        gx, gy = slopes[j]
        normal = facet_normals(np.array([[gx, gy]]))[0]
        for p in range(n):
            w, nw = geom.wall_points[p], geom.wall_normals[p]
            fixed = np.linalg.norm(geom.laser_origin - spot) + np.linalg.norm(w - geom.camera_position)
            for a in range(samples):
                for b in range(samples):
                    u, v = ((a + 0.5) / samples - 0.5) * dx, ((b + 0.5) / samples - 0.5) * dy
                    x = centres[col] + [u, v, gx * u + gy * v]
                    d1, d2 = np.linalg.norm(x - spot), np.linalg.norm(x - w)
                    cosines = [(x - spot) @ nl / d1, (x - w) @ nw / d2, (spot - x) @ normal / d1,
                               (w - x) @ normal / d2]
                    if min(cosines) <= 0:
                        continue
                    amp = geom.scale * dx * dy / samples**2 / abs(normal[2]) * math.prod(cosines) / (d1**2 * d2**2)
                    f = ((d1 + d2 + fixed) / C_LIGHT_M_PER_NS - geom.bins.start_ns) / geom.bins.step_ns
                    k = math.floor(f)
                    for kk, share in ((k, 1 - (f - k)), (k + 1, f - k)):
                        if 0 <= kk < t:
                            out[p * t + kk, col] += amp * share
    return out


@pytest.mark.parametrize("samples", [1, 2, 3])
def test_facets_match_the_sum_over_their_samples(samples):
    geom = _geometry()
    slopes = np.random.default_rng(samples).uniform(-0.8, 0.8, (geom.active_indices().size, 2))
    got = build_facet_sparse(geom, slopes, samples)
    assert got.has_sorted_indices
    want = _brute_force(geom, slopes, samples)
    np.testing.assert_allclose(got.toarray(), want, rtol=2e-5, atol=1e-6 * want.max())
    assert got.nnz == np.count_nonzero(want.astype(np.float32))


def test_a_tilted_facet_spreads_its_light_over_more_bins_than_a_facing_one():
    geom = _geometry()
    m = geom.active_indices().size
    flat = build_facet_sparse(geom, np.zeros((m, 2)), 3)
    tilted = build_facet_sparse(geom, np.tile([0.7, 0.0], (m, 1)), 3)
    assert tilted.nnz > flat.nnz


def test_bad_slopes_and_kernels_are_refused():
    geom = _geometry()
    m = geom.active_indices().size
    with pytest.raises(ValueError, match="shape"):
        build_facet_sparse(geom, np.zeros((m + 1, 2)))
    with pytest.raises(ValueError, match="finite"):
        build_facet_sparse(geom, np.full((m, 2), np.nan))
    with pytest.raises(ValueError, match="samples"):
        build_facet_sparse(geom, np.zeros((m, 2)), 0)
    gaussian = TransportGeometry(**{**{k: getattr(geom, k) for k in (
        "wall_points", "wall_normals", "camera_position", "laser_origin", "laser_spot", "laser_normal", "grid",
        "bins", "scale")}, "kernel": "gaussian", "pulse_fwhm_ns": 0.3})
    with pytest.raises(ValueError, match="linear kernel"):
        build_facet_sparse(gaussian, np.zeros((m, 2)))
