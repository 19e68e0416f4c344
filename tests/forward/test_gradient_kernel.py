"""The one-pass least-squares gradient against float64 products, and the solvers' use of it."""

import numba
import numpy as np
import pytest
import scipy.sparse as sp

from nlospipe.forward.gradient_kernel import U16_MAX_COLUMNS, ResidualGradientKernel
from nlospipe.forward.operator import SparseTransport
from nlospipe.solvers.linop import Compose, MatrixLinop, Multiply
from nlospipe.solvers.nnls import NNLSSettings, solve_nnls
from nlospipe.solvers.power import operator_norm_squared


def _matrix(n_rows, n_cols, density, seed, empty_cols=()):
    rng = np.random.default_rng(seed)
    m = sp.random(n_rows, n_cols, density=density, format="csr", random_state=rng, dtype=np.float64)
    m = m.tolil()
    for c in empty_cols:
        m[:, c] = 0
    return m.tocsr().astype(np.float32)


def _reference(m, x, b, w):
    a = m.astype(np.float64)
    r = w * (a @ x.astype(np.float64)) - b
    return a.T @ (w * r), float(r @ r)


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("n_cols", [300, U16_MAX_COLUMNS + 10])
def test_gradient_and_misfit_match_float64(weighted, n_cols):
    m = _matrix(2000, n_cols, 2e-3 if n_cols > 1000 else 0.05, seed=n_cols)
    # one more entry in every column but 0 and 7, so the active columns are n_cols - 2
    cols = np.setdiff1d(np.arange(n_cols), [0, 7])
    m = (m + sp.csr_matrix((np.full(cols.size, 0.5, np.float32), (cols % 2000, cols)), shape=m.shape)).tolil()
    m[:, 0] = 0
    m[:, 7] = 0
    m = m.tocsr().astype(np.float32)
    rng = np.random.default_rng(1)
    x = rng.standard_normal(n_cols).astype(np.float32)
    b = rng.standard_normal(2000).astype(np.float32)
    w = rng.uniform(0.1, 1.0, 2000).astype(np.float32) if weighted else np.ones(2000, np.float32)
    kernel = ResidualGradientKernel(m)
    assert kernel.active.size == n_cols - 2
    assert kernel.cols.dtype == (np.uint16 if n_cols - 2 <= U16_MAX_COLUMNS else np.int32)
    gradient, misfit = kernel(x, b, w if weighted else None)
    ref_g, ref_m = _reference(m, x, b, w)
    assert gradient.dtype == np.float32 and gradient.shape == (n_cols,)
    assert np.linalg.norm(gradient - ref_g) <= 1e-5 * np.linalg.norm(ref_g)
    assert misfit == pytest.approx(ref_m, rel=1e-5)
    assert gradient[0] == 0 and gradient[7] == 0  # columns without entries stay 0


def test_zero_data_gives_the_normal_product_and_blocks_do_not_change_it():
    m = _matrix(500, 80, 0.1, seed=3)
    x = np.random.default_rng(2).standard_normal(80).astype(np.float32)
    one, m1 = ResidualGradientKernel(m, n_blocks=1)(x)
    many, m7 = ResidualGradientKernel(m, n_blocks=7)(x)
    a = m.astype(np.float64)
    ref = a.T @ (a @ x)
    for g in (one, many):
        assert np.linalg.norm(g - ref) <= 1e-5 * np.linalg.norm(ref)
    assert m1 == pytest.approx(m7, rel=1e-6) == pytest.approx(float(np.sum((a @ x) ** 2)), rel=1e-6)


def test_input_checks():
    m = _matrix(50, 20, 0.2, seed=4)
    kernel = ResidualGradientKernel(m)
    with pytest.raises(ValueError, match="x has 19 entries"):
        kernel(np.zeros(19, np.float32))
    with pytest.raises(ValueError, match="b has 3 entries"):
        kernel(np.zeros(20, np.float32), np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="row weights"):
        kernel(np.zeros(20, np.float32), None, np.ones(3, np.float32))
    with pytest.raises(TypeError, match="float32"):
        ResidualGradientKernel(m.astype(np.float64))
    with pytest.raises(TypeError, match="CSR"):
        ResidualGradientKernel(m.toarray())


