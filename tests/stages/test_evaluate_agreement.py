"""``agreement``: the depth difference of two volumes where both detect a surface."""

from __future__ import annotations

import numpy as np

from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.metrics import agreement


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


def test_against_a_volume_of_other_depth_steps_and_of_another_scene(tmp_path):
    """--against takes a volume on the same columns sampled at other depth steps (it was refused
    for 'another voxel grid'), and warns when that volume comes from another scene's data."""
    from cli_runner import SMALL_RIG, invoke

    for scene in ("letters", "mirror"):
        assert invoke("simulate", "transient", "--rig", SMALL_RIG, "--scene", scene, "-o",
                      tmp_path / f"{scene}.zarr").exit_code == 0
    fast = ("--max-iter", "5", "--irl1-rounds", "1")
    for name, extra in (("one", ("--depth-substeps", "1")), ("two", ("--depth-substeps", "2"))):
        assert invoke("reconstruct", tmp_path / "letters.zarr", "-o", tmp_path / f"{name}.zarr", *extra,
                      *fast).exit_code == 0
    assert invoke("reconstruct", tmp_path / "mirror.zarr", "-o", tmp_path / "mirror-v.zarr", *fast).exit_code == 0
    result = invoke("evaluate", tmp_path / "one.zarr", "--truth", tmp_path / "letters.zarr", "--against",
                    tmp_path / "two.zarr")
    assert result.exit_code == 0 and "agreement_columns" in result.output and "warning" not in result.output
    result = invoke("evaluate", tmp_path / "one.zarr", "--truth", tmp_path / "letters.zarr", "--against",
                    tmp_path / "mirror-v.zarr")
    assert result.exit_code == 0 and "was not reconstructed from" in " ".join(result.output.split())
