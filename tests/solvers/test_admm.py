"""ADMM + IRL1 (nlospipe.solvers.admm) on small problems with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from nlospipe.forward.operator import SparseTransport, TimeBins, TransportGeometry
from nlospipe.grid import VoxelGrid
from nlospipe.solvers.admm import ADMMSettings, HeightFieldADMM, solve_irl1
from nlospipe.solvers.gradient import GradientXY
from nlospipe.solvers.linop import Identity, MatrixLinop, Vstack, dot_test


def _transport(nx=5, ny=5, nz=6, pixels=8):
    """A small but realistic P: a wall patch grid, one laser spot, a 6 x 5 x 5 volume."""
    xs, ys = np.meshgrid(np.linspace(-0.5, 0.5, pixels), np.linspace(-0.5, 0.5, pixels))
    wall = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    grid = VoxelGrid((-0.3, -0.3, 0.8), (0.15, 0.15, 0.15), (nz, ny, nx))
    geom = TransportGeometry(wall_points=wall, wall_normals=np.tile([0.0, 0.0, 1.0], (len(wall), 1)),
                             camera_position=[1.0, 0.0, 1.5], laser_origin=[1.1, 0.0, 1.5],
                             laser_spot=[-0.6, 0.0, 0.0], laser_normal=[0.0, 0.0, 1.0], grid=grid,
                             bins=TimeBins(19.0, 0.1, 100))
    return SparseTransport(geom)


def _planted(shape, rng):
    """A height field: four columns, each with one voxel of value 1 at a random depth."""
    v = np.zeros(shape, np.float32)
    nz, ny, nx = shape
    cols = rng.choice(ny * nx, size=4, replace=False)
    depths = rng.integers(0, nz, size=4)
    for c, z in zip(cols, depths):
        v[z, c // nx, c % nx] = 1.0
    return v, cols, depths


def test_k_operator_passes_the_dot_test_in_float32():
    shape = (4, 5, 6)
    k = Vstack([GradientXY(shape, np.float32), Identity(shape), Identity(shape)])
    assert dot_test(k, np.random.default_rng(1)) < 1e-5


@pytest.mark.parametrize("variant", ["exact", "linearized"])
def test_irl1_recovers_a_planted_height_field(variant):
    rng = np.random.default_rng(4)
    op = _transport()
    v_true, cols, depths = _planted(op.ishape, rng)
    data = op.forward(v_true)
    settings = ADMMSettings(variant=variant, max_iter=600 if variant == "linearized" else 150, l1_weight=0.02,
                            tv_weight=0.0, cg_iterations=20)
    column_norms = np.sqrt(np.bincount(op.matrix.indices, op.matrix.data.astype(float) ** 2, op.matrix.shape[1]))
    v = solve_irl1(op, data, settings, column_norms=column_norms).volume
    nz, ny, nx = op.ishape
    peaks = v.reshape(nz, -1).max(axis=0)
    found = np.argsort(peaks)[-4:]
    assert set(found) == set(cols)
    assert list(v.reshape(nz, -1)[:, cols].argmax(axis=0)) == list(depths)
    others = np.setdiff1d(np.arange(ny * nx), cols)
    assert peaks[others].max() < 0.2 * peaks[cols].min()
    if variant == "exact":
        # amplitudes: within 30 % after the L1 shrinkage (column-weighted, so weak voxels survive).
        # The linearised variant (paper Alg. 1) takes a gradient-like step of size mu ~ 1/(2 rho ||K||^2)
        # on the data term and is still short of these amplitudes after 600 iterations; its
        # convergence is measured in docs/benchmarks.md rather than asserted here.
        np.testing.assert_allclose(v.reshape(nz, -1)[depths, cols], 1.0, rtol=0.3)


def test_without_column_weighting_a_weakly_seen_voxel_is_suppressed():
    """The reason for column weighting: plain L1 shrinks the voxel the data sees least the most."""
    rng = np.random.default_rng(4)
    op = _transport()
    v_true, cols, depths = _planted(op.ishape, rng)
    data = op.forward(v_true)
    settings = ADMMSettings(max_iter=150, l1_weight=0.02, tv_weight=0.0, cg_iterations=20)
    nz = op.ishape[0]
    plain = solve_irl1(op, data, settings).volume.reshape(nz, -1)[depths, cols]
    norms = np.sqrt(np.bincount(op.matrix.indices, op.matrix.data.astype(float) ** 2, op.matrix.shape[1]))
    weighted = solve_irl1(op, data, settings, column_norms=norms).volume.reshape(nz, -1)[depths, cols]
    weakest = np.argmin(norms.reshape(nz, -1)[depths, cols])
    assert weighted[weakest] > 0.7
    assert plain[weakest] < 0.5 * weighted[weakest]


def test_objective_decreases_and_history_is_recorded():
    rng = np.random.default_rng(5)
    op = _transport()
    v_true, _, _ = _planted(op.ishape, rng)
    data = op.forward(v_true) + 0.01 * rng.standard_normal(op.oshape).astype(np.float32) * op.forward(v_true).max()
    seen = []
    result = solve_irl1(op, data, ADMMSettings(max_iter=40, irl1_rounds=2), callback=seen.append)
    assert len(seen) == len(result.history) > 0
    first_round = [h.objective for h in result.history if h.round == 0]
    assert first_round[-1] < first_round[0]
    assert all(np.isfinite(h.primal_residual) and np.isfinite(h.dual_residual) for h in result.history)
    assert len(result.converged_rounds) == 2


def test_stops_on_residuals_before_max_iter_on_an_easy_problem():
    a = MatrixLinop(np.eye(12, dtype=np.float32), oshape=(12,), ishape=(3, 2, 2))
    data = np.zeros(12, np.float32)
    data[5] = 1.0
    result = solve_irl1(a, data, ADMMSettings(max_iter=500, irl1_rounds=1, tv_weight=0.0))
    assert result.converged_rounds == [True]
    assert len(result.history) < 500


def test_zero_data_gives_a_zero_volume_and_nan_data_is_refused():
    op = _transport()
    zero = solve_irl1(op, np.zeros(op.oshape, np.float32))
    assert not zero.volume.any()
    bad = np.zeros(op.oshape, np.float32)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        solve_irl1(op, bad)


def test_heightfield_and_nonnegativity_hold_for_the_split_variable():
    rng = np.random.default_rng(6)
    op = _transport()
    v_true, _, _ = _planted(op.ishape, rng)
    data = op.forward(v_true)
    solver = HeightFieldADMM(op, data, np.ones(op.ishape, np.float32), 0.0, 0.01 * np.abs(op.adjoint(data)).max(),
                             ADMMSettings(), k_norm_squared=10.0)
    for _ in range(5):
        solver.step()
    hf = solver.K.split(solver.j)[2]
    assert (np.count_nonzero(hf, axis=0) <= 1).all()
    assert (hf >= 0).all()


def test_the_returned_volume_is_nonnegative_where_the_settings_say_so():
    """The v-step's iterate may dip below 0 (4604 voxels of an imported board did, to -6 % of the
    peak); the volume returned under ``nonnegative`` does not, and ``--signed`` keeps the sign."""
    rng = np.random.default_rng(7)
    op = _transport()
    v_true, _, _ = _planted(op.ishape, rng)
    clean = op.forward(v_true)
    data = clean + 0.05 * np.abs(clean).max() * rng.standard_normal(op.oshape).astype(np.float32)
    settings = ADMMSettings(max_iter=20, irl1_rounds=1)
    assert (solve_irl1(op, data, settings).volume >= 0).all()
    signed = solve_irl1(op, data, ADMMSettings(max_iter=20, irl1_rounds=1, nonnegative=False, heightfield=False))
    assert (signed.volume < 0).any()


def test_settings_are_validated():
    with pytest.raises(ValueError, match="variant"):
        ADMMSettings(variant="fast")
    with pytest.raises(ValueError, match=r"l1_weight: -1.0 is out of range \(must be >= 0.0\)"):
        ADMMSettings(l1_weight=-1.0)


def test_preconditioned_solve_recovers_the_planted_height_field_in_volume_units():
    """``precondition`` solves for w = n v / max n; the returned volume is v again (A v ~ b)."""
    rng = np.random.default_rng(4)
    op = _transport()
    v_true, cols, depths = _planted(op.ishape, rng)
    data = op.forward(v_true)
    norms = np.sqrt(np.bincount(op.matrix.indices, op.matrix.data.astype(float) ** 2, op.matrix.shape[1]))
    settings = ADMMSettings(max_iter=150, l1_weight=0.02, tv_weight=0.0, cg_iterations=20, precondition=True)
    v = solve_irl1(op, data, settings, column_norms=norms).volume
    nz = op.ishape[0]
    flat = v.reshape(nz, -1)
    assert list(flat[:, cols].argmax(axis=0)) == list(depths)
    # IRL1 reweights by |w|, so the voxel the data sees least (smallest norm, smallest w) is shrunk
    # the most; the best-seen one keeps its amplitude
    seen = norms.reshape(nz, -1)[depths, cols]
    np.testing.assert_allclose(flat[depths, cols][np.argmax(seen)], 1.0, rtol=0.3)
    assert np.argmin(flat[depths, cols]) == np.argmin(seen)
    residual = np.linalg.norm(op.forward(v) - data) / np.linalg.norm(data)
    assert residual < 0.3
    # without column norms there is nothing to normalise by: the plain solve
    plain = solve_irl1(op, data, ADMMSettings(max_iter=5, precondition=False)).volume
    same = solve_irl1(op, data, ADMMSettings(max_iter=5, precondition=True)).volume
    np.testing.assert_array_equal(plain, same)


@pytest.mark.parametrize("precondition", [False, True])
def test_data_in_any_units_give_the_same_iterations_and_a_scaled_volume(precondition):
    """The data divided by their scale inside the solver: data scaled by 1e-6 or 1e6 take exactly
    the iterations of the unscaled ones (the absolute stopping tolerance no longer decides) and
    give the volume times that factor. Before, data in small units stopped after a few
    iterations per round (a review measured 3 against 63)."""
    rng = np.random.default_rng(7)
    op = _transport()
    v_true, _, _ = _planted(op.ishape, rng)
    data = op.forward(v_true)
    column_norms = np.sqrt(np.bincount(op.matrix.indices, op.matrix.data.astype(float) ** 2, op.matrix.shape[1]))
    settings = ADMMSettings(max_iter=80, irl1_rounds=2, precondition=precondition)
    base = solve_irl1(op, data, settings, column_norms=column_norms)
    assert 3 < len(base.history)
    for factor in (1e-6, 1e6):
        scaled = solve_irl1(op, (data * factor).astype(np.float32), settings, column_norms=column_norms)
        assert len(scaled.history) == len(base.history)
        np.testing.assert_allclose(scaled.volume / factor, base.volume, rtol=1e-3,
                                   atol=1e-4 * float(np.abs(base.volume).max()))
