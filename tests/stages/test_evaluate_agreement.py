"""``agreement``: the depth difference of two volumes where both detect a surface."""

from __future__ import annotations

import numpy as np

from nlospipe.grid import VoxelGrid
from nlospipe.stages.evaluate import agreement


def board(nz: int, depth_index: int, columns: slice) -> np.ndarray:
    v = np.zeros((nz, 6, 6), np.float32)
    v[depth_index, columns] = 0.8
    return v


def test_identical_volumes_agree_and_a_shift_shows_as_one_voxel():
    grid = VoxelGrid((0.0, 0.0, 1.0), (0.05, 0.05, 0.05), (10, 6, 6))
    a = board(10, 4, slice(0, 4))
    same = agreement(a, a, grid)
    assert same["agreement_columns"] == 24 and same["agreement_median_m"] == 0.0
    shifted = agreement(board(10, 5, slice(0, 4)), a, grid)
    assert np.isclose(shifted["agreement_median_m"], 0.05)


def test_the_surface_median_ignores_columns_without_a_true_surface():
    grid = VoxelGrid((0.0, 0.0, 1.0), (0.05, 0.05, 0.05), (10, 6, 6))
    a, b = board(10, 4, slice(0, 6)), board(10, 4, slice(0, 6))
    b[4, 3:] = 0.0
    b[8, 3:] = 0.8            # rows 3-5: both detect something, at different depths
    truth = np.full((6, 6), np.nan)
    truth[:3] = 1.0 + 4.5 * 0.05
    out = agreement(a, b, grid, truth)
    assert out["agreement_columns"] == 36 and np.isclose(out["agreement_median_m"], 0.1)
    assert out["agreement_surface_columns"] == 18 and out["agreement_surface_median_m"] == 0.0