def _transport(seed=5):
    m = _matrix(6 * 40, 3 * 4 * 5, 0.08, seed=seed, empty_cols=(2,))
    return SparseTransport(m, oshape=(6, 40), ishape=(3, 4, 5))


def test_sparse_transport_and_compose_fold_weights_and_column_scales():
    op = _transport()
    rng = np.random.default_rng(6)
    w = rng.uniform(0.2, 1.0, op.oshape).astype(np.float32)
    d = rng.uniform(0.5, 2.0, op.ishape).astype(np.float32)
    x = rng.standard_normal(op.ishape).astype(np.float32)
    b = rng.standard_normal(op.oshape).astype(np.float32)
    chain = Compose([Multiply(op.oshape, w), op, Multiply(op.ishape, d)])
    gradient, misfit = chain.residual_gradient(x, b)
    # the same through the generic path: a plain matrix with the same entries
    plain = Compose([Multiply(op.oshape, w), MatrixLinop(op.matrix, oshape=op.oshape, ishape=op.ishape),
                     Multiply(op.ishape, d)])
    ref_g, ref_m = plain.residual_gradient(x, b)
    assert np.allclose(gradient, ref_g, rtol=1e-4, atol=1e-5 * np.abs(ref_g).max())
    assert misfit == pytest.approx(ref_m, rel=1e-5)
    assert op._matrix_t is None  # the one-pass gradient never formed the transpose


def test_nnls_and_power_method_use_one_pass_and_agree_with_the_generic_operator():
    op = _transport(seed=8)
    rng = np.random.default_rng(9)
    truth = np.maximum(rng.standard_normal(op.ishape), 0).astype(np.float32)
    truth[0, 0, 2] = 0
    weights = rng.uniform(0.5, 1.0, op.oshape).astype(np.float32)
    data = (weights * op.forward(truth)).astype(np.float32)
    fused = Compose([Multiply(op.oshape, weights), op])
    generic = Compose([Multiply(op.oshape, weights), MatrixLinop(op.matrix, oshape=op.oshape, ishape=op.ishape)])
    norms = np.sqrt(np.asarray((op.matrix.multiply(op.matrix)).sum(axis=0)).ravel()).reshape(op.ishape)
    settings = NNLSSettings(max_iter=40, tol=0.0)
    a = solve_nnls(fused, data, norms, settings)
    assert op._matrix_t is None
    g = solve_nnls(generic, data, norms, settings)
    assert np.allclose(a.volume, g.volume, rtol=1e-3, atol=1e-4 * float(np.abs(g.volume).max()))
    assert operator_norm_squared(fused, start=np.ones(op.ishape, np.float32)) == pytest.approx(
        operator_norm_squared(generic, start=np.ones(op.ishape, np.float32)), rel=1e-5)
    # the adjoint still works (and forms the transpose on demand)
    y = rng.standard_normal(op.oshape).astype(np.float32)
    assert np.allclose(op.adjoint(y).ravel(), op.matrix.T @ y.ravel(), rtol=1e-5, atol=1e-5)
    assert op._matrix_t is not None


def test_threads_do_not_change_the_result_beyond_rounding():
    m = _matrix(3000, 500, 0.02, seed=10)
    x = np.random.default_rng(11).standard_normal(500).astype(np.float32)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, _ = ResidualGradientKernel(m)(x)
        numba.set_num_threads(before)
        many, _ = ResidualGradientKernel(m)(x)
    finally:
        numba.set_num_threads(before)
    assert np.linalg.norm(one - many) <= 1e-6 * np.linalg.norm(one)


