"""P of oriented facets (forward/facets.py) against plain numpy sums over the facet samples, with
and without the footprint in time, and against a fine point sampling of the facet."""

import math

import numpy as np
import pytest

from nlospipe.forward.facets import FacetBudgetError, build_facet_sparse, facet_normals
from nlospipe.forward.operator import TimeBins, TransportGeometry
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid


def _geometry(kernel="linear"):
    xs, ys = np.meshgrid(np.linspace(-0.3, 0.3, 4), np.linspace(-0.15, 0.15, 3))
    wall = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    return TransportGeometry(
        wall_points=wall, wall_normals=np.tile([0.0, 0.0, 1.0], (len(wall), 1)),
        camera_position=[0.6, 0.1, 1.8], laser_origin=[-0.5, -0.1, 1.9], laser_spot=[0.35, 0.05, 0.0],
        laser_normal=[0.0, 0.0, 1.0], grid=VoxelGrid((-0.15, -0.1, 0.7), (0.15, 0.1, 0.05), (6, 3, 3)),
        bins=TimeBins(15.5, 0.05, 160), kernel=kernel, scale=2.0)


def _tent_average(f, h, k, points=4001):
    """Mean of max(0, 1 - |t - k|) over t in [f - h, f + h], by the midpoint rule."""
    t = f - h + (np.arange(points) + 0.5) * (2 * h / points)
    return float(np.maximum(0.0, 1.0 - np.abs(t - k)).mean())


def _brute_force(geom, slopes, samples, footprint=False):
    """Dense (N T, voxels) facet P by explicit loops over patches, voxels and samples; with
    ``footprint``, each sample's tent averaged over the path range of its sub-square."""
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
                    if footprint:
                        e = (x - spot) / d1 + (x - w) / d2
                        per_m = 1.0 / (C_LIGHT_M_PER_NS * geom.bins.step_ns)
                        width_u = abs(e @ [1.0, 0.0, gx]) * per_m * dx / samples
                        width_v = abs(e @ [0.0, 1.0, gy]) * per_m * dy / samples
                        h = 0.5 * math.hypot(width_u, width_v)
                        for kk in range(max(0, math.floor(f - h - 1)), min(t, math.ceil(f + h + 1) + 1)):
                            out[p * t + kk, col] += amp * _tent_average(f, h, kk)
                        continue
                    k = math.floor(f)
                    for kk, share in ((k, 1 - (f - k)), (k + 1, f - k)):
                        if 0 <= kk < t:
                            out[p * t + kk, col] += amp * share
    return out


@pytest.mark.parametrize("samples", [1, 2, 3])
def test_facets_match_the_sum_over_their_samples(samples):
    geom = _geometry()
    slopes = np.random.default_rng(samples).uniform(-0.8, 0.8, (geom.active_indices().size, 2))
    got = build_facet_sparse(geom, slopes, samples, footprint=False)
    assert got.has_sorted_indices
    want = _brute_force(geom, slopes, samples)
    np.testing.assert_allclose(got.toarray(), want, rtol=2e-5, atol=1e-6 * want.max())
    assert got.nnz == np.count_nonzero(want.astype(np.float32))


@pytest.mark.parametrize("samples", [1, 2])
def test_the_footprint_matches_a_numerical_average_of_the_tent(samples):
    """The closed-form average of the linear kernel over each sample's path range against the
    midpoint rule, every entry."""
    geom = _geometry()
    slopes = np.random.default_rng(10 + samples).uniform(-0.8, 0.8, (geom.active_indices().size, 2))
    got = build_facet_sparse(geom, slopes, samples).toarray()
    want = _brute_force(geom, slopes, samples, footprint=True)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * want.max())


def _moments(matrix, geom):
    """Per (patch, voxel): total over time, mean bin and variance in bins^2."""
    dense = matrix.toarray().reshape(geom.n_pixels, geom.n_bins, -1)
    k = np.arange(geom.n_bins)[None, :, None]
    total = dense.sum(axis=1)
    mean = (dense * k).sum(axis=1) / total
    return total, mean, (dense * (k - mean[:, None]) ** 2).sum(axis=1) / total


@pytest.mark.parametrize("slope", [(0.7, 0.0), (0.0, 0.7), (0.5, -0.5), (-0.7, 0.3)])
def test_one_sample_with_its_footprint_spreads_in_time_like_a_fine_sampling_of_the_facet(slope):
    """Facets of slope about 0.7 (paths over several bins of 0.05 ns), against 16 x 16 point samples: at
    S = 1 the footprint gives the fine sampling's mean time and time spread per (patch, voxel)
    (measured within 0.15-0.34 standard deviations and 2-5 %), S = 2 closer still; one point sample
    has 1-2 % of the spread (the comb)."""
    geom = _geometry()
    m = geom.active_indices().size
    slopes = np.tile(slope, (m, 1))
    cols = geom.active_indices()
    fine = _moments(build_facet_sparse(geom, slopes, 16, footprint=False)[:, cols], geom)
    lit = fine[0] > 1e-3 * fine[0].max()
    sd = np.sqrt(fine[2][lit])
    assert np.median(sd) > 2.0                           # the facet spans several bins

    def errors(samples, footprint=True):
        total, mean, var = _moments(build_facet_sparse(geom, slopes, samples, footprint=footprint)[:, cols], geom)
        return (np.abs(total[lit] / fine[0][lit] - 1).max(), np.percentile(np.abs(mean[lit] - fine[1][lit]) / sd, 95),
                np.median(var[lit] / fine[2][lit]))

    one, two, point = errors(1), errors(2), errors(1, footprint=False)
    # the footprint only moves a sample's light in time: its totals are the point sample's (which
    # differ from the fine sampling's by the amplitude's change across the facet, 2-8 % here)
    np.testing.assert_allclose(one[0], point[0], rtol=1e-5, atol=1e-7)
    assert two[0] < one[0]
    assert one[1] < 0.4 and abs(one[2] - 1) < 0.08
    assert two[1] < one[1] and abs(two[2] - 1) < 0.04
    assert point[2] < 0.1


def test_a_facet_p_above_the_budget_is_refused_before_it_is_built():
    geom = _geometry()
    slopes = np.zeros((geom.active_indices().size, 2))
    nnz = build_facet_sparse(geom, slopes).nnz
    assert build_facet_sparse(geom, slopes, max_nnz=nnz).nnz == nnz
    with pytest.raises(FacetBudgetError, match="budget") as refused:
        build_facet_sparse(geom, slopes, max_nnz=nnz - 1)
    assert refused.value.nnz == nnz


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
