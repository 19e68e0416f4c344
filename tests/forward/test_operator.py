"""Tests of the light-transport operator P (nlospipe.forward.operator).

The fast paths (CSR matrix and matrix-free) are checked against each other, against the
pure-Python reference loop, and against amplitudes and arrival times worked out by hand
from the paper's Eqs. 6 and 9 (Heide et al., CVPR 2014).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nlospipe.forward.operator import (
    ProceduralTransport,
    SparseTransport,
    TimeBins,
    TransportGeometry,
    bin_major_transpose,
    brute_force_transient,
    build_linear_transpose,
    build_sparse,
    estimate_sparse_bytes,
    estimate_sparse_nnz,
    sparse_nbytes,
)
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid
from nlospipe.solvers.linop import dot_test

KERNELS = ("linear", "gaussian")
FWHM_NS = 0.3

# The tiny scene: wall in the plane z = 0 with normal +z, hidden volume in front of it.
# Path times span about 17.8 .. 22.8 ns; the default window (40 bins of 0.16 ns from
# 17.0 ns) holds every contribution, Gaussian tails (3 sigma = 0.38 ns) included.
FULL_BINS = TimeBins(17.0, 0.16, 40)


def _wall_points(nx: int, ny: int, half_x: float = 0.3, half_y: float = 0.15) -> np.ndarray:
    xs, ys = np.meshgrid(np.linspace(-half_x, half_x, nx), np.linspace(-half_y, half_y, ny))
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)


def make_geom(kernel: str = "linear", *, bins: TimeBins = FULL_BINS, active=None,
              wall_points=None, grid: VoxelGrid | None = None, scale: float = 1.0,
              laser_spot=(0.35, 0.05, 0.0)) -> TransportGeometry:
    wp = _wall_points(3, 2) if wall_points is None else np.asarray(wall_points, dtype=float)
    grid = grid or VoxelGrid((-0.15, -0.1, 0.7), (0.15, 0.1, 0.2), (4, 3, 3))
    return TransportGeometry(
        wall_points=wp,
        wall_normals=np.tile([0.0, 0.0, 1.0], (wp.shape[0], 1)),
        camera_position=[0.6, 0.1, 1.8],
        laser_origin=[-0.5, -0.1, 1.9],
        laser_spot=laser_spot,
        laser_normal=[0.0, 0.0, 1.0],
        grid=grid,
        bins=bins,
        active=active,
        kernel=kernel,
        pulse_fwhm_ns=FWHM_NS if kernel == "gaussian" else None,
        scale=scale,
    )


def dense_of(op) -> np.ndarray:
    """The operator as a dense float64 matrix, one forward call per basis vector."""
    cols = []
    for j in range(op.isize):
        e = np.zeros(op.isize, dtype=op.dtype)
        e[j] = 1
        cols.append(op.forward(e.reshape(op.ishape)).ravel().astype(np.float64))
    return np.stack(cols, axis=1)


def assert_close_f32(actual, expected, what=""):
    """Agreement to float32 rounding, relative to the largest entry."""
    actual = np.asarray(actual, dtype=np.float64)
    expected = np.asarray(expected, dtype=np.float64)
    scale = np.max(np.abs(expected))
    assert scale > 0, f"{what}: reference is identically zero, the comparison would be vacuous"
    err = np.max(np.abs(actual - expected))
    assert err <= 2e-6 * scale, f"{what}: max error {err:.3e} vs scale {scale:.3e}"


# --------------------------------------------------------------------------------------
# geometry sanity of the test scene itself
# --------------------------------------------------------------------------------------
def test_scene_window_holds_every_contribution():
    """Guard for the tests below: every voxel's full weight lands inside FULL_BINS."""
    for kernel in KERNELS:
        geom = make_geom(kernel)
        mat = build_sparse(geom)
        # The sum of a column over one pixel's bins equals a_n(x) for every pair.
        col_sums = np.asarray(mat.toarray()).reshape(geom.n_pixels, geom.n_bins, -1).sum(axis=1)
        ref = np.stack([brute_force_transient(geom, e.reshape(geom.ishape)).sum(axis=1)
                        for e in np.eye(geom.grid.size)], axis=1)
        assert np.all(ref > 0)
        np.testing.assert_allclose(col_sums, ref, rtol=2e-6)


# --------------------------------------------------------------------------------------
# dot tests
# --------------------------------------------------------------------------------------
def _dot_geom(kernel, masked):
    grid = VoxelGrid((-0.2, -0.15, 0.7), (0.1, 0.1, 0.15), (5, 4, 5))
    active = None
    if masked:
        active = np.random.default_rng(3).random(grid.shape) < 0.6
    return make_geom(kernel, wall_points=_wall_points(6, 5), grid=grid, active=active,
                     bins=TimeBins(17.0, 0.12, 60))