def test_the_gradient_on_active_columns_is_the_full_one_restricted():
    m = _matrix(400, 60, 0.1, seed=12, empty_cols=(3, 40))
    kernel = ResidualGradientKernel(m)
    assert 3 not in kernel.active and 40 not in kernel.active
    rng = np.random.default_rng(13)
    x = rng.standard_normal(60).astype(np.float32)
    x[[3, 40]] = 0
    b = rng.standard_normal(400).astype(np.float32)
    w = rng.uniform(0.1, 1.0, 400).astype(np.float32)
    full, full_misfit = kernel(x, b, w)
    part, part_misfit = kernel.on_active(x[kernel.active], b, w)
    assert part.shape == (58,) and np.array_equal(part, full[kernel.active])
    assert part_misfit == full_misfit
    with pytest.raises(ValueError, match="60 entries, the matrix has 58 active columns"):
        kernel.on_active(x, b, w)


def test_active_transport_is_the_operator_on_its_active_voxels():
    from nlospipe.forward.operator import ActiveTransport
    from nlospipe.solvers.linop import dot_test

    op = _transport(seed=14)
    rng = np.random.default_rng(15)
    w = rng.uniform(0.2, 1.0, op.oshape).astype(np.float32)
    d = rng.uniform(0.5, 2.0, op.ishape).astype(np.float32)
    chain = Compose([Compose([Multiply(op.oshape, w), op]), Multiply(op.ishape, d)])
    restricted, active = chain.on_active()
    assert active.size == op.isize - 1 and 2 not in active  # the empty column is left out
    x = np.zeros(op.ishape, np.float32)
    x.reshape(-1)[active] = rng.standard_normal(active.size)
    b = rng.standard_normal(op.oshape).astype(np.float32)
    full, full_misfit = chain.residual_gradient(x, b)
    part, part_misfit = restricted.residual_gradient(x.reshape(-1)[active], b)
    assert restricted.ishape == (active.size,)
    assert np.allclose(part, full.reshape(-1)[active], rtol=1e-6, atol=1e-7 * np.abs(full).max())
    assert part_misfit == pytest.approx(full_misfit, rel=1e-6)
    assert np.allclose(restricted.forward(x.reshape(-1)[active]), chain.forward(x), rtol=1e-6, atol=1e-7)
    transport, _ = op.on_active()
    assert isinstance(transport, ActiveTransport) and dot_test(transport) < 1e-5
    with pytest.raises(ValueError, match="input shape"):
        transport.residual_gradient(np.zeros(op.isize, np.float32))
    # an operator without the form: the chain has none either
    plain = Compose([Multiply(op.oshape, w), MatrixLinop(op.matrix, oshape=op.oshape, ishape=op.ishape)])
    assert plain.on_active() is None and Compose([plain, Multiply(op.ishape, d)]).on_active() is None


def test_nnls_iterates_on_the_active_voxels_only(monkeypatch):
    op = _transport(seed=16)
    rng = np.random.default_rng(17)
    truth = np.maximum(rng.standard_normal(op.ishape), 0).astype(np.float32)
    data = op.forward(truth).astype(np.float32)
    norms = np.sqrt(np.asarray((op.matrix.multiply(op.matrix)).sum(axis=0)).ravel()).reshape(op.ishape)

    def whole_volume(*_):
        raise AssertionError("NNLS called the whole-volume gradient")

    monkeypatch.setattr(ResidualGradientKernel, "__call__", whole_volume)
    result = solve_nnls(op, data, norms, NNLSSettings(max_iter=30, tol=0.0))
    assert result.volume.shape == op.ishape and result.volume[0, 0, 2] == 0
    generic = solve_nnls(MatrixLinop(op.matrix, oshape=op.oshape, ishape=op.ishape), data, norms,
                         NNLSSettings(max_iter=30, tol=0.0))
    assert np.allclose(result.volume, generic.volume, rtol=1e-3, atol=1e-4 * float(np.abs(generic.volume).max()))


