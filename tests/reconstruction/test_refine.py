"""Coarse-to-fine: the fine voxels chosen from a coarse volume, the warm start, and the stage end to end."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction import refine
from nlospipe.solvers.admm import ADMMSettings, solve_irl1
from nlospipe.solvers.linop import MatrixLinop
from nlospipe.stores.store import open_store

SMALL = str(Path(__file__).resolve().parents[2] / "calib" / "rigs" / "small.toml")
# the same 0.6 x 0.6 x 1.0 m box at 10 cm and at 5 cm
COARSE = VoxelGrid((0.05, 0.05, 1.05), (0.1, 0.1, 0.1), (10, 6, 6))
FINE = VoxelGrid((0.025, 0.025, 1.025), (0.05, 0.05, 0.05), (20, 12, 12))

runner = CliRunner()


def run(*args):
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, re.sub(r"\s+", " ", result.output)


def _expected_mask(seeds: dict, band_m: float, dilate: int) -> np.ndarray:
    """Brute force over fine voxel centres: near a seed column laterally and within the band in depth."""
    out = np.zeros(FINE.shape, bool)
    centres = FINE.centres()
    for (iz, iy, ix), _ in np.ndenumerate(out):
        x, y, z = centres[iz, iy, ix]
        cx, cy = int((x - 0.0) // 0.1), int((y - 0.0) // 0.1)
        for (sy, sx), depth in seeds.items():
            if max(abs(sy - cy), abs(sx - cx)) <= dilate and abs(z - depth) <= band_m + 1e-9:
                out[iz, iy, ix] = True
    return out


def test_a_planted_surface_gives_a_band_around_it_on_the_fine_grid():
    volume = np.zeros(COARSE.shape, np.float32)
    volume[4, 2, 2] = 0.6  # a seed at z = 1.45 m
    volume[7, 2, 3] = 0.05  # weak, but above a seed threshold of 0.03: a seed too, at z = 1.75 m
    volume[2, 5, 5] = 0.01  # below it: ignored
    active, seeds = refine.active_mask(volume, COARSE, FINE, threshold=0.03, dilate=1)
    assert seeds.sum() == 2 and seeds[2, 2] and seeds[2, 3]
    np.testing.assert_array_equal(active, _expected_mask({(2, 2): 1.45, (2, 3): 1.75}, 0.15, 1))
    # a fine column of coarse column (2, 1), next to the first seed only: the six fine voxels within
    # 1.5 coarse voxels (15 cm) of its peak, 1.325 ... 1.575 m
    column = active[:, 5, 2]
    assert column.sum() == 6 and np.allclose(FINE.axes[2][column], [1.325, 1.375, 1.425, 1.475, 1.525, 1.575])
    # next to both seeds: the union of the two bands
    assert active[:, 5, 4].sum() == 12
    assert not active[:, 10:, 10:].any()
    # the defaults: seeds at the detection threshold (0.1), no dilation
    default, seeds = refine.active_mask(volume, COARSE, FINE)
    assert seeds.sum() == 1 and seeds[2, 2]
    np.testing.assert_array_equal(default, _expected_mask({(2, 2): 1.45}, 0.15, 0))
    assert default.sum() == 4 * 6


def test_columns_left_out_keep_the_coarse_surface():
    volume = np.zeros(COARSE.shape, np.float32)
    volume[4, 2, 2] = 0.6  # refined
    volume[6, 2, 5] = 0.05  # below the seed threshold: not refined, kept from the coarse solve
    result = refine.refinement(volume, COARSE, FINE)
    assert result.active_voxels == 24 and result.summary()["refined_columns"] == 4
    fallback = result.fallback
    assert fallback.dtype == np.float32 and fallback.shape == FINE.shape
    # coarse column (2, 5) covers fine columns 4..5 x 10..11; its peak at 1.65 m lies between the fine
    # centres 1.625 and 1.675: the value goes to one of them, one non-zero per column
    block = fallback[:, 4:6, 10:12]
    assert np.count_nonzero(fallback) == 4 and np.allclose(block.max(axis=0), 0.05)
    assert set(np.argmax(block, axis=0).ravel()) <= {12, 13}
    assert not fallback[:, result.active.any(axis=0)].any()
    fine = np.zeros(FINE.shape, np.float32)
    fine[9, 4:6, 4:6] = 0.7
    fine[0, 0, 0] = 1.0  # outside the active voxels: dropped
    combined = result.combine(fine)
    assert combined[9, 4, 4] == pytest.approx(0.7) and combined[0, 0, 0] == 0
    np.testing.assert_array_equal(combined[:, 4:6, 10:12], block)
    assert result.summary()["band_m"] == pytest.approx(0.15)


def test_nothing_detected_gives_an_empty_mask():
    volume = np.full(COARSE.shape, 0.001, np.float32)
    result = refine.refinement(volume, COARSE, FINE)
    assert result.active_voxels == 0 and not result.seeds.any()
    with pytest.raises(ValueError, match="does not match"):
        refine.active_mask(np.zeros((2, 2, 2)), COARSE, FINE)


def test_the_auto_factor_follows_the_voxel_edge():
    assert refine.auto_coarse_factor(0.025) == 2 and refine.auto_coarse_factor(0.02) == 2
    assert refine.auto_coarse_factor(0.05) == 1 and refine.auto_coarse_factor(0.1) == 1


def test_a_larger_column_norm_reference_scales_the_l1_weights():
    """``column_norm_max`` = 2 max ||A e_j|| halves every L1 weight: the same as half the L1 parameter."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((60, 12)).astype(np.float32)
    op = MatrixLinop(a, oshape=(60,), ishape=(3, 2, 2))
    data = op.forward(rng.random((3, 2, 2)).astype(np.float32))
    norms = np.linalg.norm(a, axis=0).reshape(3, 2, 2)
    settings = ADMMSettings(irl1_rounds=2, max_iter=10, l1_weight=0.2)
    scaled = solve_irl1(op, data, settings, column_norms=norms, column_norm_max=2 * norms.max())
    halved = solve_irl1(op, data, ADMMSettings(irl1_rounds=2, max_iter=10, l1_weight=0.1), column_norms=norms)
    plain = solve_irl1(op, data, settings, column_norms=norms)
    np.testing.assert_allclose(scaled.volume, halved.volume, rtol=1e-4, atol=1e-6)
    assert not np.allclose(scaled.volume, plain.volume, rtol=1e-3)
    # a reference below the largest norm changes nothing
    same = solve_irl1(op, data, settings, column_norms=norms, column_norm_max=0.5 * norms.max())
    np.testing.assert_array_equal(same.volume, plain.volume)


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("c2f")
    capture, calib = folder / "capture.zarr", folder / "calib.zarr"
    assert run("simulate", "capture", "--rig", SMALL, "--scene", "letters", "--frames", "4", "-o", capture)[0] == 0
    assert run("simulate", "correlation", "--rig", SMALL, "-o", calib)[0] == 0
    return folder, capture, calib