@pytest.mark.parametrize("masked", [False, True], ids=["all", "masked"])
@pytest.mark.parametrize("form", ["sparse", "procedural"])
@pytest.mark.parametrize("kernel", KERNELS)
def test_dot_test_float32(kernel, form, masked):
    geom = _dot_geom(kernel, masked)
    op = SparseTransport(geom) if form == "sparse" else ProceduralTransport(geom, chunk_pixels=7)
    assert op.dtype == np.float32
    dense = build_sparse(geom).toarray().astype(np.float64)
    op_norm = math.sqrt(np.linalg.eigvalsh(dense.T @ dense)[-1])  # ||P||_2 from the Gram matrix
    rng = np.random.default_rng(11)
    for _ in range(3):
        x = rng.standard_normal(op.ishape).astype(np.float32)
        y = rng.standard_normal(op.oshape).astype(np.float32)
        ax, ahy = op.forward(x), op.adjoint(y)
        assert ax.dtype == np.float32 and ahy.dtype == np.float32
        assert ax.shape == geom.oshape and ahy.shape == geom.ishape
        lhs = np.vdot(ax.astype(np.float64), y.astype(np.float64))
        rhs = np.vdot(x.astype(np.float64), ahy.astype(np.float64))
        bound = 1e-5 * op_norm * np.linalg.norm(x) * np.linalg.norm(y)
        assert abs(lhs - rhs) <= bound, (lhs, rhs, bound)
    assert dot_test(op, rng=np.random.default_rng(5)) < 1e-5


@pytest.mark.parametrize("window", ["full", "cut_end"])
@pytest.mark.parametrize("kernel", KERNELS)
def test_procedural_column_norms_are_the_matrix_ones(kernel, window):
    """``ProceduralTransport.column_square_sums`` is exact: the squared column norms of the sparse
    matrix, with and without row weights, taps outside the window left out."""
    from nlospipe.forward.assembly import column_norms

    geom = _dot_geom(kernel, masked=True)
    if window == "cut_end":
        geom = make_geom(kernel, wall_points=_wall_points(6, 5), grid=geom.grid, active=geom.active,
                         bins=TimeBins(17.0, 0.12, 25))
    dense = build_sparse(geom).toarray().astype(np.float64)
    proc = ProceduralTransport(geom, chunk_pixels=7)
    np.testing.assert_allclose(proc.column_square_sums().ravel(), (dense ** 2).sum(axis=0), rtol=1e-5,
                               atol=1e-12 * (dense ** 2).sum(axis=0).max())
    weights = np.random.default_rng(2).random(geom.oshape)
    want = ((weights.reshape(-1, 1) * dense) ** 2).sum(axis=0)
    np.testing.assert_allclose(proc.column_square_sums(weights).ravel(), want, rtol=1e-5, atol=1e-12 * want.max())
    np.testing.assert_allclose(column_norms(proc, row_weights=weights).ravel(), np.sqrt(want), rtol=1e-5,
                               atol=1e-6 * np.sqrt(want).max())


# --------------------------------------------------------------------------------------
# sparse == procedural == brute force
# --------------------------------------------------------------------------------------
# windows: the full one; one cut after ~1/3 of the arrivals; one starting in the middle
WINDOWS = {
    "full": FULL_BINS,
    "cut_end": TimeBins(17.0, 0.16, 12),
    "cut_start": TimeBins(17.0 + 20 * 0.16, 0.16, 20),
}


@pytest.mark.parametrize("window", list(WINDOWS))
@pytest.mark.parametrize("kernel", KERNELS)
def test_sparse_equals_procedural_equals_brute_force(kernel, window):
    geom = make_geom(kernel, bins=WINDOWS[window])
    sparse_op = SparseTransport(geom)
    proc_op = ProceduralTransport(geom, chunk_pixels=4)

    dense_sparse = sparse_op.matrix.toarray().astype(np.float64)
    dense_proc = dense_of(proc_op)
    dense_brute = np.stack([brute_force_transient(geom, e.reshape(geom.ishape)).ravel()
                            for e in np.eye(geom.grid.size)], axis=1)
    assert dense_brute.shape == (6 * geom.n_bins, 36)
    assert_close_f32(dense_sparse, dense_brute, "sparse vs brute force")
    assert_close_f32(dense_proc, dense_brute, "procedural vs brute force")

    # the adjoints are the transposes of the same matrix
    y = np.random.default_rng(1).standard_normal(geom.oshape).astype(np.float32)
    ref_adj = dense_brute.T @ y.ravel().astype(np.float64)
    assert_close_f32(sparse_op.adjoint(y).ravel(), ref_adj, "sparse adjoint")
    assert_close_f32(proc_op.adjoint(y).ravel(), ref_adj, "procedural adjoint")

    # and a random volume through all three
    v = np.random.default_rng(2).random(geom.ishape)
    ref = brute_force_transient(geom, v)
    assert_close_f32(sparse_op.forward(v.astype(np.float32)), ref, "sparse forward")
    assert_close_f32(proc_op.forward(v.astype(np.float32)), ref, "procedural forward")


