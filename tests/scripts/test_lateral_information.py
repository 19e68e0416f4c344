"""``scripts/lateral_information.py``: the noise-weighted distances, the lateral changes of the
truth, and the script on a small-rig capture with its own noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from script_loader import load_script

from nlospipe.rig.config import load_rig
from nlospipe.stages.simulate import SceneSettings, write_capture


def _script():
    return load_script("lateral_information")


def test_distances_weigh_each_datum_by_its_own_noise():
    script = _script()
    rng = np.random.default_rng(0)
    matrix = rng.random((40, 50))
    forward = lambda v: matrix @ np.asarray(v, np.float64).ravel()  # noqa: E731
    truth = np.zeros((2, 5, 5), np.float32)
    truth[0, 1:3, 1:3] = 1.0
    variance = rng.uniform(0.5, 4.0, 40)
    data = 3.0 * forward(truth) + rng.normal(0, np.sqrt(variance))
    other = np.roll(truth, 1, axis=2)
    head, rows = script.distances(forward, data, truth, [("same", truth), ("doubled", 2 * truth), ("other", other)],
                                  [("a volume", other)], variance)
    s = head["truth_scale"]
    assert s == pytest.approx(np.sum(forward(truth) * data / variance) / np.sum(forward(truth) ** 2 / variance))
    assert head["truth_chi2_per_datum"] == pytest.approx(np.sum((s * forward(truth) - data) ** 2 / variance) / 40)
    same, doubled, moved, fit = rows
    assert same["dchi2"] == pytest.approx(0.0, abs=1e-9)
    # twice the truth, at the truth's scale, is off by the truth's own signal
    assert doubled["dchi2"] == pytest.approx(np.sum((s * forward(truth)) ** 2 / variance))
    assert doubled["dchi2_best_scale"] == pytest.approx(0.0, abs=1e-6) and doubled["best_scale"] == pytest.approx(0.5)
    assert moved["dchi2"] == pytest.approx(np.sum((s * forward(other) - s * forward(truth)) ** 2 / variance))
    k = fit["scale"]
    assert fit["chi2_per_datum"] == pytest.approx(np.sum((k * forward(other) - data) ** 2 / variance) / 40)


def test_the_changes_act_on_columns_and_shift_zeros_in():
    script = _script()
    volume = np.zeros((4, 5, 6), np.float32)
    for x in range(1, 4):  # a tilted strip: its depth steps with x
        volume[x - 1, 2, x] = 1.0
    changes = dict(script.perturbations(volume))
    grown, shrunk = changes["grown by one column"], changes["shrunk by one column"]
    assert np.array_equal(grown[:, 2, 1:4], volume[:, 2, 1:4])  # the truth's own columns keep their profiles
    assert grown[:, 1, 2].tolist() == [0.0, 1.0, 0.0, 0.0]  # a new column takes its neighbour's depth
    assert grown[:, 2, 0].tolist() == [1.0, 0.0, 0.0, 0.0] and grown[:, 2, 4].tolist() == [0.0, 0.0, 1.0, 0.0]
    assert not shrunk.any()  # a strip one column wide is all boundary
    assert np.array_equal(changes["a halo of 0.3"], volume + np.float32(0.3) * (grown - volume))
    wide = np.zeros((1, 3, 4), np.float32)
    wide[0, :, 3] = 1.0
    assert not dict(script.perturbations(wide))["shifted +1 column in x"].any()  # no wrap-around
    assert dict(script.perturbations(wide))["shifted -1 column in x"][0, :, 2].tolist() == [1.0, 1.0, 1.0]


def test_the_script_on_a_simulated_capture_uses_its_noise(letters_capture, capsys):
    store, calibration, folder = letters_capture
    out = _script().main([str(store), "--calibration", str(calibration), "--json", str(folder / "out.json")])
    rows = {row["change"]: row for row in out["rows"] if "change" in row}
    assert out["noise"] == "the capture's own noise"
    assert 0 < out["truth_chi2_per_datum"] < out["empty_chi2_per_datum"]
    for axis in ("x", "y"):
        one, two = rows[f"shifted +1 column in {axis}"], rows[f"shifted +2 columns in {axis}"]
        assert 0 < one["dchi2"] < two["dchi2"]
    assert json.loads((folder / "out.json").read_text())["rows"] == out["rows"]
    assert "blurred laterally" in capsys.readouterr().out


def test_the_noise_variance_matches_the_scatter_between_two_captures(letters_capture, small_rig_path):
    """Two captures of one scene with other noise seeds: their whitened data differ by noise alone,
    so ``(d1 - d2)^2 / (var1 + var2)`` averages 1 where the variances have the right scale (frames,
    pixel gains, patch counts, W)."""
    from nlospipe.reconstruction.inputs import read_capture_inputs
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem
    from nlospipe.stores.store import open_store

    script = _script()
    store, calibration, folder = letters_capture
    other = write_capture(load_rig(small_rig_path), SceneSettings("letters", 10, 1), folder / "capture-seed1.zarr")
    settings = ReconstructSettings()
    data, variances = [], []
    for path in (store, Path(other)):
        problem = load_problem(path, calibration, settings)
        data.append(np.asarray(problem.data, np.float64))
        capture_store = open_store(path)
        paired = read_capture_inputs(capture_store, open_store(calibration))
        variances.append(script.capture_noise_variance(problem, capture_store, paired, settings))
    ratio = (data[0] - data[1]) ** 2 / (variances[0] + variances[1])
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.1)


def test_flat_facets_fit_the_truth_at_least_as_well_as_point_voxels(letters_capture):
    store, calibration, _ = letters_capture
    script = _script()
    points = script.main([str(store), "--calibration", str(calibration)])
    facets = script.main([str(store), "--calibration", str(calibration), "--facets"])
    assert facets["facets"] and not points["facets"]
    assert 0 < facets["truth_chi2_per_datum"] <= points["truth_chi2_per_datum"]
    with pytest.raises(SystemExit, match="--facets: for a capture"):
        script.main([str(store), "--facets"])


def test_a_store_without_a_scene_is_refused(tmp_path):
    script = _script()

    class Imported:  # what an import's store says of itself: no scene to build the truth from
        settings = {"truth": "file.npz"}
        path = tmp_path / "imported.zarr"

    with pytest.raises(SystemExit, match="not a simulated store"):
        script.true_volume(Imported(), None)
