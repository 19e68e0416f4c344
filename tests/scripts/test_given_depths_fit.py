"""``scripts/given_depths_fit.py``: the exact bounded fit, the layer voxels, and the script on a
small-rig capture."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from script_loader import load_script


def _script():
    return load_script("given_depths_fit")


def test_the_bounded_fit_is_the_exact_minimiser():
    script = _script()
    rng = np.random.default_rng(3)
    a = rng.normal(size=(60, 12)) * rng.uniform(0.01, 100, 12)  # badly scaled columns
    a[:, 5] = 0.0  # a column no datum sees
    b = a @ rng.uniform(-0.5, 1.5, 12) + rng.normal(0, 0.1, 60)
    fit = script.bounded_fit(a.T @ a, a.T @ b, 1.0)
    reference = lsq_linear(a, b, bounds=(0.0, 1.0), method="trf", tol=1e-12, max_iter=10000).x
    assert fit[5] == 0.0 and np.all(fit >= 0) and np.all(fit <= 1 + 1e-12)
    assert np.sum((a @ fit - b) ** 2) == pytest.approx(np.sum((a @ reference - b) ** 2), rel=1e-8)
    assert np.delete(fit, 5) == pytest.approx(np.delete(reference, 5), abs=1e-6)


def test_the_binary_descent_finds_the_drawing_that_made_noise_free_data():
    script = _script()
    rng = np.random.default_rng(5)
    a = rng.normal(size=(80, 10))
    layer = np.array([0] * 5 + [1] * 5)
    true_mask = np.array([1, 1, 0, 1, 0, 0, 1, 1, 0, 0], bool)
    b = a @ np.where(true_mask, np.where(layer == 0, 0.8, 0.3), 0.0)
    gram, rhs = a.T @ a, a.T @ b
    start = true_mask.copy()
    start[[0, 2, 9]] = ~start[[0, 2, 9]]  # three voxels off
    mask, v, flips = script.binary_descent(gram, rhs, layer, start)
    assert np.array_equal(mask, true_mask) and flips == 3
    assert v[true_mask & (layer == 0)] == pytest.approx(0.8) and v[true_mask & (layer == 1)] == pytest.approx(0.3)
    assert script.binary_descent(gram, rhs, layer, true_mask)[2] == 0  # the truth: no flip improves it
    assert script.layer_albedos(gram, rhs, layer, true_mask)[0] == pytest.approx(0.8)


def test_layer_voxels_take_whole_layers_where_the_truth_is():
    script = _script()
    truth = np.zeros((4, 3, 5))
    truth[1, 0, 0] = 0.5
    truth[3, 2, 4] = 1.0
    active = np.ones(truth.shape, bool)
    active[1, 1, :] = False  # pruned voxels stay out
    voxels = script.layer_voxels(truth, active)
    z = voxels // 15
    assert sorted(set(z.tolist())) == [1, 3] and voxels.size == 15 + 10
    assert not np.isin(np.ravel_multi_index((1, 1, 2), truth.shape), voxels)


def test_the_script_on_a_simulated_capture(letters_capture, capsys):
    store, calibration, folder = letters_capture
    out = _script().main([str(store), "--calibration", str(calibration), "--map", "--binary", "--json",
                          str(folder / "out.json")])
    # the exact minimiser over a set that holds the clipped, scaled truth fits at least as well as it
    assert out["fit_chi2_per_datum"] <= out["truth_chi2_per_datum"] + 1e-9
    assert out["truth_scale"] > 0 and out["truth_missing_from_layers"] == pytest.approx(0.0, abs=1e-6)
    assert 0 <= out["recall_10cm"] <= 1 and out["data_distance_chi2"] >= 0
    assert json.loads((folder / "out.json").read_text())["voxels"] == out["voxels"]
    for row in out["binary"].values():  # a descent never ends above where it started
        assert row["voxels"] > 0 and 0 < row["chi2_per_datum"] <= row["start_chi2_per_datum"]
    printed = capsys.readouterr().out
    assert "chi^2 per datum: the fit" in printed and "layer " in printed
    with pytest.raises(SystemExit, match="--max-gb"):
        _script().main([str(store), "--calibration", str(calibration), "--max-gb", "1e-9"])
    with pytest.raises(SystemExit, match="--upper must be positive"):
        _script().main([str(store), "--calibration", str(calibration), "--upper", "0"])