# --------------------------------------------------------------------------------------
# active mask
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", KERNELS)
def test_active_mask_zeroes_inactive_columns(kernel):
    full = make_geom(kernel)
    active = np.zeros(full.ishape, dtype=bool)
    active[0, 0, 0] = active[1, 2, 1] = active[3, 1, 2] = active[2, 0, 2] = True
    geom = make_geom(kernel, active=active)
    cols = active.ravel()

    full_dense = build_sparse(full).toarray()
    dense = build_sparse(geom).toarray()
    assert np.all(dense[:, ~cols] == 0)
    np.testing.assert_array_equal(dense[:, cols], full_dense[:, cols])
    assert np.all(np.abs(dense[:, cols]).sum(axis=0) > 0)

    proc = ProceduralTransport(geom)
    assert_close_f32(dense_of(proc), dense, "procedural with mask")
    # values at inactive voxels are ignored by forward; the adjoint is zero there
    v = np.random.default_rng(4).random(geom.ishape).astype(np.float32)
    v_active_only = np.where(active, v, 0).astype(np.float32)
    np.testing.assert_allclose(proc.forward(v), proc.forward(v_active_only), rtol=0, atol=0)
    np.testing.assert_allclose(SparseTransport(geom).forward(v), proc.forward(v_active_only),
                               rtol=1e-5, atol=1e-6 * np.abs(dense).max())
    y = np.random.default_rng(5).random(geom.oshape).astype(np.float32)
    assert np.all(proc.adjoint(y)[~active] == 0)
    assert np.all(SparseTransport(geom).adjoint(y)[~active] == 0)
    assert_close_f32(brute_force_transient(geom, v).ravel(), dense @ v.ravel(), "brute force with mask")


def test_empty_mask_gives_the_zero_operator():
    geom = make_geom("gaussian", active=np.zeros((4, 3, 3), dtype=bool))
    assert build_sparse(geom).nnz == 0
    op = ProceduralTransport(geom, chunk_pixels=2, n_threads=2)
    assert np.all(op.forward(np.ones(geom.ishape, np.float32)) == 0)
    assert np.all(op.adjoint(np.ones(geom.oshape, np.float32)) == 0)
    assert estimate_sparse_bytes(geom) == sparse_nbytes(build_sparse(geom))


def test_all_true_mask_equals_no_mask():
    geom = make_geom()
    masked = make_geom(active=np.ones(geom.ishape, dtype=bool))
    assert (build_sparse(geom) != build_sparse(masked)).nnz == 0
    assert geom.geometry_hash() == masked.geometry_hash()


# --------------------------------------------------------------------------------------
# physics cases with known answers (Eqs. 6 and 9 by hand)
# --------------------------------------------------------------------------------------
# One voxel and one pixel placed on 3-4-5 triangles:
#   l = (0, 0, 0), x = (0.3, 0, 0.4), w = (0.6, 0, 0), normals +z
#   |x - l| = |x - w| = 0.5 m, cos(x - l, n_l) = cos(x - w, n_w) = 0.4 / 0.5 = 0.8
#   g = 0.8 * 0.8 / (0.5^2 * 0.5^2) = 10.24 m^-4                          (Eq. 6)
#   l0 = (0, 0, 3): |l0 - l| = 3 m;  c = (0.6, 0, 2): |w - c| = 2 m
#   tau = (3 + 0.5 + 0.5 + 2) m / c_light = 6 m / c_light                 (Eq. 9)
#   voxel face dx * dy = 0.05 m * 0.04 m = 0.002 m^2, scale = 3
#   amplitude = 3 * 10.24 * 0.002 = 0.06144
HAND_TAU_NS = 6.0 / C_LIGHT_M_PER_NS
HAND_AMPLITUDE = 0.06144
HAND_STEP_NS = 0.1


def hand_geom(kernel: str, start_ns: float, count: int = 40, fwhm_ns: float | None = None,
              scale: float = 3.0) -> TransportGeometry:
    return TransportGeometry(
        wall_points=[[0.6, 0.0, 0.0]],
        wall_normals=[[0.0, 0.0, 1.0]],
        camera_position=[0.6, 0.0, 2.0],
        laser_origin=[0.0, 0.0, 3.0],
        laser_spot=[0.0, 0.0, 0.0],
        laser_normal=[0.0, 0.0, 1.0],
        grid=VoxelGrid((0.3, 0.0, 0.4), (0.05, 0.04, 0.1), (1, 1, 1)),
        bins=TimeBins(start_ns, HAND_STEP_NS, count),
        kernel=kernel,
        pulse_fwhm_ns=fwhm_ns,
        scale=scale,
    )