@pytest.mark.parametrize("l1_weight", [0.0, 0.05])
def test_nnls_on_the_active_voxels_gives_the_same_iterates_as_on_the_whole_volume(monkeypatch, l1_weight):
    op = _transport(seed=18)
    rng = np.random.default_rng(19)
    truth = np.maximum(rng.standard_normal(op.ishape), 0).astype(np.float32)
    weights = rng.uniform(0.5, 1.0, op.oshape).astype(np.float32)
    data = (weights * op.forward(truth)).astype(np.float32)
    norms = np.sqrt(np.asarray((op.matrix.multiply(op.matrix)).sum(axis=0)).ravel()).reshape(op.ishape)
    settings = NNLSSettings(max_iter=40, tol=1e-4, l1_weight=l1_weight)
    restricted = solve_nnls(Compose([Multiply(op.oshape, weights), op]), data, norms, settings)
    monkeypatch.setattr(SparseTransport, "on_active", lambda self: None)
    whole = solve_nnls(Compose([Multiply(op.oshape, weights), op]), data, norms, settings)
    assert np.array_equal(restricted.volume, whole.volume)
    assert len(restricted.history) == len(whole.history)
    assert restricted.operator_norm == whole.operator_norm


def test_empty_patches_on_noise_weights_fold_into_one_pass():
    """``E (W P)``, as ``load_problem`` builds it when some patches are empty: one weight array."""
    op = _transport(seed=20)
    rng = np.random.default_rng(21)
    w = rng.uniform(0.5, 1.0, op.oshape).astype(np.float32)
    e = np.ones(op.oshape, np.float32)
    e[2] = 0  # an empty patch
    chain = Compose([Multiply(op.oshape, e), Compose([Multiply(op.oshape, w), op])])
    x = rng.standard_normal(op.ishape).astype(np.float32)
    b = rng.standard_normal(op.oshape).astype(np.float32)
    gradient, misfit = chain.residual_gradient(x, b)
    dense = op.matrix.toarray().astype(np.float64)
    r = (e * w).ravel() * (dense @ x.ravel()) - b.ravel()
    assert np.allclose(gradient.ravel(), dense.T @ ((e * w).ravel() * r), rtol=1e-4, atol=1e-5 * np.abs(gradient).max())
    assert misfit == pytest.approx(float(r @ r), rel=1e-5)
    norms = np.sqrt(np.asarray((op.matrix.multiply(op.matrix)).sum(axis=0)).ravel()).reshape(op.ishape)
    solve_nnls(chain, (e * w * op.forward(np.abs(x))).astype(np.float32), norms, NNLSSettings(max_iter=5))
    assert op._matrix_t is None  # neither the gradient nor NNLS took the two-product path


@pytest.mark.parametrize("scale", ["array", "broadcast", "scalar"])
def test_three_operator_chains_and_broadcast_column_scales_restrict_exactly(scale):
    op = _transport(seed=22)
    rng = np.random.default_rng(23)
    w = rng.uniform(0.2, 1.0, op.oshape).astype(np.float32)
    d = {"array": rng.uniform(0.5, 2.0, op.ishape), "broadcast": rng.uniform(0.5, 2.0, (op.ishape[0], 1, 1)),
         "scalar": np.float32(1.7)}[scale]
    chain = Compose([Multiply(op.oshape, w), op, Multiply(op.ishape, d)])
    restricted, active = chain.on_active()
    x = np.zeros(op.ishape, np.float32)
    x.reshape(-1)[active] = rng.standard_normal(active.size)
    b = rng.standard_normal(op.oshape).astype(np.float32)
    full, full_misfit = chain.residual_gradient(x, b)
    part, part_misfit = restricted.residual_gradient(x.reshape(-1)[active], b)
    assert np.array_equal(part, full.reshape(-1)[active]) and part_misfit == full_misfit
    assert not np.any(np.delete(full.reshape(-1), active))  # nothing off the active voxels


def test_a_column_index_outside_the_matrix_is_refused():
    m = _matrix(20, 10, 0.3, seed=24)
    m.indices[3] = 10  # damaged: beyond the last column
    with pytest.raises(ValueError, match="outside the matrix"):
        ResidualGradientKernel(m)