def test_reconstruct_coarse_to_fine_end_to_end(small_capture):
    folder, capture, calib = small_capture
    volume = folder / "volume-c2f.zarr"
    code, out = run("reconstruct", capture, "--calibration", calib, "-o", volume, "--coarse-to-fine", "2",
                    "--max-iter", "15", "--irl1-rounds", "2")
    assert code == 0, out
    assert "coarse-to-fine" in out
    store = open_store(volume, "volume", verify=True)
    assert store.settings["model"]["coarse_factor"] == 2
    record = store.metadata["coarse_to_fine"]
    assert record["grid"]["voxel_size_m"] == [0.2, 0.2, 0.2] and record["fine_voxels"] == 640
    assert 0 < record["active_voxels"] < 640 and record["seconds"] > 0 and record["iterations"] > 0
    v = store.array("volume")
    # the fine solve's voxels in the refined columns, at most one coarse value in each other column
    assert v.shape == (10, 8, 8) and np.all(np.isfinite(v))
    assert 0 < np.count_nonzero(v) <= record["active_voxels"] + 64 - record["refined_columns"]
    assert store.metadata["model"]["operator"]["active_voxels"] <= record["active_voxels"]
    code, out = run("evaluate", volume, "--truth", capture, "--json")
    assert code == 0 and "depth_median_m" in json.loads(out)


def test_an_empty_coarse_result_gives_an_empty_volume_with_a_note(small_capture, monkeypatch):
    """As if the coarse solve had found nothing: no fine voxel is modelled and the volume is empty."""
    folder, capture, calib = small_capture
    original = refine.refinement
    monkeypatch.setattr(refine, "refinement",
                        lambda v, coarse, fine, **kw: original(np.zeros_like(v), coarse, fine, **kw))
    volume = folder / "volume-empty.zarr"
    code, out = run("reconstruct", capture, "--calibration", calib, "-o", volume, "--coarse-to-fine", "2",
                    "--max-iter", "3", "--irl1-rounds", "1")
    assert code == 0, out
    assert "found no surface" in out
    store = open_store(volume)
    assert store.metadata["coarse_to_fine"]["active_voxels"] == 0 and not store.array("volume").any()


def test_bad_coarse_factor_is_named(small_capture):
    folder, capture, calib = small_capture
    for bad in ("9", "-1"):
        code, out = run("reconstruct", capture, "--calibration", calib, "-o", folder / "x.zarr",
                        "--coarse-to-fine", bad)
        assert code == 1 and "--coarse-to-fine" in out, out


def test_bench_runs_the_c2f_configuration(tmp_path):
    from nlospipe.stages.bench import run_bench

    result = run_bench("small", tmp_path, configs=("c2f",), scenes=("letters",))
    (row,) = result.rows
    assert row["config"] == "c2f" and row["seconds_coarse"] > 0
    assert row["seconds_total"] >= row["seconds_coarse"] + row["seconds_solve"]
    record = row["coarse_to_fine"]
    assert record["coarse_factor"] == 2 and 0 < record["active_voxels"] < record["fine_voxels"]
    assert "depth_median_m" in row["metrics"]


def test_the_default_on_10_cm_voxels_solves_the_whole_grid(small_capture):
    folder, capture, calib = small_capture
    volume = folder / "volume-default.zarr"
    code, out = run("reconstruct", capture, "--calibration", calib, "-o", volume, "--max-iter", "3",
                    "--irl1-rounds", "1")
    assert code == 0, out
    store = open_store(volume)
    assert store.settings["model"]["coarse_factor"] == 0 and "coarse_to_fine" not in store.metadata