def _transients(geom):
    """Transient of the single unit voxel by all three implementations, float64 ``(T,)``."""
    one = np.ones(geom.ishape, dtype=np.float32)
    return {
        "sparse": SparseTransport(geom).forward(one)[0].astype(np.float64),
        "procedural": ProceduralTransport(geom).forward(one)[0].astype(np.float64),
        "brute": brute_force_transient(geom, one)[0],
    }


@pytest.mark.parametrize("k_centre", [0, 7, 39])
def test_linear_kernel_on_bin_centre_puts_all_weight_in_that_bin(k_centre):
    geom = hand_geom("linear", start_ns=HAND_TAU_NS - k_centre * HAND_STEP_NS)
    assert abs(geom.bins.centres_ns()[k_centre] - HAND_TAU_NS) < 1e-12
    for name, i in _transients(geom).items():
        assert i[k_centre] == pytest.approx(HAND_AMPLITUDE, rel=1e-6), name
        others = np.delete(i, k_centre)
        assert np.all(np.abs(others) <= 1e-6 * HAND_AMPLITUDE), name


def test_linear_kernel_between_bins_interpolates():
    # tau a quarter of a step past the centre of bin 10: 3/4 in bin 10, 1/4 in bin 11
    geom = hand_geom("linear", start_ns=HAND_TAU_NS - 10.25 * HAND_STEP_NS)
    for name, i in _transients(geom).items():
        assert i[10] == pytest.approx(0.75 * HAND_AMPLITUDE, rel=1e-5), name
        assert i[11] == pytest.approx(0.25 * HAND_AMPLITUDE, rel=1e-5), name
        assert np.sum(np.abs(np.delete(i, [10, 11]))) <= 1e-6 * HAND_AMPLITUDE, name


def test_amplitude_scales_with_scale_and_inverse_square():
    """Moving the voxel to twice the distance along the same rays divides g by 16."""
    near = hand_geom("linear", start_ns=HAND_TAU_NS - 7 * HAND_STEP_NS, scale=1.0)
    i_near = _transients(near)["brute"].sum()
    assert i_near == pytest.approx(HAND_AMPLITUDE / 3.0, rel=1e-12)
    # l and w at (0,0,0) and (1.2,0,0), x = (0.6,0,0.8): both distances 1 m, cosines 0.8
    far = TransportGeometry(
        wall_points=[[1.2, 0.0, 0.0]], wall_normals=[[0.0, 0.0, 1.0]],
        camera_position=[1.2, 0.0, 2.0], laser_origin=[0.0, 0.0, 3.0],
        laser_spot=[0.0, 0.0, 0.0], laser_normal=[0.0, 0.0, 1.0],
        grid=VoxelGrid((0.6, 0.0, 0.8), (0.05, 0.04, 0.1), (1, 1, 1)),
        bins=TimeBins(7.0 / C_LIGHT_M_PER_NS - 7 * HAND_STEP_NS, HAND_STEP_NS, 40),
    )
    for name, i in _transients(far).items():
        assert i.sum() == pytest.approx(0.64 * 0.002, rel=1e-6), name  # g = 0.64 / 1^4
        assert np.argmax(i) == 7, name  # tau = (3 + 1 + 1 + 2) m / c


def test_voxel_behind_the_wall_contributes_nothing():
    geom = TransportGeometry(
        wall_points=[[0.6, 0.0, 0.0]], wall_normals=[[0.0, 0.0, 1.0]],
        camera_position=[0.6, 0.0, 2.0], laser_origin=[0.0, 0.0, 3.0],
        laser_spot=[0.0, 0.0, 0.0], laser_normal=[0.0, 0.0, 1.0],
        grid=VoxelGrid((0.3, 0.0, -0.4), (0.05, 0.04, 0.1), (1, 1, 1)),
        bins=TimeBins(HAND_TAU_NS - 7 * HAND_STEP_NS, HAND_STEP_NS, 40),
    )
    for name, i in _transients(geom).items():
        assert np.all(i == 0), name
    assert build_sparse(geom).nnz == 0


