"""Model only what the scene needs: cropped time bins and pruned voxels leave P exact where it matters."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nlospipe.forward.assembly import column_norms, support, transport_geometry
from nlospipe.forward.operator import SparseTransport
from nlospipe.forward.wall_patches import valid_pixels, wall_patches
from nlospipe.rig.config import load_rig
from nlospipe.rig.geometry import volume_grid

SMALL = Path(__file__).resolve().parents[2] / "calib" / "rigs" / "small.toml"


def _setup():
    rig = load_rig(SMALL)
    grid = volume_grid(rig)
    index, points, normals = valid_pixels(rig)
    patches = wall_patches(rig, index, points, normals, 2)
    return rig, grid, patches, rig.settings.pmd.time_ns


def test_cropping_keeps_every_nonzero_of_p():
    rig, grid, patches, time_ns = _setup()
    reach = support(rig, patches, grid, time_ns, crop_time=True)
    assert 0 < reach.bins.stop - reach.bins.start < len(time_ns)
    full = SparseTransport(transport_geometry(rig, patches, grid, time_ns))
    cropped = SparseTransport(transport_geometry(rig, patches, grid, time_ns[reach.bins]))
    v = np.random.default_rng(0).random(grid.shape).astype(np.float32)
    out_full = full.forward(v)
    # nothing falls outside the cropped window, and inside it the two operators agree
    assert np.abs(out_full[:, : reach.bins.start]).max(initial=0) == 0
    assert np.abs(out_full[:, reach.bins.stop:]).max(initial=0) == 0
    np.testing.assert_allclose(cropped.forward(v), out_full[:, reach.bins], rtol=1e-5, atol=1e-6 * out_full.max())


def test_pruning_drops_only_weak_voxels():
    rig, grid, patches, time_ns = _setup()
    none = support(rig, patches, grid, time_ns, prune=0.0)
    assert none.active is None and none.pruned_voxels == 0
    strict = support(rig, patches, grid, time_ns, prune=0.9)
    assert strict.pruned_voxels > 0 and strict.active is not None
    norms = column_norms(SparseTransport(transport_geometry(rig, patches, grid, time_ns)))
    # the pruned voxels are the weakly seen ones
    assert norms[~strict.active].max() < norms[strict.active].max()


def test_a_box_that_reaches_the_wall_keeps_its_far_voxels():
    """Pruning compares each voxel with the strongest of its own depth layer. A box that starts at
    the wall has a first layer seen a million times more strongly than the box's far end (g falls
    as 1/r^4); against that one voxel the default prune (1e-3) dropped every voxel where objects
    are, and the volume came out empty. Now every layer keeps the voxels it keeps in a box that
    starts further out."""
    from nlospipe.grid import VoxelGrid

    rig, grid, patches, time_ns = _setup()
    nz = grid.shape[0]
    far = VoxelGrid(grid.origin, grid.voxel_size, grid.shape)
    dz = grid.voxel_size[2]
    near_layers = int(round((grid.origin[2] - 0.5 * dz) / dz))
    # the same layers, plus those down to the wall
    reaching = VoxelGrid((grid.origin[0], grid.origin[1], 0.5 * dz), grid.voxel_size,
                         (nz + near_layers, grid.shape[1], grid.shape[2]))
    alone = support(rig, patches, far, time_ns, crop_time=False, prune=1e-3)
    with_wall = support(rig, patches, reaching, time_ns, crop_time=False, prune=1e-3)
    kept_alone = np.ones(far.shape, bool) if alone.active is None else alone.active
    kept = np.ones(reaching.shape, bool) if with_wall.active is None else with_wall.active
    np.testing.assert_array_equal(kept[near_layers:], kept_alone)
    assert kept_alone.mean() > 0.5


def test_column_norms_of_a_sparse_operator_are_exact():
    """The numba column sums (column_norms) against scipy's, on a random CSR matrix."""
    import numpy as np
    import scipy.sparse as sp

    from nlospipe.forward.assembly import column_norms
    from nlospipe.forward.operator import SparseTransport

    rng = np.random.default_rng(3)
    matrix = sp.random(60, 24, density=0.3, format="csr", random_state=rng, dtype=np.float32)
    op = SparseTransport(matrix, oshape=(6, 10), ishape=(2, 3, 4))
    expected = np.sqrt(np.asarray(matrix.multiply(matrix).sum(axis=0), np.float64)).reshape(2, 3, 4)
    np.testing.assert_allclose(column_norms(op), expected, rtol=1e-6)
