"""Detection that follows the data (relative threshold), the user-facing metrics, and depth substeps."""

import math
from pathlib import Path

import numpy as np
import pytest

from nlospipe.grid import VoxelGrid, same_columns
from nlospipe.reconstruction.metrics import compare
from nlospipe.reconstruction.surface import detection_threshold, surface_maps
from nlospipe.rig.config import load_rig
from nlospipe.rig.geometry import auto_depth_substeps, volume_grid

RIGS = Path(__file__).resolve().parents[2] / "calib" / "rigs"
GRID = VoxelGrid((0.0, 0.0, 1.0), (0.05, 0.05, 0.05), (10, 6, 8))


def _volume_with_board(depth_index=4, value=0.8, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    volume = noise * rng.random(GRID.shape)
    volume[depth_index, 1:4, 2:6] = value
    return volume.astype(np.float32)


def _truth(depth_index=4):
    z = GRID.axes[2]
    depth = np.full(GRID.shape[1:], np.nan)
    depth[1:4, 2:6] = z[depth_index]
    albedo = np.where(np.isfinite(depth), 1.0, 0.0)
    return depth, albedo, np.isfinite(depth).astype(float)


def test_relative_detection_does_not_depend_on_units():
    volume = _volume_with_board(noise=0.05)
    reference = surface_maps(volume, GRID)
    for factor in (1e-6, 1e-3, 1e3):
        scaled = surface_maps(volume * np.float32(factor), GRID)
        assert np.array_equal(scaled.detected, reference.detected)
        assert scaled.threshold == pytest.approx(reference.threshold * factor, rel=1e-5)
    assert reference.detected[1:4, 2:6].all() and reference.detected.sum() == 12


def test_absolute_threshold_is_kept_for_calibrated_rigs():
    volume = _volume_with_board()
    maps = surface_maps(volume, GRID, threshold=0.9)
    assert maps.threshold == 0.9 and not maps.detected.any()


def test_an_empty_volume_detects_nothing():
    assert detection_threshold(np.zeros((3, 3))) == math.inf
    assert not surface_maps(np.zeros(GRID.shape, np.float32), GRID).detected.any()


def test_compare_reports_recall_false_positives_and_signed_depth():
    depth, albedo, coverage = _truth(4)
    volume = _volume_with_board(depth_index=5)  # one 5 cm step too deep: within 10 cm
    volume[7, 5, 0] = 0.8  # one phantom column
    metrics = compare(volume, GRID, depth, albedo, coverage)
    assert metrics["recall_10cm"] == 1.0
    empty = int((~np.isfinite(depth)).sum())
    assert metrics["false_positive_rate"] == pytest.approx(1 / empty)
    assert metrics["depth_signed_median_m"] == pytest.approx(0.05, abs=1e-6)
    far = _volume_with_board(depth_index=8)  # 20 cm too deep: detected but not within 10 cm
    assert compare(far, GRID, depth, albedo, coverage)["recall_10cm"] == 0.0


def test_false_positives_split_into_the_outline_and_phantoms_away_from_the_object():
    depth, albedo, coverage = _truth(4)  # the board covers rows 1-3, columns 2-5 at their centres
    coverage[1:4, 6] = 0.3  # its edge crosses column 6 without reaching the centres there
    volume = _volume_with_board(depth_index=4)
    volume[4, 2, 6] = 0.8  # the edge column, partly covered: the outline one column too wide
    volume[4, 2, 7] = 0.8  # beside it, wholly empty: still the outline
    volume[4, 0, 1] = 0.8  # wholly empty, diagonally beside a wholly covered column: the outline too
    volume[4, 5, 0] = 0.8  # two columns from anything covered: a phantom surface
    metrics = compare(volume, GRID, depth, albedo, coverage)
    empty = int((~np.isfinite(depth)).sum())
    assert metrics["false_positive_outline_rate"] == pytest.approx(3 / empty)
    assert metrics["false_positive_far_rate"] == pytest.approx(1 / empty)
    assert metrics["false_positive_rate"] == pytest.approx(
        metrics["false_positive_outline_rate"] + metrics["false_positive_far_rate"])


def test_compare_with_nothing_detected_has_no_depth_bias():
    depth, albedo, coverage = _truth()
    metrics = compare(np.zeros(GRID.shape, np.float32), GRID, depth, albedo, coverage)
    assert metrics["recall_10cm"] == 0.0 and metrics["detected_columns"] == 0
    assert math.isnan(metrics["depth_signed_median_m"])


def test_depth_substeps_keep_the_columns_and_refine_depth():
    rig = load_rig(RIGS / "paper.toml")
    cubic, fine = volume_grid(rig, 0.05), volume_grid(rig, 0.05, 5)
    assert same_columns(cubic, fine)
    assert fine.shape == (cubic.shape[0] * 5,) + cubic.shape[1:]
    assert fine.voxel_size[2] == pytest.approx(0.01)
    # the fine depth samples tile the same depth range
    assert fine.axes[2][0] - fine.voxel_size[2] / 2 == pytest.approx(cubic.axes[2][0] - 0.025)
    assert fine.axes[2][-1] + fine.voxel_size[2] / 2 == pytest.approx(cubic.axes[2][-1] + 0.025)
    with pytest.raises(Exception, match="substeps"):
        volume_grid(rig, 0.05, 0)


@pytest.mark.parametrize("edge, resolution_ns, expected", [
    (0.05, 2.5, 1),            # PMD rig: 2.5 ns pulse
    (0.05, 0.01 / 0.299792458, 5),  # 1 cm bins (the validation renders)
    (0.05, 0.001, 8),          # capped
    (0.10, 0.33, 2),
])
def test_auto_depth_substeps(edge, resolution_ns, expected):
    assert auto_depth_substeps(edge, resolution_ns) == expected


class _Store:
    def __init__(self, metadata):
        self.metadata = metadata


def test_default_detection_follows_the_units_the_input_recorded():
    from nlospipe.reconstruction.surface import DEFAULT_RELATIVE, DEFAULT_THRESHOLD, volume_detection

    assert volume_detection(_Store({})) == (DEFAULT_THRESHOLD, DEFAULT_RELATIVE)  # calibrated rigs
    assert volume_detection(_Store({"calibrated_units": False})) == (None, DEFAULT_RELATIVE)  # imports
    assert volume_detection(_Store({"calibrated_units": False}), threshold=0.3)[0] == 0.3
    assert volume_detection(_Store({}), relative=0.5) == (None, 0.5)


def test_threshold_zero_detects_no_empty_column_and_a_nan_voxel_blinds_nothing():
    """At --threshold 0 a column whose volume is all zero is not a surface (558 such columns were
    reported at the box's front face); a few NaN voxels (a damaged store read with --no-verify) leave
    the relative reference, and so the detection, of the other columns as they were (it was inf)."""
    from nlospipe.grid import VoxelGrid
    from nlospipe.reconstruction.surface import surface_maps

    grid = VoxelGrid((0.0, 0.0, 1.0), (0.05, 0.05, 0.05), (6, 4, 5))
    volume = np.zeros(grid.shape, np.float32)
    volume[2, 1, 1], volume[3, 2, 3] = 1.0, 0.5
    maps = surface_maps(volume, grid, threshold=0.0)
    assert maps.detected.sum() == 2
    clean = surface_maps(volume, grid, relative=0.2)
    volume[0, 3, 4] = np.nan
    damaged = surface_maps(volume, grid, relative=0.2)
    assert damaged.threshold == pytest.approx(clean.threshold, rel=0.05)  # the 99th percentile of one column fewer
    assert damaged.detected[1, 1] and damaged.detected[2, 3]


@pytest.mark.parametrize("threshold, relative, name", [(-1.0, None, "threshold"), (float("nan"), None, "threshold"),
                                                       (None, 0.0, "relative"), (None, 5.0, "relative")])
def test_the_stages_refuse_a_bad_detection_as_the_cli_does(tmp_path, threshold, relative, name):
    """render and evaluate check their detection arguments themselves, before opening any store."""
    from nlospipe.errors import SettingsError
    from nlospipe.reconstruction.surface import check_detection
    from nlospipe.stages.evaluate import evaluate
    from nlospipe.stages.render import render

    for call in (lambda: check_detection(threshold, relative),
                 lambda: render(tmp_path / "none.zarr", tmp_path / "figures", threshold, relative=relative),
                 lambda: evaluate(tmp_path / "none.zarr", tmp_path / "truth.zarr", threshold, relative=relative)):
        with pytest.raises(SettingsError, match=rf"^{name}: must be"):
            call()
    assert not (tmp_path / "figures").exists()
    check_detection(0.0, 1.0)


def test_peak_depth_is_the_centroid_around_the_peak_where_depth_steps_are_fine():
    """With 1 cm depth steps a column's depth is the centroid of its mass within PEAK_WINDOW_M of
    the peak (a surface spread over steps behind its brightest part reads deeper than that part);
    mass beyond the window does not count; with 5 cm steps the parabola's vertex is kept."""
    from nlospipe.reconstruction.surface import PEAK_WINDOW_M, surface_maps

    fine = VoxelGrid((0.0, 0.0, 1.0), (0.05, 0.05, 0.01), (40, 1, 1))
    volume = np.zeros((40, 1, 1))
    volume[10:14, 0, 0] = [1.0, 0.8, 0.6, 0.4]
    volume[30, 0, 0] = 0.9  # far outside the window: another surface, not this one's spread
    z = fine.axes[2]
    steps = round(PEAK_WINDOW_M / 0.01)
    window = slice(10 - steps, 10 + steps + 1)
    expected = float((volume[window, 0, 0] * z[window]).sum() / volume[window, 0, 0].sum())
    maps = surface_maps(volume, fine, threshold=0.1)
    assert maps.peak_depth_m[0, 0] == pytest.approx(expected, abs=1e-6) and expected > z[10] + 0.01
    vertex = surface_maps(volume, fine, threshold=0.1, depth_window_m=0.0).peak_depth_m[0, 0]
    assert z[10] - 0.005 <= vertex < expected  # the parabola stays at the brightest step
    coarse = VoxelGrid((0.0, 0.0, 1.0), (0.05, 0.05, 0.05), (40, 1, 1))
    np.testing.assert_array_equal(surface_maps(volume, coarse, threshold=0.1).peak_depth_m,
                                  surface_maps(volume, coarse, threshold=0.1, depth_window_m=0.0).peak_depth_m)