@pytest.mark.parametrize("offset_bins", [0.0, 0.37, 0.5])
def test_gaussian_kernel_weights_sum_to_one(offset_bins):
    fwhm = 0.5
    geom = hand_geom("gaussian", start_ns=HAND_TAU_NS - (19 + offset_bins) * HAND_STEP_NS,
                     fwhm_ns=fwhm)
    sigma = fwhm / (2 * math.sqrt(2 * math.log(2)))
    t = geom.bins.centres_ns()
    # far from the edges: 3 sigma = 0.64 ns = 6.4 bins on each side of bin 19
    assert t[0] < HAND_TAU_NS - 3 * sigma - HAND_STEP_NS and t[-1] > HAND_TAU_NS + 3 * sigma + HAND_STEP_NS
    for name, i in _transients(geom).items():
        w = i / HAND_AMPLITUDE
        assert w.sum() == pytest.approx(1.0, rel=1e-6), name
        assert np.all(w >= 0), name
        # mean at tau, width of the pulse: variance of a Gaussian truncated at 3 sigma,
        # 1 - 6 phi(3) / erf(3 / sqrt 2) = 0.97334, plus the bin width^2 / 12
        mean = np.sum(w * t)
        var = np.sum(w * (t - mean) ** 2)
        assert mean == pytest.approx(HAND_TAU_NS, abs=1e-3 * HAND_STEP_NS), name
        expected_var = 0.97334 * sigma**2 + HAND_STEP_NS**2 / 12
        assert var == pytest.approx(expected_var, rel=0.02), name
        # truncation: nothing beyond tau +- (3 sigma + half a bin)
        assert np.all(w[np.abs(t - HAND_TAU_NS) > 3 * sigma + HAND_STEP_NS / 2] == 0), name


