"""The compiled support passes (forward/support_kernels.py) against plain numpy over every pair."""

import numpy as np

from nlospipe.forward.support_kernels import data_votes, geometry_reach
from nlospipe.grid import C_LIGHT_M_PER_NS


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.4, 0.4, 300), rng.uniform(-0.2, 2.5, 300)])
    w = np.column_stack([rng.uniform(-0.6, 0.6, 40), rng.uniform(-0.3, 0.3, 40), np.zeros(40)])
    nw = np.tile([0.0, 0.0, 1.0], (40, 1))
    nw[:5] = [0.0, 0.6, 0.8]                                        # a few tilted wall patches
    spot, spot_normal = np.array([0.3, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    fixed = rng.uniform(3.0, 4.0, 40)
    return x, w, nw, spot, spot_normal, fixed


def test_geometry_reach_matches_numpy():
    x, w, nw, spot, spot_normal, fixed = _scene()
    d1 = np.linalg.norm(x - spot, axis=1)
    cos_l = np.maximum((x - spot) @ spot_normal / d1, 0.0)
    g_max, lo, hi = np.zeros(len(x)), np.full(len(x), np.inf), np.full(len(x), -np.inf)
    geometry_reach(x, d1, cos_l, w[:25], nw[:25], fixed[:25], g_max, lo, hi)   # two calls fold like one
    geometry_reach(x, d1, cos_l, w[25:], nw[25:], fixed[25:], g_max, lo, hi)
    d2 = np.linalg.norm(x[None] - w[:, None], axis=2)                            # (B, M)
    proj = np.einsum("bmk,bk->bm", x[None] - w[:, None], nw)
    g = cos_l[None] * np.maximum(proj, 0) / (d1[None] ** 2 * d2**3)
    path = fixed[:, None] + d1[None] + d2
    reach = g > 0
    np.testing.assert_allclose(g_max, g.max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(lo, np.where(reach, path, np.inf).min(axis=0), rtol=1e-12)
    np.testing.assert_allclose(hi, np.where(reach, path, -np.inf).max(axis=0), rtol=1e-12)
    assert np.isinf(lo[~reach.any(axis=0)]).all() and (~reach.any(axis=0)).any()   # voxels behind the wall


def test_data_votes_match_numpy():
    x, w, nw, spot, spot_normal, fixed = _scene(1)
    rng = np.random.default_rng(2)
    t0, step, n_bins = 10.0, 0.05, 300
    near = rng.random((len(w), n_bins)) < 0.5
    d1 = np.linalg.norm(x - spot, axis=1)
    lit = (x - spot) @ spot_normal > 0
    hits, seen = data_votes(x, d1, lit, w, nw, fixed, C_LIGHT_M_PER_NS, t0, step, near)
    d2 = np.linalg.norm(x[None] - w[:, None], axis=2)
    proj = np.einsum("bmk,bk->bm", x[None] - w[:, None], nw)
    visible = (proj > 0) & lit[None]
    k = np.rint(((fixed[:, None] + d1[None] + d2) / C_LIGHT_M_PER_NS - t0) / step)
    inside = visible & (k >= 0) & (k < n_bins)
    rows = np.broadcast_to(np.arange(len(w))[:, None], k.shape)
    want_hits = (inside & near[rows, np.clip(k, 0, n_bins - 1).astype(int)]).sum(axis=0)
    np.testing.assert_array_equal(seen, visible.sum(axis=0))
    np.testing.assert_array_equal(hits, want_hits)
    assert 0 < hits.sum() < seen.sum()