@pytest.mark.parametrize("kernel", KERNELS)
def test_contributions_outside_the_window_are_dropped(kernel):
    fwhm = 0.5 if kernel == "gaussian" else None
    # window entirely before / after the arrival: nothing at all
    for start in (HAND_TAU_NS - 60 * HAND_STEP_NS, HAND_TAU_NS + 10 * HAND_STEP_NS):
        geom = hand_geom(kernel, start_ns=start, fwhm_ns=fwhm)
        for name, i in _transients(geom).items():
            assert np.all(i == 0), (name, start)
        assert build_sparse(geom).nnz == 0
    # a window cut through the pulse keeps the in-window weights unchanged, no renormalisation
    start_full = HAND_TAU_NS - 19.3 * HAND_STEP_NS
    full = _transients(hand_geom(kernel, start_ns=start_full, fwhm_ns=fwhm))
    head = _transients(hand_geom(kernel, start_ns=start_full, count=20, fwhm_ns=fwhm))
    tail = _transients(hand_geom(kernel, start_ns=start_full + 20 * HAND_STEP_NS, count=20,
                                 fwhm_ns=fwhm))
    for name in full:
        np.testing.assert_allclose(head[name], full[name][:20], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(tail[name], full[name][20:], rtol=1e-6, atol=1e-9)
        assert 0 < head[name].sum() < full[name].sum() - 1e-3 * HAND_AMPLITUDE
        assert 0 < tail[name].sum() < full[name].sum() - 1e-3 * HAND_AMPLITUDE


# --------------------------------------------------------------------------------------
# chunking
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", KERNELS)
def test_procedural_chunk_sizes_and_threads_agree(kernel):
    geom = make_geom(kernel, wall_points=_wall_points(5, 3))  # 15 pixels
    rng = np.random.default_rng(8)
    v = rng.random(geom.ishape).astype(np.float32)
    y = rng.standard_normal(geom.oshape).astype(np.float32)
    ref = ProceduralTransport(geom, chunk_pixels=15, n_threads=1)
    ref_fwd, ref_adj = ref.forward(v), ref.adjoint(y)
    assert np.abs(ref_fwd).max() > 0 and np.abs(ref_adj).max() > 0
    for chunk in (1, 2, 4, 7, 100, None):
        for threads in (1, 3):
            op = ProceduralTransport(geom, chunk_pixels=chunk, n_threads=threads)
            assert_close_f32(op.forward(v), ref_fwd, f"forward chunk={chunk} threads={threads}")
            assert_close_f32(op.adjoint(y), ref_adj, f"adjoint chunk={chunk} threads={threads}")


def test_build_sparse_chunk_sizes_agree_and_report_progress():
    geom = make_geom("gaussian", wall_points=_wall_points(5, 3))
    ref = build_sparse(geom, chunk_pixels=15)
    for chunk in (1, 4, 6):
        calls = []
        # build_sparse calls progress synchronously, before it returns, so the late-bound calls is this iteration's
        mat = build_sparse(geom, chunk_pixels=chunk, progress=lambda d, t: calls.append((d, t)))  # noqa: B023
        assert (mat != ref).nnz == 0
        n_chunks = -(-15 // chunk)
        assert len(calls) == n_chunks and calls[-1] == (15, 15)
        assert [d for d, _ in calls] == sorted(d for d, _ in calls)


def test_bad_chunk_and_threads_raise():
    geom = make_geom()
    with pytest.raises(ValueError, match="chunk_pixels"):
        ProceduralTransport(geom, chunk_pixels=0)
    with pytest.raises(ValueError, match="n_threads"):
        ProceduralTransport(geom, n_threads=0)
    with pytest.raises(ValueError, match="chunk_pixels"):
        build_sparse(geom, chunk_pixels=-1)


# --------------------------------------------------------------------------------------
# CSR layout and size estimate
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", KERNELS)
def test_csr_dtypes_and_layout(kernel):
    geom = make_geom(kernel)
    mat = build_sparse(geom)
    assert mat.format == "csr"
    assert mat.shape == (geom.n_pixels * geom.n_bins, geom.grid.size)
    assert mat.data.dtype == np.float32
    assert mat.indices.dtype == np.int32
    assert mat.indptr.dtype == np.int32
    assert np.all(mat.data != 0)  # no explicit zeros
    for r in range(mat.shape[0]):  # sorted, no duplicates
        idx = mat.indices[mat.indptr[r]:mat.indptr[r + 1]]
        assert np.all(np.diff(idx) > 0)
    op = SparseTransport(geom)
    assert op.matrix.data.dtype == np.float32 and op.matrix.indices.dtype == np.int32
    assert op.oshape == geom.oshape and op.ishape == geom.ishape


def test_sparse_transport_from_matrix():
    geom = make_geom()
    mat = build_sparse(geom)
    op = SparseTransport(mat, oshape=geom.oshape, ishape=geom.ishape)
    v = np.random.default_rng(0).random(geom.ishape).astype(np.float32)
    np.testing.assert_array_equal(op.forward(v), SparseTransport(geom).forward(v))
    with pytest.raises(ValueError, match="oshape"):
        SparseTransport(mat)


@pytest.mark.parametrize("kernel", KERNELS)
def test_estimate_sparse_bytes_within_20_percent(kernel):
    # 200 pixels over a larger wall patch, so the 64-pixel sample is a real extrapolation
    geom = make_geom(kernel, wall_points=_wall_points(20, 10, half_x=0.6, half_y=0.4),
                     bins=TimeBins(17.0, 0.16, 30))  # the window also cuts some arrivals
    mat = build_sparse(geom)
    actual = sparse_nbytes(mat)
    assert actual == mat.data.nbytes + mat.indices.nbytes + mat.indptr.nbytes
    est = estimate_sparse_bytes(geom)
    assert abs(est - actual) <= 0.2 * actual, (est, actual)
    # exact when every pixel is sampled
    assert estimate_sparse_nnz(geom, sample_pixels=geom.n_pixels) == mat.nnz
    assert estimate_sparse_bytes(geom, sample_pixels=10**6) == actual


# --------------------------------------------------------------------------------------
# geometry hash
# --------------------------------------------------------------------------------------
def test_geometry_hash_is_stable_and_equal_for_equal_inputs():
    a = make_geom()
    b = make_geom()
    assert a.geometry_hash() == b.geometry_hash()
    assert a.geometry_hash() == a.geometry_hash()
    assert len(a.geometry_hash()) == 64 and int(a.geometry_hash(), 16) >= 0
    # lists vs arrays, -0.0 vs 0.0, a copy of the inputs: same operator, same hash
    c = TransportGeometry(
        wall_points=[list(p) for p in (a.wall_points * 1.0)],
        wall_normals=np.array(a.wall_normals) * np.where(np.array(a.wall_normals) == 0, -1.0, 1.0),
        camera_position=tuple(a.camera_position), laser_origin=list(a.laser_origin),
        laser_spot=list(a.laser_spot),
        laser_normal=[-0.0, 0.0, 1.0],
        grid=VoxelGrid(a.grid.origin, a.grid.voxel_size, a.grid.shape),
        bins=TimeBins(17, 0.16, 40), kernel="linear",
    )
    assert c.geometry_hash() == a.geometry_hash()
    # stable across runs and machines: pinned digest of the fixed scene
    assert a.geometry_hash() == PINNED_HASH


PINNED_HASH = "a2ac99db689434c8b83ada451c5f27917c9d579ec4a9a0b58f8d7c687799a3a1"


def _moved_wall_point(g):
    wp = np.array(g.wall_points)
    wp[3, 0] += 0.001  # one wall point moved by 1 mm
    return wp


CHANGES = {
    "wall_point_1mm": lambda: make_geom(wall_points=_moved_wall_point(make_geom())),
    "kernel": lambda: make_geom("gaussian"),
    "pulse_fwhm": lambda: TransportGeometry(**{**_kwargs(make_geom("gaussian")), "pulse_fwhm_ns": 0.31}),
    "bins_start": lambda: make_geom(bins=TimeBins(17.01, 0.16, 40)),
    "bins_step": lambda: make_geom(bins=TimeBins(17.0, 0.161, 40)),
    "bins_count": lambda: make_geom(bins=TimeBins(17.0, 0.16, 41)),
    "laser_spot": lambda: make_geom(laser_spot=(0.351, 0.05, 0.0)),
    "scale": lambda: make_geom(scale=2.0),
    "grid": lambda: make_geom(grid=VoxelGrid((-0.15, -0.1, 0.7), (0.15, 0.1, 0.2), (4, 3, 4))),
    "active": lambda: make_geom(active=np.arange(36).reshape(4, 3, 3) != 5),
    "camera": lambda: TransportGeometry(**{**_kwargs(make_geom()), "camera_position": [0.6, 0.1, 1.801]}),
    "c_light": lambda: TransportGeometry(**{**_kwargs(make_geom()), "c_light": 0.3}),
}


def _kwargs(g):
    return dict(wall_points=g.wall_points, wall_normals=g.wall_normals, camera_position=g.camera_position,
                laser_origin=g.laser_origin, laser_spot=g.laser_spot, laser_normal=g.laser_normal,
                grid=g.grid, bins=g.bins, active=g.active, kernel=g.kernel,
                pulse_fwhm_ns=g.pulse_fwhm_ns, scale=g.scale, c_light=g.c_light)


@pytest.mark.parametrize("change", list(CHANGES))
def test_geometry_hash_changes_with_any_input(change):
    base = make_geom("gaussian") if change == "pulse_fwhm" else make_geom()
    changed = CHANGES[change]()
    assert changed.geometry_hash() != base.geometry_hash()


def test_geometry_is_read_only():
    g = make_geom()
    with pytest.raises(ValueError):
        g.wall_points[0, 0] = 1.0
    src = _wall_points(3, 2)
    g2 = make_geom(wall_points=src)
    h = g2.geometry_hash()
    src[0, 0] = 5.0  # mutating the caller's array changes neither the geometry nor its hash
    assert g2.wall_points[0, 0] != 5.0
    assert make_geom(wall_points=_wall_points(3, 2)).geometry_hash() == h


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad, match", [
    (dict(wall_normals=np.tile([0.0, 0.0, 2.0], (6, 1))), "wall_normals"),
    (dict(wall_normals=np.tile([0.0, 0.0, 1.0], (5, 1))), "wall_normals"),
    (dict(laser_normal=[0.0, 1.0, 1.0]), "laser_normal"),
    (dict(wall_points=np.zeros((0, 3)), wall_normals=np.zeros((0, 3))), "wall_points"),
    (dict(kernel="box"), "kernel"),
    (dict(kernel="gaussian", pulse_fwhm_ns=None), "pulse_fwhm_ns"),
    (dict(kernel="gaussian", pulse_fwhm_ns=-1.0), "pulse_fwhm_ns"),
    (dict(pulse_fwhm_ns=0.3), "pulse_fwhm_ns"),
    (dict(active=np.ones((4, 3, 3))), "active"),
    (dict(active=np.ones((3, 3, 3), dtype=bool)), "active"),
    (dict(camera_position=[0.0, np.nan, 1.0]), "camera_position"),
    (dict(c_light=0.0), "c_light"),
])
def test_geometry_validation(bad, match):
    with pytest.raises(ValueError, match=match):
        TransportGeometry(**{**_kwargs(make_geom()), **bad})


@pytest.mark.parametrize("args", [(0.0, 0.0, 10), (0.0, -1.0, 10), (0.0, 0.1, 0), (math.inf, 0.1, 3)])
def test_time_bins_validation(args):
    with pytest.raises(ValueError):
        TimeBins(*args)


def test_brute_force_rejects_wrong_shape():
    with pytest.raises(ValueError, match="shape"):
        brute_force_transient(make_geom(), np.zeros((3, 3, 4)))


@pytest.mark.parametrize("window", sorted(WINDOWS))
def test_compiled_linear_build_equals_the_chunked_one(window):
    """build_sparse's compiled path for the linear kernel (no chunk_pixels) gives the chunked numpy
    path's matrix: the same rows and columns, values to float32 rounding."""
    geom = make_geom("linear", bins=WINDOWS[window], wall_points=_wall_points(5, 4))
    compiled, chunked = build_sparse(geom), build_sparse(geom, chunk_pixels=3)
    np.testing.assert_array_equal(compiled.indptr, chunked.indptr)
    np.testing.assert_array_equal(compiled.indices, chunked.indices)
    np.testing.assert_allclose(compiled.data, chunked.data, rtol=2e-6, atol=0)


@pytest.mark.parametrize("window", sorted(WINDOWS))
def test_the_directly_built_transpose_equals_the_transpose_of_p(window):
    """build_linear_transpose gives bin_major_transpose(P)'s rows (entries in pixel order instead of
    sorted), and a SparseTransport built from the geometry uses it: its adjoint is P^T y."""
    geom = make_geom("linear", bins=WINDOWS[window], wall_points=_wall_points(5, 4))
    matrix = build_sparse(geom)
    direct = build_linear_transpose(geom)
    want = bin_major_transpose(matrix, geom.n_pixels, geom.n_bins)
    got = direct.copy()
    got.sort_indices()
    np.testing.assert_array_equal(got.indptr, want.indptr)
    np.testing.assert_array_equal(got.indices, want.indices)
    np.testing.assert_array_equal(got.data, want.data)
    op = SparseTransport(geom)
    y = np.random.default_rng(4).standard_normal(op.oshape).astype(np.float32)
    np.testing.assert_allclose(op.adjoint(y).ravel(), matrix.T @ y.ravel(), rtol=1e-4,
                               atol=1e-5 * np.abs(matrix.data).max())
    with pytest.raises(ValueError, match="no compiled transpose"):
        build_linear_transpose(make_geom("gaussian", bins=WINDOWS[window], wall_points=_wall_points(5, 4)))


def test_the_stage_operator_builds_its_transpose_only_for_an_adjoint():
    """build_operator (the stages' P) leaves P^T to the first adjoint, built then from the
    geometry's compiled loops: NNLS, which takes one pass over P, never pays for it."""
    from nlospipe.reconstruction.operator_cache import build_operator

    geom = make_geom("linear", bins=WINDOWS[sorted(WINDOWS)[0]], wall_points=_wall_points(5, 4))
    op, _ = build_operator(geom)
    assert op._matrix_t is None and op._transpose_geom is geom  # P^T will come from the compiled loops
    y = np.random.default_rng(5).standard_normal(op.oshape).astype(np.float32)
    np.testing.assert_allclose(op.adjoint(y).ravel(), op.matrix.T @ y.ravel(), rtol=1e-4,
                               atol=1e-5 * np.abs(op.matrix.data).max())
    got = op.matrix_t.copy()
    got.sort_indices()
    np.testing.assert_array_equal(got.indices, bin_major_transpose(op.matrix, geom.n_pixels, geom.n_bins).indices)
    with pytest.raises(ValueError, match="linear kernel"):
        SparseTransport(op.matrix, oshape=op.oshape, ishape=op.ishape,
                        transpose_geom=make_geom("gaussian", bins=WINDOWS[sorted(WINDOWS)[0]],
                                                 wall_points=_wall_points(5, 4)))


def test_the_memory_check_counts_what_the_solve_holds_besides_the_matrix():
    """build_operator refuses above --max-memory: the matrix, plus its transpose where the solve
    applies it, plus the one-pass kernel's indices where it reads P in one pass."""
    from nlospipe.errors import NlosError
    from nlospipe.forward.operator import estimate_sparse_bytes
    from nlospipe.reconstruction.operator_cache import ONE_PASS_MEMORY_FACTOR, build_operator

    geom = make_geom("linear", bins=WINDOWS[sorted(WINDOWS)[0]], wall_points=_wall_points(5, 4))
    matrix_gb = estimate_sparse_bytes(geom) / 1e9
    for transpose, one_pass in ((False, True), (True, False), (True, True)):
        factor = 1.0 + transpose + ONE_PASS_MEMORY_FACTOR * one_pass
        op, _ = build_operator(geom, max_memory_gb=1.01 * factor * matrix_gb, transpose=transpose, one_pass=one_pass)
        assert op.matrix.nnz > 0
        with pytest.raises(NlosError, match="above --max-memory"):
            build_operator(geom, max_memory_gb=0.99 * factor * matrix_gb, transpose=transpose, one_pass=one_pass)


def test_concurrent_adjoints_build_the_transpose_once(monkeypatch):
    """Two threads that take the first adjoint at once share one P^T (the lazy transpose is made
    under a lock), and both get the right answer."""
    import threading
    import time

    import nlospipe.forward.operator as operator_module

    geom = make_geom("linear", bins=WINDOWS[sorted(WINDOWS)[0]], wall_points=_wall_points(5, 4))
    op = SparseTransport(geom)
    builds = []
    real_build = operator_module.build_linear_transpose
    started = threading.Barrier(2)

    def slow_build(g):
        builds.append(threading.get_ident())
        time.sleep(0.05)  # long enough for the other thread to arrive while P^T is being built
        return real_build(g)

    monkeypatch.setattr(operator_module, "build_linear_transpose", slow_build)
    y = np.random.default_rng(6).standard_normal(op.oshape).astype(np.float32)
    results = [None, None]

    def adjoint(k):
        started.wait()
        results[k] = op.adjoint(y)

    threads = [threading.Thread(target=adjoint, args=(k,)) for k in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(builds) == 1
    want = op.matrix.T @ y.ravel()
    for got in results:
        np.testing.assert_allclose(got.ravel(), want, rtol=1e-4, atol=1e-5 * np.abs(op.matrix.data).max())
